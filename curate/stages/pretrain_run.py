"""The resumable optimisation loop shared by ``curate pretrain vae`` and ``curate pretrain video``.

A run folder (``<output>/pretrain/_runs/<name>/``) holds ``checkpoints/step_<N>/``
(``model.safetensors``, ``optimizer.safetensors``, ``rng.safetensors``, ``trainer.json``),
``latest.json``, ``log.jsonl`` / ``log.csv`` / ``loss.png`` and ``_manifest.json`` — the
format of ``curate train`` (:mod:`curate.stages.train`, whose optimizer↔safetensors, log and
plot helpers this reuses). The data position of a step is a function of (seed, step) or is
given by the caller's ``data_state`` (stored in ``trainer.json``), and the noise of step s
comes from a generator seeded by (seed, s): a run killed at any moment and resumed from its
last checkpoint logs the same losses as an uninterrupted one (same machine, CPU).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

from .. import atomic, outputs
from ..manifest import config_digest
from ..stage import StageError
from .train import _maybe_self_kill
from .train_config import set_lr
from .train_io import (_optimizer_state, _optimizer_tensors, _truncate_log, load_latest, log_step, read_log,
                       write_csv_and_plot, write_latest)

RUN_FILES = ("checkpoints", "latest.json", "log.jsonl", "log.csv", "loss.png", "_manifest.json")


config_hash = config_digest  # the one config hash (curate.manifest)


def step_seed(seed: int, step: int, salt: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{salt}:{seed}:{step}".encode()).digest()[:7], "big")


def claim_run(out: Path, chash: str, overwrite: bool, what: str, guarded=()):
    """Check, lock and claim a run folder like every stage's output (:func:`curate.outputs.open_output`:
    never a source or an input, only a folder ``what`` wrote, another configuration refused without
    --overwrite, which deletes only the run's own files). A context manager: hold it for the run."""
    return outputs.open_output(out, what, guarded=guarded, overwrite=overwrite, config_hash=chash, owned=RUN_FILES)


def save_checkpoint(out: Path, step: int, model_sd: dict, opt_sd: dict, state: dict, keep: int) -> Path:
    import torch
    from safetensors.torch import save_file

    ck_dir = out / "checkpoints"
    final = ck_dir / f"step_{step:07d}"
    with atomic.atomic_path(final) as tmp:
        tmp.mkdir(parents=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in model_sd.items()}, str(tmp / "model.safetensors"))
        ten, sc = _optimizer_tensors(opt_sd)
        save_file(ten, str(tmp / "optimizer.safetensors"))
        save_file({"torch_cpu": torch.get_rng_state()}, str(tmp / "rng.safetensors"))
        (tmp / "trainer.json").write_text(json.dumps({**state, "step": step, "optimizer": sc}, indent=2, default=float))
    write_latest(out, step, final)
    for old in sorted(ck_dir.glob("step_*"))[:-max(int(keep), 1)]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def run_loop(out: Path, *, chash: str, model, params: list, loss_fn: Callable[[int, object], dict], cfg: dict,
             seed: int, what: str, manifest: dict, data_state: Callable[[], dict] | None = None,
             restore_data: Callable[[dict], None] | None = None, quiet: bool = False,
             on_checkpoint: Callable[[], None] | None = None) -> dict:
    """Optimise ``params`` of ``model`` for ``cfg['steps']`` steps, resuming from the run's last
    checkpoint. ``loss_fn(step, generator)`` -> {"loss": tensor, other scalar tensors...};
    ``data_state()`` / ``restore_data(state)`` save / restore the caller's data position;
    ``on_checkpoint()`` runs after each checkpoint is saved (an object-store run publishes it).
    cfg: steps, lr, warmup_steps, min_lr_ratio, betas, weight_decay, grad_clip,
    checkpoint_every, keep_checkpoints, threads. Returns a summary."""
    import torch
    from safetensors.torch import load_file

    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    opt = torch.optim.AdamW(params, lr=float(cfg["lr"]), betas=tuple(cfg["betas"]),
                            weight_decay=float(cfg["weight_decay"]), foreach=True)
    step = 0
    ck = load_latest(out)
    if ck is not None:
        st = json.loads((ck / "trainer.json").read_text())
        if st.get("config_hash") != chash:
            raise StageError(f"{ck}: checkpoint of another configuration; pass --overwrite")
        model.load_state_dict(load_file(str(ck / "model.safetensors")), strict=True)
        opt.load_state_dict(_optimizer_state(load_file(str(ck / "optimizer.safetensors")), st["optimizer"]))
        torch.set_rng_state(load_file(str(ck / "rng.safetensors"))["torch_cpu"])
        step = int(st["step"])
        if restore_data is not None:
            restore_data(st.get("data", {}))
    _truncate_log(out / "log.jsonl", step)
    atomic.write_json(out / "_manifest.json", {**manifest, "stage": what, "config_hash": chash, "status": "running",
                                               "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                               "resumed_from_step": step})
    total = int(cfg["steps"])
    gen = torch.Generator()
    bar = None
    if not quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc=what, unit="step", dynamic_ncols=True)
    t0, last_print, step0 = time.monotonic(), 0.0, step
    model.train()
    with open(out / "log.jsonl", "a") as flog:
        try:
            while step < total:
                lr = set_lr(opt, step, cfg, total)
                gen.manual_seed(step_seed(seed, step, what))
                losses = loss_fn(step, gen)
                losses["loss"].backward()
                gn = torch.nn.utils.clip_grad_norm_(params, float(cfg["grad_clip"]))
                opt.step()
                opt.zero_grad(set_to_none=True)
                step += 1
                el = time.monotonic() - t0
                row = {"step": step, **{k: float(v.detach()) for k, v in losses.items()}, "lr": lr,
                       "grad_norm": float(gn), "elapsed_s": round(el, 3),
                       "steps_per_s": round((step - step0) / max(el, 1e-9), 4)}
                last_print = log_step(flog, bar, row, quiet, last_print, total,
                                      lambda: f"[{what}] step {step}/{total} loss {row['loss']:.4f} "
                                              f"{row['steps_per_s']:.2f} steps/s, "
                                              f"ETA {(total - step) / max(row['steps_per_s'], 1e-9):.0f} s")
                _maybe_self_kill(step)
                every = int(cfg["checkpoint_every"] or 0)
                if (every and step % every == 0) or step == total:
                    state = {"config_hash": chash, "lr": lr, "data": data_state() if data_state else {}}
                    save_checkpoint(out, step, model.state_dict(), opt.state_dict(), state,
                                    int(cfg["keep_checkpoints"]))
                    if on_checkpoint is not None:
                        on_checkpoint()
        finally:
            if bar is not None:
                bar.close()
    plot = write_csv_and_plot(out)
    rows = read_log(out / "log.jsonl")
    return {"steps": step, "seconds": round(time.monotonic() - t0, 1),
            "final_loss": rows[-1]["loss"] if rows else None, "plot": str(plot) if plot else None}


def finish(out: Path, summary: dict) -> None:
    man = json.loads((out / "_manifest.json").read_text())
    man.update(status="done", finished_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), summary=summary,
               files=sorted(set(outputs.owned_files(out, RUN_FILES)) | {"_manifest.json"}))
    atomic.write_json(out / "_manifest.json", man)
