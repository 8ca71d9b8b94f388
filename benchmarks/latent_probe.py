"""Do the WVM's current latents hold the value? A convolutional probe on them (issue 16).

The CNN reference on the VAE's *reconstructions* (``vae_recon_store.py``) bounds what the latents
keep from below: a small decoder may render less than the latent holds. This probe reads the
latents themselves. A small conv net regresses the values of a window's current frames from the
window's **current latent** [C, 1, h', w'] and the task, on the encode shards the WVM trains on
(the same windows, rewinding patterns and targets). It then scores every frame t of the
evaluation episodes from the current latent anchored at t, computed as ``curate score`` computes
it (``encode_current_windows``, the encode folder's VAE and ``vae_mode``), and writes a values
table with ``curate score``'s rows for ``curate bench``.

If the probe reads what the WVM misses (early pauses, retries), the information is in the latents
and the WVM's value stream does not use it; if the probe fails alike, the latents are the limit.
No video model, no flow matching, no prefix chain: a value is a function of one latent.

``--latent image`` probes the VAE's *image* latent instead: the window's anchor frame encoded
alone (the causal VAE's first latent holds one frame), at training (frames from ``--ingest``, the
value ingest the shards were encoded from) and at scoring; the target is then the anchor frame's
value only. Window against image latent separates what the 4-frame packing loses.
``--copies K --shift S`` (image latent) adds K copies of every training window whose episode is
translated by a random offset of up to ±S px before encoding: the CNN reference's augmentation.

Usage (curate's environment; TEMPLATE is a ``curate score`` values table of the same evaluation
ingest, whose rows are kept and whose ``value`` column is replaced)::

    PYTHONPATH=. .venv/bin/python benchmarks/latent_probe.py --encode RUN/encode \
        --eval-ingest EVAL/ingest --template RUN/quality/values.parquet --out OUT/probe
    curate bench --values OUT/probe/values.parquet --annotations ANN.jsonl --baseline linear --out OUT/probe/bench
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch import nn

from curate import atomic
from curate.framestore import iter_catalog_episodes, iter_samples
from curate.shards import decode_sample, shard_paths
from curate.textstore import load_vae
from curate.value.augment import shift_frames
from curate.value.encoding import encode_current_windows, to_vae_input


class Probe(nn.Module):
    """current latent [B, C, 1, h, w] + task index [B] -> values of the current frames [B, 4]."""

    def __init__(self, channels: int, n_tasks: int, width: int = 64, h: int = 4):
        super().__init__()

        def block(cin, stride):
            return [nn.Conv2d(cin, width, 3, stride, 1), nn.GroupNorm(8, width), nn.GELU()]

        self.convs = nn.Sequential(*block(channels, 1), *block(width, 2), *block(width, 2),
                                   nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.task = nn.Embedding(n_tasks, width)
        self.head = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, h))

    def forward(self, cur: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.head(self.convs(cur[:, :, 0]) + self.task(task))


@torch.no_grad()
def image_latents(vae, frames: np.ndarray, idx) -> torch.Tensor:
    """Each frame of ``idx`` encoded alone -> [n, C, 1, h, w]."""
    return torch.cat([vae.encode(to_vae_input(frames, np.asarray(idx[s:s + 64])[:, None])).float()
                      for s in range(0, len(idx), 64)])


def episode_frames(ingest: Path, keys: set[str]):
    """(catalog row, uint8 frames [T, H, W, 3]) of the ingest's episodes in ``keys``."""
    rows = [r for r in pq.read_table(ingest / "episodes.parquet").to_pylist()
            if r["status"] == "ok" and r["episode_key"] in keys]
    return iter_catalog_episodes(ingest, rows)


def load_windows(encode: Path, vae=None, ingest: Path | None = None, copies: int = 0, shift: int = 0, seed: int = 0):
    """(cur [N, C, 1, h, w], targets [N, 4] (current frames; with ``vae``: [N, 1], the anchor
    frame's), task keys, task index [N]) of every shard; with ``vae`` the latent is the image
    latent of the window's anchor frame (``clip[h]``), encoded from ``ingest``'s frames."""
    cur, vals, tasks, where = [], [], [], []
    for p in shard_paths(encode):
        for s in iter_samples(p):
            d = decode_sample(s)
            m = d["meta"]
            cur.append(d["cur"].float() if vae is None else None)
            vals.append(d["values"][1:].float() if vae is None else d["values"][-1:].float())
            tasks.append(m["task_key"])
            where.append((m["episode_key"], int(m["clip"][len(m["clip"]) // 2])))
    if vae is not None:
        rng = np.random.default_rng(seed)
        by_ep: dict[str, list[int]] = {}
        for i, (k, _) in enumerate(where):
            by_ep.setdefault(k, []).append(i)
        lat = [[None] * len(cur) for _ in range(copies + 1)]  # copy 0 as recorded, then the shifted ones
        for row, frames in episode_frames(ingest, set(by_ep)):
            k = row["episode_key"]
            idx = [where[i][1] for i in by_ep[k]]
            for c in range(copies + 1):
                f = frames if c == 0 else shift_frames(frames, *rng.integers(-shift, shift + 1, 2))
                for i, x in zip(by_ep[k], image_latents(vae, f, idx)):
                    lat[c][i] = x
        print(f"[probe] {len(cur)} windows + {copies} shifted copies (±{shift} px)", file=sys.stderr)
        cur = [x for copy in lat for x in copy]
        vals, tasks = vals * (copies + 1), tasks * (copies + 1)
    keys = sorted(set(tasks))
    return torch.stack(cur), torch.stack(vals), keys, torch.tensor([keys.index(k) for k in tasks])


def train(probe: Probe, cur, vals, task, steps: int, batch: int, lr: float, seed: int) -> list[float]:
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
    losses = []
    for step in range(steps):
        i = torch.randint(0, len(cur), (batch,), generator=gen)
        loss = torch.nn.functional.mse_loss(probe(cur[i], task[i]), vals[i])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if (step + 1) % 500 == 0:
            print(f"[probe] step {step + 1}/{steps} loss {np.mean(losses[-500:]):.5f}", file=sys.stderr)
    return losses


@torch.no_grad()
def score(probe: Probe, vae, mode: str, eval_ingest: Path, template: pa.Table, keys: list[str]) -> pa.Table:
    """The template's rows with ``value`` = the probe's value of each frame (from the latent
    anchored at it: the window's current latent, or with ``mode`` 'image' the frame's own)."""
    values: dict[str, np.ndarray] = {}
    for row, frames in episode_frames(eval_ingest, set(template.column("episode_key").to_pylist())):
        task = torch.full((len(frames),), keys.index(row["task_key"]))
        t = np.arange(len(frames))
        cur = image_latents(vae, frames, t) if mode == "image" else encode_current_windows(vae, frames, t, mode=mode)
        values[row["episode_key"]] = probe(cur, task)[:, -1].clamp(0, 1).numpy()  # the value of anchor frame t
    ek = template.column("episode_key").to_pylist()
    fi = template.column("frame_index").to_pylist()
    v = pa.array([float(values[k][f]) for k, f in zip(ek, fi)], pa.float32())
    t = template.set_column(template.schema.get_field_index("value"), template.schema.field("value"), v)
    return t.set_column(t.schema.get_field_index("value_std"), t.schema.field("value_std"),
                        pa.array(np.zeros(len(t), np.float32)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--encode", type=Path, required=True, help="the value encode folder (shards + vae/)")
    ap.add_argument("--eval-ingest", type=Path, required=True)
    ap.add_argument("--latent", choices=("window", "image"), default="window",
                    help="the window's current latent (what the WVM reads) or the anchor frame's image latent")
    ap.add_argument("--ingest", type=Path, help="the value ingest the shards come from (--latent image)")
    ap.add_argument("--copies", type=int, default=0, help="shifted copies of the training windows (--latent image)")
    ap.add_argument("--shift", type=int, default=4, help="max translation of a copy, px")
    ap.add_argument("--template", type=Path, required=True, help="a curate score values.parquet of --eval-ingest")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    t0 = time.monotonic()
    if a.latent == "image" and not a.ingest:
        ap.error("--latent image needs --ingest (the value ingest)")
    if a.steps < 100:
        ap.error("--steps must be at least 100 (the one-cycle schedule warms up over 5 %)")
    if a.copies and a.latent != "image":
        ap.error("--copies needs --latent image")
    vae, info = load_vae(a.encode / "vae")
    mode = "image" if a.latent == "image" else info.get("vae_mode", "window")
    cur, vals, keys, task = load_windows(a.encode, vae if a.latent == "image" else None, a.ingest, a.copies,
                                         a.shift, a.seed)
    print(f"[probe] {len(cur)} windows, latent {tuple(cur.shape[1:])} ({mode}), {len(keys)} tasks", file=sys.stderr)
    probe = Probe(cur.shape[1], len(keys), h=vals.shape[1])
    losses = train(probe, cur, vals, task, a.steps, a.batch, a.lr, a.seed)
    t_train = time.monotonic() - t0
    table = score(probe.eval(), vae, mode, a.eval_ingest, pq.read_table(a.template), keys)
    a.out.mkdir(parents=True, exist_ok=True)
    atomic.write_parquet(a.out / "values.parquet", table)
    atomic.write_json(a.out / "probe.json", {
        "windows": len(cur), "steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed,
        "copies": a.copies, "shift": a.shift, "final_loss": float(np.mean(losses[-200:])), "train_s": round(t_train, 1),
        "total_s": round(time.monotonic() - t0, 1), "encode": str(a.encode), "latent": mode})
    print(f"[probe] loss {np.mean(losses[-200:]):.5f}; train {t_train:.0f} s; values -> {a.out / 'values.parquet'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
