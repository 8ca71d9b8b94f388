"""``curate train`` for ``model.preset: cnn-baseline`` (:mod:`curate.models.cnn_value`): a value
regressor with no world model, trained on the ingest frame store (not on encoded latents).

Data: the catalog episodes with ``status == 'ok'`` and ``pool`` in ``encode.pools`` (default
``['train']``) — the episodes the encode stage would turn into WVM windows —, their frames from
the frame store (``train.ingest_dir`` or ``<output>/ingest``) and the same targets:
:func:`curate.stages.encode.episode_progress` (t/(T-1) for successful demonstrations, or the
source's ``progress_labels``; unlabeled failures are skipped). A training window is ``context``
consecutive frames at a uniformly drawn (episode, start) with a rewinding pattern from
:func:`curate.value.augment.choose_pattern` (``encode.rewind_ratio`` / ``plateau_ratio``, as
the WVM's windows): *rising* as recorded, *descending* frames and targets reversed, *plateau*
one frame repeated with its value. Augmentation: one random ±``shift`` px translation per
window. Loss: MSE over every position of the window (the causal transformer makes position i
a prediction from frames ≤ i).

Optimisation: AdamW (``train.betas``, ``train.weight_decay``), ``train.lr`` with the WVM's
warm-up + cosine schedule (:func:`curate.stages.train.lr_at`), grad clip ``train.grad_clip``,
optional ``train.ema_decay``. The output folder has the WVM's layout where it applies:
``encoders/`` (text encoder + table: the model reads the task text; there is no VAE),
``checkpoints/step_<N>/`` (``model.safetensors``, ``optimizer.safetensors``, ``trainer.json``;
a rerun resumes from the newest), ``final/`` (loadable by ``curate score``), ``log.jsonl`` /
``log.csv`` / ``loss.png`` and ``_manifest.json``. Not supported here: Ray workers, FSDP,
in-loop validation (``train.val_every``), torch.compile.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from .. import atomic, manifest as manifests, outputs
from ..framestore import decode_frames, iter_samples
from ..manifest import config_digest
from ..recipe import setting
from ..stage import StageError
from ..value.augment import choose_pattern, random_shifts
from .ema import WeightEMA
from .encode import encode_config, encoder_config, episode_progress, progress_labels_path, read_progress_labels
from .train_config import TRAIN_OUTPUTS, model_config, seed_step, set_lr, train_config, train_out_dir
from .train_io import (_optimizer_state, _optimizer_tensors, _truncate_log, log_step, read_log, write_csv_and_plot,
                       write_latest)
from .train_validation import _ingest_dir


def _episodes(recipe: dict, ingest: Path) -> list[dict]:
    """Training episodes: {key, task_key, task, frames [T,R,R,3] uint8, progress [T] float32}."""
    import pyarrow.parquet as pq

    cat_path = ingest / "episodes.parquet"
    if not cat_path.exists():
        raise StageError(f"{cat_path}: no ingest catalog; run `curate ingest` first")
    pools = set(encode_config(recipe)["pools"])
    rows = [r for r in pq.read_table(cat_path).to_pylist()
            if r["status"] == "ok" and (r["pool"] or "train") in pools]
    label_files = {s["name"]: progress_labels_path(s) for s in recipe["sources"] if s.get("progress_labels")}
    labels = {ds: read_progress_labels(p) for ds, p in label_files.items()}
    by_shard: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_shard.setdefault(r["frames_shard"], {})[r["episode_key"]] = r
    out = []
    for shard in sorted(by_shard):
        want = by_shard[shard]
        for s in iter_samples(ingest / "frames" / shard):
            r = want.get(s["__key__"])
            if r is None:
                continue
            meta = json.loads(s["json"])
            frames = decode_frames(s["frames.safetensors"])
            lab = labels.get(r["dataset"], {}).get(int(r["episode_index"])) if r["dataset"] in labels else None
            prog, _ = episode_progress(len(frames), r["success"], lab, meta["source_index"])
            if prog is None or len(frames) == 0:
                continue
            out.append({"key": r["episode_key"], "task_key": r["task_key"], "task": r["task"] or "",
                        "frames": frames, "progress": np.asarray(prog, np.float32)})
    if not out:
        raise StageError("cnn-baseline: no labelled training episodes in the catalog's training pools")
    return sorted(out, key=lambda e: e["key"])


def _text_table(recipe: dict, episodes: list[dict], enc_dir: Path) -> dict:
    """Save the recipe's text encoder + a table of the training tasks in ``enc_dir`` (the
    layout ``curate score`` loads next to a checkpoint); returns {task_key: [L, D]}."""
    import torch

    from ..textstore import load_text_encoder, read_table, save_text_encoder, write_table  # why local: loads torch

    if not (enc_dir / "text" / "table.safetensors").exists():
        with atomic.atomic_path(enc_dir) as tmp:
            save_text_encoder(tmp / "text_encoder", encoder_config(recipe))
            enc, _ = load_text_encoder(tmp / "text_encoder")
            tasks = {e["task_key"]: e["task"] for e in episodes}
            keys = sorted(tasks)
            embs = dict(zip(keys, enc.encode([tasks[k] for k in keys])))
            write_table(tmp / "text", {k: v.to(torch.bfloat16) for k, v in embs.items()}, tasks)
    return read_table(enc_dir / "text")


def _config_hash(recipe: dict) -> str:
    t = {k: v for k, v in train_config(recipe).items()
         if k not in ("steps", "checkpoint_every", "keep_checkpoints", "log_every", "threads", "compile")}
    blob = {"train": t, "model": model_config(recipe), "seed": setting(recipe, "seed"),
            "encode": {k: (recipe.get("encode") or {}).get(k) for k in ("rewind_ratio", "plateau_ratio", "pools")},
            "text": {k: (recipe.get("model") or {}).get(k) for k in ("text", "text_path", "text_seed")}}
    return config_digest(blob)


def sample_batch(episodes: list[dict], rng: np.random.Generator, B: int, L: int, rewind: float,
                 plateau: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """B training windows → (frames uint8 [B, L, R, R, 3], targets [B, L], task keys)."""
    fr, tg, keys = [], [], []
    for _ in range(B):
        e = episodes[int(rng.integers(len(episodes)))]
        T = len(e["frames"])
        s = int(rng.integers(max(T - L, 0) + 1))
        idx = np.clip(np.arange(s, s + L), 0, T - 1)
        pat = choose_pattern(rng, rewind, plateau)
        if pat == "descending":
            idx = idx[::-1]
        elif pat == "plateau":
            idx = np.full(L, idx[int(rng.integers(L))])
        fr.append(e["frames"][idx])
        tg.append(e["progress"][idx])
        keys.append(e["task_key"])
    return np.stack(fr), np.stack(tg).astype(np.float32), keys


def run_cnn_training(recipe: dict, overwrite: bool = False, quiet: bool = False, out_dir: Path | None = None,
                     on_checkpoint=None) -> dict:
    """``curate train`` for ``model.preset: cnn-baseline``: the output folder (``out_dir``, default
    <output>/train) checked, locked and claimed as for the WVM (:func:`curate.outputs.open_output`),
    then the loop (resumes). ``on_checkpoint()``: called after each checkpoint is saved."""
    if int(train_config(recipe)["workers"]) > 1:
        raise StageError("model.preset cnn-baseline trains in one process (train.workers: 1)")
    out = Path(out_dir) if out_dir else train_out_dir(recipe)
    with outputs.open_output(out, "train", guarded=[("ingest folder", _ingest_dir(recipe))],
                             overwrite=overwrite, config_hash=_config_hash(recipe), owned=TRAIN_OUTPUTS) as claim:
        return _run_cnn_training(recipe, quiet, claim, out, on_checkpoint)


def _run_cnn_training(recipe: dict, quiet: bool, claim, out: Path, on_checkpoint) -> dict:
    import torch
    from safetensors.torch import load_file, save_file

    # why local: curate.models loads torch, like the imports above
    from ..models import cnn_value as C
    from ..models.text import pad_embeddings

    t_cfg, m_cfg = train_config(recipe), model_config(recipe)
    seed, chash = int(setting(recipe, "seed")), _config_hash(recipe)
    if t_cfg["threads"]:
        torch.set_num_threads(int(t_cfg["threads"]))
    t_load = time.monotonic()
    ingest = _ingest_dir(recipe)
    episodes = _episodes(recipe, ingest)
    table = _text_table(recipe, episodes, out / "encoders")
    text_dim = next(iter(table.values())).shape[-1]
    try:
        cfg = C.get_config(m_cfg["arch"], text_dim=text_dim)
    except (KeyError, TypeError) as e:
        raise StageError(f"model: {e}") from None
    torch.manual_seed(seed)
    model = C.CNNValueModel(cfg)
    params = [p for p in model.parameters()]
    opt = torch.optim.AdamW(params, lr=float(t_cfg["lr"]), betas=tuple(t_cfg["betas"]),
                            weight_decay=float(t_cfg["weight_decay"]))
    ema = None
    if float(t_cfg["ema_decay"]) > 0:
        ema = WeightEMA(list(model.named_parameters()), float(t_cfg["ema_decay"]))
    step = 0
    rng = np.random.default_rng([seed, 7])
    latest = out / "latest.json"
    if latest.exists():
        ck = out / json.loads(latest.read_text())["path"]
        st = json.loads((ck / "trainer.json").read_text())
        if st["config_hash"] != chash:
            raise StageError(f"{ck}: checkpoint of another configuration; pass --overwrite")
        model.load_state_dict(load_file(str(ck / "model.safetensors")))
        opt.load_state_dict(_optimizer_state(load_file(str(ck / "optimizer.safetensors")), st["optimizer"]))
        if ema is not None:
            ema.load(load_file(str(ck / "ema.safetensors")), int(st["ema_updates"]))
        step = int(st["step"])
        rng.bit_generator.state = st["numpy_rng"]
    tkeys = sorted(table)
    meta = {"preset": C.PRESET, "input": "frames (ingest frame store), no VAE",
            "ingest_dir": str(ingest.resolve()), "episodes": len(episodes),
            "text_encoder": {"preset": json.loads((out / "encoders" / "text_encoder" / "config.json").read_text())
                             ["preset"], "dir": str((out / "encoders" / "text_encoder").resolve())},
            "vae": None, "encoders_dir": "encoders"}
    _truncate_log(out / "log.jsonl", step)
    manifests.write(out, manifests.started(
        "train", chash, {"train": t_cfg, "model": m_cfg, "cnn_value_config": cfg.to_dict()}, meta,
        files=claim.prior_files, resumed_from_step=step, load_s=round(time.monotonic() - t_load, 2)))
    B, L, total = int(t_cfg["batch_size"]), int(cfg.context), int(t_cfg["steps"])
    rewind, plateau = float(setting(recipe, "encode.rewind_ratio")), float(setting(recipe, "encode.plateau_ratio"))
    gen = torch.Generator()
    flog = open(out / "log.jsonl", "a")
    t0, last_print, step0 = time.monotonic(), 0.0, step

    def checkpoint(st: int) -> None:
        d = out / "checkpoints" / f"step_{st:07d}"
        with atomic.atomic_path(d) as tmp:
            C.save(model, tmp, metadata=meta)
            ten, sc = _optimizer_tensors(opt.state_dict())
            save_file(ten, str(tmp / "optimizer.safetensors"))
            if ema is not None:
                save_file(ema.full(), str(tmp / "ema.safetensors"))
            (tmp / "trainer.json").write_text(json.dumps(
                {"step": st, "config_hash": chash, "optimizer": sc, "numpy_rng": rng.bit_generator.state,
                 "ema_updates": ema.updates if ema is not None else 0}, default=float))
        write_latest(out, st, d)
        for old in sorted((out / "checkpoints").glob("step_*"))[:-max(int(t_cfg["keep_checkpoints"]), 1)]:
            shutil.rmtree(old, ignore_errors=True)
        if on_checkpoint is not None:
            on_checkpoint()

    model.train()
    try:
        while step < total:
            lr = set_lr(opt, step, t_cfg, total)
            seed_step(gen, seed, "cnn", step)
            fr, tg, keys = sample_batch(episodes, rng, B, L, rewind, plateau)
            x = random_shifts(torch.from_numpy(fr).float(), int(cfg.shift), gen)  # float 0..255 [B, L, R, R, 3]
            text, lens = pad_embeddings([table[k] for k in keys], cfg.text_len)
            pred = model(x, text, lens)
            loss = torch.nn.functional.mse_loss(pred, torch.from_numpy(tg))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(params, float(t_cfg["grad_clip"]))
            opt.step()
            if ema is not None:
                ema.update()
            step += 1
            el = time.monotonic() - t0
            lv = float(loss.detach())
            row = {"step": step, "loss": lv, "value_loss": lv, "video_loss": 0.0, "lr": lr,
                   "grad_norm": float(gn), "samples": step * B, "elapsed_s": round(el, 3),
                   "steps_per_s": round((step - step0) / max(el, 1e-9), 4)}
            last_print = log_step(flog, None, row, quiet, last_print, total,
                                  lambda: f"[train cnn-baseline] step {step}/{total} loss {row['loss']:.4f} "
                                          f"{row['steps_per_s']:.2f} steps/s")
            ck_every = int(t_cfg["checkpoint_every"])
            if (ck_every and step % ck_every == 0) or step == total:
                checkpoint(step)
    finally:
        flog.close()
    final_sd = None if ema is None else {**model.state_dict(), **ema.full()}
    with atomic.atomic_path(out / "final") as tmp:
        C.save(model, tmp, metadata=meta, state_dict=final_sd)
        (tmp / "curate.json").write_text(json.dumps({**meta, "step": step, "config_hash": chash,
                                                     "ema_decay": float(t_cfg["ema_decay"])}, indent=2))
    plot = write_csv_and_plot(out)
    rows = read_log(out / "log.jsonl")
    summary = {"steps": step, "seconds": time.monotonic() - t0, "final_loss": rows[-1]["loss"] if rows else None,
               "plot": str(plot) if plot else None, "episodes": len(episodes), "tasks": tkeys}
    manifests.write(out, manifests.finished(manifests.read(out), "done", counts={"steps": step, "log_rows": len(rows)},
                                            summary=summary, files=claim.listing()))
    return summary
