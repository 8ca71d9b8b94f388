"""``curate train``: flow-matching training of the WVM on pre-encoded shards.

Output folder (``<output>/train``, layout in ``schemas/train.schema.json``):

* ``encoders/`` — copies of ``<encode>/vae``, ``<encode>/text/encoder`` and the text table
  (``text/``), so a checkpoint is scored with exactly the encoders that made its data;
* ``checkpoints/step_<N>/`` — ``model.safetensors`` + ``config.json`` (``load_wvm``-loadable),
  ``optimizer.safetensors`` (AdamW state tensors ``<param index>.<name>``), ``rng.safetensors``
  (torch CPU/CUDA generator states), ``trainer.json`` (step, data position, lr, numpy RNG,
  config hash, encoder paths/hashes). No pickle anywhere. Written atomically;
  ``latest.json`` names the newest complete one; ``train.keep_checkpoints`` are kept.
* ``final/`` — the last model (``model.safetensors`` + ``config.json`` + ``curate.json``);
* ``log.jsonl`` / ``log.csv`` — one row per optimizer step (loss, value_loss, video_loss,
  lr, grad_norm, samples, steps/s); ``loss.png``; ``val.jsonl`` — validation results;
* ``_manifest.json`` — stage, config hash, inputs, counts, timings.

Optimisation (paper Appendix A): AdamW β (0.9, 0.95), weight decay 0, peak lr
``train.lr`` (1e-4), linear warm-up ``train.warmup_steps`` (500), cosine to
``train.min_lr_ratio`` (0.1) × peak at ``train.steps``, grad-norm clip 1.0, bf16 autocast
on GPU, gradient accumulation: global batch = ``batch_size × grad_accum × workers``.
AdamW runs its ``foreach`` update on CPU too (the same numbers as torch's per-tensor CPU
default, fewer ops). ``train.compile`` compiles the model in place (``model.compile()``:
the state-dict keys, hence checkpoints, are unchanged); worth it where a step is mostly
per-op overhead (the small CPU configs: up to ~1.4× steps/s on this 2-core box, noisy, after a
one-off ~1–2 min compile).
``train.ema_decay`` (default 0 = off) keeps an exponential moving average of the weights
(:mod:`curate.stages.ema`); ``final/`` and validation then use the average, the checkpoints
keep the trained weights plus ``ema.safetensors``.

Determinism: the data order is a function of (seed, epoch) (shard order and a shuffle
buffer, both seeded), the flow-matching noise of step s on rank r comes from a generator
seeded by (seed, r, s), and a checkpoint stores the model, optimizer, step and data
position — so a run killed at any moment and resumed from its last checkpoint logs the
same losses as an uninterrupted one (same seed, same machine, CPU).

Data parallel: ``train.workers > 1`` runs the same loop in ``ray.train.torch.TorchTrainer``
workers (gloo on CPU, NCCL on GPU); each rank reads every ``world``-th sample of the same
global stream and gradients are all-reduced (averaged) before each optimizer step; rank 0
logs and checkpoints into the output folder (a local one must be shared storage on a
multi-node cluster; with ``output: s3://…`` the nodes share nothing: :mod:`.remote_run`).
``train.strategy: fsdp`` shards parameters, gradients and optimizer state instead (FSDP2, one
unit per MoT layer: :mod:`curate.stages.fsdp`), the same update and the same checkpoint format;
with activation checkpointing (``model.grad_checkpointing``) that is how the paper-size model
trains on GPUs.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from .. import atomic, manifest as manifests, outputs
from ..recipe import setting
from ..stage import StageError
from ..ledger import write_errors
from . import fsdp
from .ema import WeightEMA
from .train_config import (MODEL_DEFAULTS, TRAIN_DEFAULTS, TRAIN_OUTPUTS, _encode_dirs, build_model_config,  # noqa: F401
                           lr_at, model_config, seed_step, set_lr, train_config, train_config_hash, train_out_dir)
from .train_data import ShardStream, collate, readable_shards  # noqa: F401
from .train_io import (_copy_encoders, _optimizer_state, _optimizer_tensors, _truncate_log, load_latest,  # noqa: F401
                       log_step, read_log, save_checkpoint, write_csv_and_plot)
from .train_cnn import run_cnn_training
from .remote_run import remote_run, run_remote_group, run_remote_training
from .train_launch import _fit_ray, _ray_loop  # noqa: F401
from .train_validation import _annotations, _ingest_dir, run_validation, validate, validation_episodes  # noqa: F401
from ..storage import is_remote, local_copy

NO_PIXELS_LINE = ("model.arch.value_pixels: the training shards carry no anchor frames (pix); encode them with "
                  "this recipe (`curate ingest --overwrite`, or a new output folder) so each window stores its frame")

log = logging.getLogger(__name__)


def _maybe_self_kill(step: int) -> None:
    """Test hook: ``CURATE_TRAIN_KILL_AT_STEP=N`` SIGKILLs this process right after step N is
    logged (before any checkpoint of that step) — a kill at an arbitrary moment."""
    v = os.environ.get("CURATE_TRAIN_KILL_AT_STEP")
    if v and int(v) == step:
        os.kill(os.getpid(), signal.SIGKILL)


def _claim_output(recipe: dict, out: Path, overwrite: bool):
    """Check, lock and claim the training folder (:func:`curate.outputs.open_output`)."""
    return outputs.open_output(out, "train", guarded=[("encode folder", e) for e in _encode_dirs(recipe)],
                               overwrite=overwrite, config_hash=train_config_hash(recipe), owned=TRAIN_OUTPUTS)


def run_training(recipe: dict, overwrite: bool = False, quiet: bool = False, rank: int = 0, world: int = 1,
                 out_dir: Path | None = None, on_checkpoint=None) -> dict:
    """The training loop (single process, or one rank of a Ray Train group). Returns a summary.
    A single process claims its output folder; in a Ray Train group the driver (:func:`run_train`) does.
    ``on_checkpoint()``: called after each checkpoint is saved (an object-store run publishes it)."""
    if world > 1:
        return _run_training(recipe, quiet, rank, world, out_dir, None, on_checkpoint)
    out = Path(out_dir) if out_dir else train_out_dir(recipe)
    with _claim_output(recipe, out, overwrite) as claim:
        return _run_training(recipe, quiet, rank, world, out, claim, on_checkpoint)


def _run_training(recipe: dict, quiet: bool, rank: int, world: int, out_dir: Path | None, claim,
                  on_checkpoint=None) -> dict:
    import torch

    # why local: these load torch (models, shards, textstore); importing the module stays torch-free
    from ..models.checkpoint import build_wvm, load_wvm
    from ..textstore import read_table

    t_cfg, m_cfg = train_config(recipe), model_config(recipe)
    out = Path(out_dir) if out_dir else train_out_dir(recipe)
    enc_dirs = _encode_dirs(recipe)
    seed = int(setting(recipe, "seed"))
    chash = train_config_hash(recipe)
    if t_cfg["threads"]:
        torch.set_num_threads(int(t_cfg["threads"]))
    dist = None
    if world > 1:
        import torch.distributed as dist  # the group is set up by Ray Train
    if t_cfg["strategy"] not in ("ddp", "fsdp"):
        raise StageError(f"train.strategy must be ddp or fsdp, got {t_cfg['strategy']!r}")
    sharded = dist is not None and t_cfg["strategy"] == "fsdp"
    use_gpu = torch.cuda.is_available() if t_cfg["use_gpu"] is None else bool(t_cfg["use_gpu"])
    device = torch.device("cuda", torch.cuda.current_device()) if use_gpu else torch.device("cpu")
    for enc_dir in enc_dirs:
        if not (enc_dir / "shards" / "index.json").exists():
            raise StageError(f"{enc_dir}: no encoded shards; run `curate ingest` (with encoding) first")

    # --- output folder, resume
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)  # checked and claimed by the caller (_claim_output)
        meta = _copy_encoders(enc_dirs, out)
    if dist is not None:
        dist.barrier()
        if rank != 0:
            meta = _copy_encoders(enc_dirs, out)

    table = read_table(out / "encoders" / "text")
    text_dim = next(iter(table.values())).shape[-1]
    cfg = build_model_config(recipe, text_dim, device.type)

    wan_dir = local_copy(m_cfg["wan_dir"]) if m_cfg["wan_dir"] else None  # s3://…: a cached read-only copy
    if cfg.video_init == "wan":
        from .pretrain import check_wan_dir_encoders  # why local: pretrain loads torch (curate.models)

        check_wan_dir_encoders(wan_dir, meta)
    torch.manual_seed(seed)
    model = build_wvm(cfg, wan_dir=wan_dir, device=device)
    step, epoch, pos, opt_sd = 0, 0, 0, None
    ck = load_latest(out)
    if ck is not None:
        st = json.loads((ck / "trainer.json").read_text())
        if st.get("config_hash") != chash:
            raise StageError(f"{ck}: checkpoint of another configuration; pass --overwrite")
        loaded = load_wvm(ck, device=device)
        model.load_state_dict(loaded.state_dict())
        del loaded
        from safetensors.torch import load_file

        opt_sd = _optimizer_state(load_file(str(ck / "optimizer.safetensors")), st["optimizer"])
        rng = load_file(str(ck / "rng.safetensors"))
        torch.set_rng_state(rng["torch_cpu"])
        step, epoch, pos = int(st["step"]), int(st["epoch"]), int(st["pos"])
        if rank == 0:
            log.info("resuming from %s (step %d)", ck, step)
    if rank == 0:
        _truncate_log(out / "log.jsonl", step)
        prior_files = (outputs.read_manifest(out) or {}).get("files") or ["_manifest.json"]
        manifests.write(out, manifests.started(
            "train", chash, {"train": t_cfg, "model": m_cfg, "wvm_config": cfg.to_dict(), "world": world}, meta,
            files=prior_files, resumed_from_step=step))
    if dist is not None:
        for p in model.parameters():  # identical start on every rank
            dist.broadcast(p.data, 0)
    if sharded:
        fsdp.shard(model, world, device.type)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=float(t_cfg["lr"]), betas=tuple(t_cfg["betas"]),
                            weight_decay=float(t_cfg["weight_decay"]), foreach=None if sharded else True)
    if opt_sd is not None and sharded:
        fsdp.load_optimizer(model, opt, opt_sd)
    elif opt_sd is not None:
        opt.load_state_dict(opt_sd)
    ema = None
    if float(t_cfg["ema_decay"]) > 0:
        ema = WeightEMA([(n, p) for n, p in model.named_parameters() if p.requires_grad], float(t_cfg["ema_decay"]))
        if ck is not None:
            if not (ck / "ema.safetensors").exists():
                raise StageError(f"{ck}: no ema.safetensors to resume train.ema_decay from")
            ema.load(load_file(str(ck / "ema.safetensors")), int(st["ema_updates"]))
    if t_cfg["compile"]:
        if sharded:
            raise StageError("train.compile is not supported with train.strategy: fsdp")
        model.compile()  # in place: the state-dict keys stay the model's

    def gathered(with_opt: bool = True):
        """(model state dict, optimizer state dict) to save: (None = the model's own, …)
        unsharded; with FSDP gathered to rank 0 (a collective: every rank calls it)."""
        if not sharded:
            return None, opt.state_dict() if with_opt else None
        return fsdp.full_state(model, opt if with_opt else None, rank)

    def with_ema(msd, ema_sd):
        """The state dict to ship (final model, validation): trained weights → their EMA."""
        return msd if ema_sd is None else {**(model.state_dict() if msd is None else msd), **ema_sd}

    def unsharded(msd):
        if msd is None:
            return model
        from ..models.wvm import WVM  # why local: loads torch

        full = WVM(cfg).to(device)
        full.load_state_dict(msd)
        return full

    shards, n_samples, shard_errors = readable_shards(enc_dirs)
    if rank == 0:
        write_errors(out / "errors.parquet", shard_errors)
        for e in shard_errors:
            log.warning("train: left out %s: %s", e.item, e.message)
    stream = ShardStream(shards, seed, int(t_cfg["shuffle_buffer"]), rank, world, epoch_size=n_samples or None)
    it = stream.iterate(epoch, pos)
    B, accum, total = int(t_cfg["batch_size"]), int(t_cfg["grad_accum"]), int(t_cfg["steps"])
    text_len = cfg.video.text_len
    gen = torch.Generator(device=device)
    bar = None
    if rank == 0 and not quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc="train", unit="step", dynamic_ncols=True)
    t0, last_print, step0 = time.monotonic(), 0.0, step
    flog = open(out / "log.jsonl", "a") if rank == 0 else None
    model.train()
    try:
        while step < total:
            lr = set_lr(opt, step, t_cfg, total)
            seed_step(gen, seed, rank, step)
            sums = {"loss": 0.0, "value_loss": 0.0, "video_loss": 0.0}
            for _ in range(accum):
                samples = []
                for _ in range(B):
                    s, epoch, pos = next(it)
                    samples.append(s)
                batch = {k: v.to(device) for k, v in collate(samples, table, text_len, cfg.h).items()}
                if cfg.value_pixels and "pix" not in batch:
                    raise StageError(NO_PIXELS_LINE)
                outd = model.training_loss(batch, generator=gen)
                (outd["loss"] / accum).backward()
                for k in sums:
                    sums[k] += float(outd[k].detach()) / accum
            if dist is not None and not sharded:  # FSDP reduce-scatters (averages) itself
                for p in params:
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    dist.all_reduce(p.grad)
                    p.grad /= world
            if dist is not None:
                t = torch.tensor([sums["loss"], sums["value_loss"], sums["video_loss"]], dtype=torch.float64)
                dist.all_reduce(t)
                sums = dict(zip(sums, (t / world).tolist()))
            gn = torch.nn.utils.clip_grad_norm_(params, float(t_cfg["grad_clip"]))
            if hasattr(gn, "full_tensor"):  # FSDP: a DTensor
                gn = gn.full_tensor()
            opt.step()
            opt.zero_grad(set_to_none=True)
            if ema is not None:
                ema.update()
            step += 1
            if world > 1:  # rank 0 took the first of every `world` samples: the step ends world-1 later
                epoch, pos = stream.advance(epoch, pos, world - 1)
            if rank == 0:
                el = time.monotonic() - t0
                row = {"step": step, **sums, "lr": lr, "grad_norm": float(gn),
                       "samples": step * B * accum * world, "epoch": epoch, "elapsed_s": round(el, 3),
                       "steps_per_s": round((step - step0) / max(el, 1e-9), 4)}
                last_print = log_step(flog, bar, row, quiet, last_print, total,
                                      lambda: f"[train] step {step}/{total} loss {sums['loss']:.4f} "
                                              f"(value {sums['value_loss']:.4f}) {row['steps_per_s']:.2f} steps/s")
                _maybe_self_kill(step)
            ck_every, v_every = int(t_cfg["checkpoint_every"]), int(t_cfg["val_every"] or 0)
            do_ck = bool(ck_every and step % ck_every == 0) or step == total
            do_val = bool(v_every and (step % v_every == 0 or step == total))
            if do_ck or do_val:
                msd, osd = gathered(with_opt=do_ck)
                ema_sd = ema.full() if ema is not None else None
                if rank == 0 and do_ck:
                    state = {"step": step, "epoch": epoch, "pos": pos, "lr": lr, "config_hash": chash,
                             "world": world, "batch_size": B, "grad_accum": accum}
                    if ema is not None:
                        state["ema_updates"] = ema.updates
                    save_checkpoint(out, model, osd, state, int(t_cfg["keep_checkpoints"]), meta, msd, ema_sd)
                    if on_checkpoint is not None:
                        on_checkpoint()
                if rank == 0 and do_val:
                    validate(recipe, unsharded(with_ema(msd, ema_sd)), out, step)
                del msd, osd, ema_sd
                if dist is not None:
                    dist.barrier()
    finally:
        if bar is not None:
            bar.close()
        if flog is not None:
            flog.close()
    summary = {"steps": step, "seconds": time.monotonic() - t0, "shards_skipped": len(shard_errors)}
    msd, _ = gathered(with_opt=False)
    ema_sd = ema.full() if ema is not None else None
    if rank == 0:
        from ..models.checkpoint import save_wvm  # why local: loads torch

        msd = with_ema(msd, ema_sd)
        with atomic.atomic_path(out / "final") as tmp:
            save_wvm(model, tmp, metadata=meta, state_dict=msd)
            (tmp / "curate.json").write_text(json.dumps({**meta, "step": step, "config_hash": chash,
                                                         "ema_decay": float(t_cfg["ema_decay"]),
                                                         "encoders_dir": "../encoders"}, indent=2))
        plot = write_csv_and_plot(out)
        rows = read_log(out / "log.jsonl")
        summary.update(final_loss=rows[-1]["loss"] if rows else None, plot=str(plot) if plot else None)
        manifests.write(out, manifests.finished(
            manifests.read(out), "done", counts={"steps": step, "log_rows": len(rows)}, summary=summary,
            files=claim.listing() if claim is not None else None))
    return summary




def run_train(recipe: dict, overwrite: bool = False, quiet: bool = False) -> dict:
    """Entry point of ``curate train``: one process, or ``train.workers`` Ray Train workers."""
    t = train_config(recipe)
    workers = int(t["workers"])
    if workers > 1 and model_config(recipe)["preset"] != "cnn-baseline":
        if is_remote(recipe["output"]):  # nodes share no folder: each rank has its own, rank 0 publishes
            return run_remote_group(recipe, overwrite=overwrite, quiet=quiet)
        out = train_out_dir(recipe)
        with _claim_output(recipe, out, overwrite) as claim:  # checked, locked, cleared once on the driver
            return _fit_ray(recipe, t, out, workers, quiet, claim)  # ranks copy bucket inputs themselves
    if remote_run(recipe):  # an s3://… output or input
        return run_remote_training(recipe, overwrite=overwrite, quiet=quiet)
    if model_config(recipe)["preset"] == "cnn-baseline":  # the no-world-model reference: its own loop
        return run_cnn_training(recipe, overwrite=overwrite, quiet=quiet)
    return run_training(recipe, overwrite=overwrite, quiet=quiet)
