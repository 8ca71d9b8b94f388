"""Training throughput on CPU: the shard reader and the optimizer step, each against its
reference in the same run.

    python benchmarks/train_throughput.py [--preset wvm-tiny] [--steps 400] [--compile]

1. Shard reading: ``curate.framestore.iter_samples`` (ustar headers walked over a memory
   map) vs :mod:`tarfile`, on training shards written by curate's own shard writer
   (random latents [48,1,4,4] bf16 + the window json), µs per sample.
2. A training step of the WVM (``training_loss`` + backward + grad clip + AdamW, batch 32,
   λ = 0 as in the demo recipe, one thread) on batches read and collated from those shards:
   the per-tensor AdamW loop (torch's CPU default) vs ``foreach`` (what ``curate train``
   uses) and, with ``--compile``, ``train.compile`` (``model.compile()``; its one-off
   compile time is printed apart).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from curate.framestore import iter_samples, tarfile_samples
from curate.models.configs import get_wvm_config
from curate.models.wvm import WVM
from curate.shards import BoundedShardWriter, encode_sample, sample_key
from curate.stages.train import ShardStream, collate


def write_shards(d: Path, n: int, seed: int = 0) -> list[Path]:
    g = torch.Generator().manual_seed(seed)
    with BoundedShardWriter(d, "bench", max_samples=500) as w:
        for i in range(n):
            t = int(torch.randint(0, 100, (1,), generator=g))
            meta = {"episode_key": f"ep{i // 25:05d}", "dataset": "bench", "anchor": t, "T": 100,
                    "values": torch.rand(5, generator=g).tolist(), "pattern": "rising",
                    "clip": list(range(9)), "task_key": f"task{i % 3}", "label_source": "time"}
            w.add(sample_key(meta["episode_key"], t, "rising"),
                  encode_sample(torch.randn(48, 1, 4, 4, generator=g), torch.randn(48, 1, 4, 4, generator=g), meta))
    return [d / s["shard"] for s in w.done]


def time_reader(shards: list[Path], fn, reps: int = 3) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        n = sum(len(list(fn(s))) for s in shards)
        best = min(best, (time.perf_counter() - t) / n)
    return best * 1e6


class Trainer:
    """One training setup; ``step`` runs one optimizer step on the next batch of its stream."""

    def __init__(self, preset: str, shards: list[Path], foreach: bool, compile_: bool):
        torch.manual_seed(0)
        self.m = WVM(get_wvm_config(preset, lam=0.0, prefix_p=0.5, prefix_keep_start=True, video_init="scratch"))
        self.m.train()
        if compile_:
            self.m.compile()
        self.params = [p for p in self.m.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.params, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.0, foreach=foreach)
        self.table = {f"task{i}": torch.randn(6, self.m.cfg.video.text_dim, dtype=torch.bfloat16) for i in range(3)}
        self.it = ShardStream(shards, 0, 512).iterate()
        self.gen = torch.Generator()
        self.i = 0

    def step(self) -> None:
        for grp in self.opt.param_groups:
            grp["lr"] = 1e-3 / (1 + 1e-3 * self.i)
        self.gen.manual_seed(self.i)
        batch = collate([next(self.it)[0] for _ in range(32)], self.table, self.m.cfg.video.text_len, self.m.cfg.h)
        self.m.training_loss(batch, generator=self.gen)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        self.i += 1


def steps_per_s(trainers: dict[str, Trainer], steps: int, rounds: int = 5) -> dict[str, float]:
    """Median steps/s of each setup over ``rounds`` interleaved rounds (a shared machine's
    speed drifts within seconds: interleaving exposes every setup to the same drift)."""
    rates: dict[str, list[float]] = {k: [] for k in trainers}
    for _ in range(rounds):
        for k, tr in trainers.items():
            t = time.perf_counter()
            for _ in range(steps):
                tr.step()
            rates[k].append(steps / (time.perf_counter() - t))
    return {k: sorted(v)[len(v) // 2] for k, v in rates.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="wvm-tiny")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=1000, help="steps per setup, over 5 rounds")
    ap.add_argument("--compile", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        shards = write_shards(Path(tmp), a.samples)
        ref, fast = time_reader(shards, tarfile_samples), time_reader(shards, iter_samples)
        print(f"shard reading: tarfile {ref:.1f} us/sample, curate {fast:.1f} us/sample -> {ref / fast:.2f}x")
        trainers = {"loop": Trainer(a.preset, shards, False, False), "foreach": Trainer(a.preset, shards, True, False)}
        if a.compile:
            trainers["compile"] = Trainer(a.preset, shards, True, True)
        first = {}
        for k, tr in trainers.items():  # warm-up; the first compiled step compiles
            t = time.perf_counter()
            tr.step()
            first[k] = time.perf_counter() - t
            for _ in range(10):
                tr.step()
        r = steps_per_s(trainers, a.steps // 5)
        print(f"{a.preset} train step (batch 32, data included; median of 5 interleaved rounds): per-tensor "
              f"AdamW {r['loop']:.1f} steps/s, foreach {r['foreach']:.1f} steps/s -> {r['foreach'] / r['loop']:.2f}x")
        if a.compile:
            print(f"  train.compile: {r['compile']:.1f} steps/s -> {r['compile'] / r['loop']:.2f}x the reference, "
                  f"{r['compile'] / r['foreach']:.2f}x foreach; first step (compile) {first['compile']:.0f} s")

if __name__ == "__main__":
    main()
