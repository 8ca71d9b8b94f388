"""The text table and the saved encoders of an encode folder.

Text table (``<encode>/text/``):

* ``table.safetensors`` — one tensor per distinct instruction, named by its ``task_key``
  (:func:`curate.stages.ingest.task_key`), bf16 ``[L_i, D]`` trimmed to the true token count
  (including the closing ``</s>``); safetensors metadata ``{"dim": D, "count": n}``;
* ``tasks.json`` — ``{task_key: instruction}``.

Samples refer to a row by ``task_key``; training and scoring pad rows to the model's
``text_len`` with :func:`curate.models.text.pad_embeddings`.

Saved encoders (so training, checkpoints and scoring use exactly the encoders that made the
shards): ``<encode>/vae/`` and ``<encode>/text/encoder/``, each a ``config.json`` plus, for
the small random presets, ``model.safetensors``; for pretrained encoders ``config.json``
records the local path and the sha256 of the weights instead. See
``schemas/encode.schema.json``.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch

from . import atomic
from .models.configs import get_vae_config
from .models.text import TEXT_PRESETS, TextConfig, TextEncoder
from .models.wan_vae import VAEConfig, WanVAE
from .storage import is_remote, local_copy, weights_file

COPY_WEIGHTS_MAX = 256 * 2 ** 20  # VAE weights up to this size are copied into the encode folder


def file_sha256(path: str | Path, limit: int | None = None) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        n = 0
        while True:
            b = f.read(1 << 22)
            if not b:
                break
            h.update(b)
            n += len(b)
            if limit and n >= limit:
                break
    return h.hexdigest()


def dir_sha256(path: str | Path) -> str:
    """Hash of every file under ``path`` (names + contents), sorted by name."""
    h = hashlib.sha256()
    root = Path(path)
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(file_sha256(f).encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- text table
def write_table(text_dir: str | Path, embeddings: dict[str, torch.Tensor], tasks: dict[str, str]) -> Path:
    from safetensors.torch import save

    d = Path(text_dir)
    d.mkdir(parents=True, exist_ok=True)
    dims = {int(e.shape[-1]) for e in embeddings.values()}
    if len(dims) > 1:
        raise ValueError(f"text embeddings of different widths: {dims}")
    tensors = {k: v.detach().to(torch.bfloat16).contiguous().cpu() for k, v in sorted(embeddings.items())}
    meta = {"dim": str(dims.pop() if dims else 0), "count": str(len(tensors))}
    atomic.write_bytes(d / "table.safetensors", save(tensors, metadata=meta))
    atomic.write_json(d / "tasks.json", dict(sorted(tasks.items())))
    return d / "table.safetensors"


def read_table(text_dir: str | Path, dtype=torch.float32) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return {k: v.to(dtype) for k, v in load_file(str(Path(text_dir) / "table.safetensors")).items()}


# ----------------------------------------------------------------------------- encoders
def _write_weights(path: Path, module: torch.nn.Module) -> str:
    from safetensors.torch import save

    sd = {k: v.detach().cpu().clone().contiguous() for k, v in module.state_dict().items()}  # unties shared
    atomic.write_bytes(path, save(sd, metadata={"format": "pt"}))
    return file_sha256(path)


def save_vae(vae_dir: str | Path, model: dict, seed: int, vae_mode: str) -> dict:
    """Build the recipe's VAE and save it under ``vae_dir`` (config.json [+ model.safetensors]).

    ``model``: the recipe's ``model`` section (``vae``: preset name, ``vae_path``: local
    official weights for pretrained runs, or a ``curate pretrain vae`` folder, whose
    ``config.json`` gives the architecture). Returns the saved config.
    """
    d = Path(vae_dir)
    d.mkdir(parents=True, exist_ok=True)
    name = model.get("vae", "vae-small")
    cfg = get_vae_config(name)
    info = {"preset": name, "vae_config": cfg.to_dict(), "vae_mode": vae_mode, "seed": int(seed)}
    if model.get("vae_path"):

        uri = str(model["vae_path"]) if is_remote(model["vae_path"]) else None
        src = local_copy(uri) if uri else Path(model["vae_path"])  # s3://…: a cached read-only copy
        own = src / "config.json" if src.is_dir() else src.parent / "config.json"
        pre = json.loads(own.read_text()) if own.exists() else {}
        if "vae_config" in pre:  # a `curate pretrain vae` folder (or its weights): its own architecture
            cfg = VAEConfig(**pre["vae_config"])
            info.update(preset=pre.get("preset", name), vae_config=cfg.to_dict())
            if src.is_dir():
                src = src / pre.get("weights", "model.safetensors")
        info.update(weights_path=str(src.resolve()), weights_sha256=file_sha256(src))
        if uri:  # another node fetches it into its own cache (storage.weights_file)
            root = local_copy(uri)
            info["weights_uri"] = f"{uri.rstrip('/')}/{src.relative_to(root).as_posix()}" if root.is_dir() else uri
        if src.stat().st_size <= COPY_WEIGHTS_MAX:  # small: copied, so the folder is self-contained
            with atomic.atomic_path(d / ("model" + src.suffix)) as tmp:
                shutil.copyfile(src, tmp)
            info["weights"] = "model" + src.suffix
        else:  # the official 5B-run VAE (~2.8 GB) is referenced where the user keeps it
            info["weights"] = "external"
    else:
        with torch.random.fork_rng():
            torch.manual_seed(int(seed))
            vae = WanVAE(cfg)
        info.update(weights="model.safetensors", weights_sha256=_write_weights(d / "model.safetensors", vae))
    atomic.write_json(d / "config.json", info)
    return info


def load_vae(vae_dir: str | Path, device="cpu"):
    """The VAE saved by :func:`save_vae` (eval mode) and its config json."""
    d = Path(vae_dir)
    info = json.loads((d / "config.json").read_text())
    cfg = VAEConfig(**info["vae_config"])
    if info["weights"] == "external":

        path = weights_file(info)
    else:
        path = d / info["weights"]
    return WanVAE.from_pretrained(path, cfg, device=device), info


def save_text_encoder(enc_dir: str | Path, model: dict) -> dict:
    """Save the recipe's text encoder description (+ weights for the small in-code one).

    ``model.text``: preset name ('text-tiny' | 'umt5-xxl'); ``model.text_path``: local folder
    of the pretrained encoder (umT5-XXL); ``model.text_seed`` seeds the tiny one.
    """
    d = Path(enc_dir)
    d.mkdir(parents=True, exist_ok=True)
    name = model.get("text", "text-tiny")
    cfg = TEXT_PRESETS[name]()
    if cfg.kind != "umt5":
        cfg.seed = int(model.get("text_seed", cfg.seed))
    from dataclasses import asdict

    info = {"preset": name, "text_config": asdict(cfg)}
    if cfg.kind == "umt5":
        if not model.get("text_path"):
            raise ValueError(f"model.text={name!r} needs model.text_path (a local folder)")
        src = Path(model["text_path"])
        info.update(weights="external", weights_path=str(src.resolve()), weights_sha256=dir_sha256(src))
    else:
        enc = TextEncoder.from_config(cfg)
        info.update(weights="model.safetensors", weights_sha256=_write_weights(d / "model.safetensors", enc.model))
    atomic.write_json(d / "config.json", info)
    return info


def load_text_encoder(enc_dir: str | Path, device="cpu"):
    d = Path(enc_dir)
    info = json.loads((d / "config.json").read_text())
    cfg = TextConfig(**info["text_config"])
    if info["weights"] == "external":
        return TextEncoder.from_pretrained(info["weights_path"], device=device, max_length=cfg.max_length), info
    from safetensors.torch import load_file

    enc = TextEncoder.from_config(cfg)
    enc.model.load_state_dict(load_file(str(d / info["weights"])), strict=True)
    enc.model.to(device)
    return enc, info
