"""Configuration of ``curate train``: the ``train:`` / ``model:`` defaults and their resolution
from a recipe, the lr schedule (and the per-step lr / noise-seed helpers the training loops
share), the WVM config a recipe builds, the output/encode folders and the config hash."""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

from ..manifest import config_digest
from ..manifest import read as read_manifest
from ..storage import is_remote, join, read_json
from ..recipe import section_defaults, setting
from ..stage import StageError

TRAIN_DEFAULTS = section_defaults("train")  # recipe.schema.json $defs.train: the defaults, written once
# the model keys a training run reads (and hashes); their defaults from $defs.model
MODEL_DEFAULTS = {k: section_defaults("model")[k] for k in (
    "preset", "head", "lam", "prefix_p", "prefix_keep_start", "prefix_noise", "video_init", "freeze_video", "wan_dir",
    "tau_sampling", "grad_checkpointing", "attn_impl", "arch")}


# what a training folder holds besides the manifest, ledger and errors.parquet (--overwrite clears them)
TRAIN_OUTPUTS = ("checkpoints", "final", "latest.json", "log.jsonl", "log.csv", "loss.png", "val.jsonl", "encoders",
                 "_ray")


def train_config(recipe: dict) -> dict:
    return {**TRAIN_DEFAULTS, **(recipe.get("train") or {})}


def model_config(recipe: dict) -> dict:
    m = recipe.get("model") or {}
    return {k: m.get(k, v) for k, v in MODEL_DEFAULTS.items()}


def lr_at(step: int, peak: float, warmup: int, total: int, min_ratio: float) -> float:
    """lr of optimizer step ``step`` (0-based): linear warm-up, then cosine to min_ratio*peak."""
    if warmup > 0 and step < warmup:
        return peak * (step + 1) / warmup
    span = max(total - warmup, 1)
    p = min(max(step - warmup, 0) / span, 1.0)
    return peak * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def set_lr(opt, step: int, t_cfg: dict, total: int) -> float:
    """Set every param group of ``opt`` to :func:`lr_at` of ``step`` (from ``t_cfg``); returns it."""
    lr = lr_at(step, float(t_cfg["lr"]), int(t_cfg["warmup_steps"]), total, float(t_cfg["min_lr_ratio"]))
    for g in opt.param_groups:
        g["lr"] = lr
    return lr


def seed_step(gen, seed: int, tag, step: int) -> None:
    """Seed ``gen`` for one optimizer step from (seed, tag, step) (tag: the rank, or a name)."""
    gen.manual_seed(int.from_bytes(hashlib.sha256(f"{seed}:{tag}:{step}".encode()).digest()[:7], "big"))


def build_model_config(recipe: dict, text_dim: int | None = None, device_type: str = "cpu"):
    from ..models.configs import get_wvm_config  # why local: curate.models loads torch

    m, t = model_config(recipe), train_config(recipe)
    video_init = m["video_init"] or ("wan" if m["wan_dir"] else "scratch")
    bf16 = (device_type == "cuda") if t["bf16"] is None else bool(t["bf16"])
    try:
        cfg = get_wvm_config(m["preset"], m["arch"], head=m["head"], lam=float(m["lam"]), prefix_p=float(m["prefix_p"]),
                             prefix_keep_start=bool(m["prefix_keep_start"]), prefix_noise=float(m["prefix_noise"]),
                             video_init=video_init, freeze_video=bool(m["freeze_video"]),
                             tau_sampling=m["tau_sampling"], grad_checkpointing=bool(m["grad_checkpointing"]),
                             attn_impl=m["attn_impl"], bf16=bf16)
    except (KeyError, TypeError) as e:
        raise StageError(f"model: {e}") from None
    if text_dim is not None and cfg.video.text_dim != text_dim:
        raise StageError(f"model {m['preset']}: text_dim {cfg.video.text_dim} != text encoder width {text_dim}")
    return cfg


def train_out_dir(recipe: dict) -> Path | str:
    return join(recipe["output"], "train")


def encode_uris(recipe: dict) -> list[str]:
    """``train.encode_dir``: one encode folder or a list of them (ingest runs of other corpora,
    encoded with the same VAE and text encoder); default <output>/encode. Paths or URIs, as given."""
    d = (recipe.get("train") or {}).get("encode_dir")
    if not d:
        return [str(recipe["output"]).rstrip("/") + "/encode"]
    return [str(x) for x in ([d] if isinstance(d, (str, Path)) else d)]


def _encode_dirs(recipe: dict) -> list[Path]:
    """:func:`encode_uris` as local folders."""
    return [Path(x) for x in encode_uris(recipe)]


def _config_hash_of(folder: str) -> str | None:
    """The config hash in a stage folder's manifest (a local path, or a URI: s3://…)."""
    m = (read_json(join(folder, "_manifest.json")) or {}) if is_remote(folder) else read_manifest(folder)
    return m.get("config_hash")


def train_config_hash(recipe: dict) -> str:
    """What a training run is: its settings and the encode runs it reads (their config hashes), not where
    those folders are (a local cached copy of a bucket's encode folder is the same run)."""
    t = {k: v for k, v in train_config(recipe).items()
         if k not in ("steps", "checkpoint_every", "keep_checkpoints", "log_every", "threads", "compile", "val_every",
                      "val_episodes", "val_max_episodes", "use_gpu", "encode_dir", "ingest_dir")}
    hashes = [_config_hash_of(u) for u in encode_uris(recipe)]
    blob = {"train": t, "model": model_config(recipe), "seed": setting(recipe, "seed"),
            "encode_config_hash": hashes[0] if len(hashes) == 1 else hashes}
    return config_digest(blob)


