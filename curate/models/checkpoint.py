"""Checkpoints: safetensors + json only (no pickle); ``.pth`` via ``torch.load(weights_only=True)``.

``save_wvm(model, dir)``            -> ``dir/model.safetensors`` + ``dir/config.json``
``load_wvm(dir, device='cpu') -> WVM``
``load_state_dict_file(path) -> dict``   (.safetensors, a sharded ``*.index.json`` or its
                                        folder, or .pth/.pt with weights_only=True)
``save_sharded(state_dict, dir, max_shard_bytes, prefix='diffusion_pytorch_model')``
                                        writes the HF sharded layout (used to fake Wan dirs)
``load_wan_video(model, wan_dir, strict=True)``  official Wan2.2 DiT weights -> ``model.video``
``build_wvm(cfg, wan_dir=None) -> WVM``  video stream from Wan (cfg.video_init == 'wan') or
                                        random ('scratch'); the value stream is always fresh
                                        (its Wan-style init, see ``wvm.py``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .wvm import WVM, WVMConfig

WAN_INDEX = "diffusion_pytorch_model.safetensors.index.json"


def save_wvm(model: WVM, path, metadata: dict | None = None, state_dict: dict | None = None) -> Path:
    """``state_dict`` replaces ``model.state_dict()`` (a gathered FSDP state)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().contiguous().cpu() for k, v in (state_dict or model.state_dict()).items()}
    save_file(sd, str(path / "model.safetensors"), metadata={"format": "pt", "curate": "wvm"})
    cfg = {"wvm_config": model.cfg.to_dict(), **({"metadata": metadata} if metadata else {})}
    (path / "config.json").write_text(json.dumps(cfg, indent=2))
    return path


def load_wvm(path, device="cpu", dtype=None) -> WVM:
    path = Path(path)
    cfg = WVMConfig.from_dict(json.loads((path / "config.json").read_text())["wvm_config"])
    with torch.device("meta"):
        model = WVM(cfg)
    sd = load_file(str(path / "model.safetensors"), device=str(device))
    model.load_state_dict(sd, strict=True, assign=True)
    if cfg.freeze_video:
        model.freeze_video(True)
    return model.to(dtype) if dtype is not None else model


def load_state_dict_file(path) -> dict:
    """Load a state dict from .safetensors, a sharded index (file or its folder) or .pth."""
    path = Path(path)
    if path.is_dir():
        idx = path / WAN_INDEX
        if idx.exists():
            path = idx
        else:
            cands = sorted(path.glob("*.safetensors.index.json")) or sorted(path.glob("*.safetensors"))
            if len(cands) != 1:
                raise FileNotFoundError(f"no unique checkpoint in {path}: {cands}")
            path = cands[0]
    name = path.name
    if name.endswith(".index.json"):
        index = json.loads(path.read_text())
        shards = sorted(set(index["weight_map"].values()))
        sd = {}
        for s in shards:
            sd.update(load_file(str(path.parent / s)))
        missing = set(index["weight_map"]) - set(sd)
        if missing:
            raise KeyError(f"index lists tensors absent from shards: {sorted(missing)[:5]}")
        return sd
    if name.endswith(".safetensors"):
        return load_file(str(path))
    if name.endswith((".pth", ".pt", ".bin")):
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        return sd
    raise ValueError(f"unknown checkpoint format: {path}")


def save_sharded(sd: dict, path, max_shard_bytes: int = 5 * 2 ** 30,
                 prefix: str = "diffusion_pytorch_model") -> Path:
    """Write ``{prefix}-0000i-of-0000N.safetensors`` + ``{prefix}.safetensors.index.json``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    shards, cur, size = [], {}, 0
    for k, v in sd.items():
        nb = v.numel() * v.element_size()
        if cur and size + nb > max_shard_bytes:
            shards.append(cur)
            cur, size = {}, 0
        cur[k] = v.detach().contiguous().cpu()
        size += nb
    if cur:
        shards.append(cur)
    n = len(shards)
    weight_map, total = {}, 0
    for i, s in enumerate(shards):
        fname = f"{prefix}-{i + 1:05d}-of-{n:05d}.safetensors"
        save_file(s, str(path / fname), metadata={"format": "pt"})
        for k, v in s.items():
            weight_map[k] = fname
            total += v.numel() * v.element_size()
    (path / f"{prefix}.safetensors.index.json").write_text(
        json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))
    return path


def load_wan_video(model: WVM, wan_dir, strict: bool = True):
    """Load official Wan2.2 DiT weights (sharded safetensors + index, a single safetensors, or
    a .pth) into ``model.video`` with strict key matching; tensors keep the model's dtype."""
    sd = load_state_dict_file(wan_dir)
    ref = model.video.state_dict()
    sd = {k: v.to(ref[k].dtype) if k in ref else v for k, v in sd.items()}
    return model.video.load_state_dict(sd, strict=strict)


def build_wvm(cfg: WVMConfig, wan_dir=None, device="cpu") -> WVM:
    model = WVM(cfg).to(device)
    if cfg.video_init == "wan":
        if wan_dir is None:
            raise ValueError("video_init='wan' needs wan_dir (or set video_init='scratch')")
        load_wan_video(model, wan_dir)
    elif cfg.video_init != "scratch":
        raise ValueError(f"unknown video_init {cfg.video_init!r}")
    if cfg.freeze_video:
        model.freeze_video(True)
    return model
