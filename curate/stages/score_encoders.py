"""Encoder specs for ``curate score``: resolving and validating the VAE and text encoder a
score worker loads (:func:`check_vae_spec`, :func:`check_text_spec`, checked once before any
actor starts) and loading them (:func:`_load_vae`, :func:`_load_text`)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import CheckpointError
from ..models.checkpoint import check_weights_file, expected_shapes
from ..models.configs import get_vae_config
from ..models.text import TEXT_PRESETS, TextEncoder
from ..models.wan_vae import VAEConfig, WanVAE
from ..stage import StageError
from ..textstore import load_text_encoder, load_vae, read_table
from ..storage import local_copy, weights_file


def _vae_spec_dict(spec) -> dict:
    if isinstance(spec, str) and (spec.endswith((".pth", ".pt", ".safetensors")) or os.sep in spec):
        return {"path": spec, "preset": "wan2.2-vae"}
    return {"preset": spec} if isinstance(spec, str) else dict(spec)


def _encoder_dir_info(spec: dict, bundled: Path | None, what: str) -> dict | None:
    """The config.json of an encoder folder spec. One the checkpoint recorded (``bundled`` is
    given) and that is gone is named where it is expected, beside the checkpoint — not where
    the training machine had it."""
    if not spec.get("dir"):
        return None
    cfgp = Path(spec["dir"]) / "config.json"
    if not cfgp.is_file():
        if bundled is not None:
            raise CheckpointError(f"the checkpoint's {what} is missing", bundled,
                                  f"no {bundled.name}/config.json in the encoders folder `curate train` "
                                  "writes beside the checkpoint")
        raise CheckpointError(f"{what} folder not found", cfgp, "no such file")
    try:
        info = json.loads(cfgp.read_text())
        if not isinstance(info, dict):
            raise ValueError("not an object")
        return info
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"bad {what} config", cfgp, str(exc)) from exc


def check_vae_spec(spec, bundled: Path | None = None) -> None:
    """Validate the VAE a worker would load (format, header, shapes against its config)."""
    import torch

    spec = _vae_spec_dict(spec)
    info = _encoder_dir_info(spec, bundled, "VAE")
    try:
        if info is not None:
            cfg = VAEConfig(**info["vae_config"])
            d = Path(spec["dir"])
            if info.get("weights") == "external":

                path = weights_file(info)
            else:
                path = d / info["weights"]
        elif spec.get("path"):

            cfg, path = get_vae_config(spec.get("preset", "wan2.2-vae")), local_copy(spec["path"])
        else:
            get_vae_config(spec.get("preset", "wan2.2-vae"))
            return  # a random preset: nothing to read
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError("bad VAE spec", spec.get("dir") or spec.get("path"), f"{type(exc).__name__}: {exc}") from exc
    with torch.device("meta"):
        want = expected_shapes(WanVAE(cfg))
    check_weights_file(path, want if path.name.endswith(".safetensors") else None)


def check_text_spec(spec, bundled: Path | None = None) -> None:
    """Validate the text encoder a worker would load (its folder, weights header)."""
    spec = {"preset": spec} if isinstance(spec, str) else dict(spec)
    info = _encoder_dir_info(spec, bundled, "text encoder")
    if info is None:
        if spec.get("path") and not Path(spec["path"]).exists():
            raise CheckpointError("text encoder not found", spec["path"], "no such file or folder")
        return
    if info.get("weights") == "external":
        if not Path(str(info.get("weights_path"))).exists():
            raise CheckpointError("text encoder weights not found", info.get("weights_path"),
                                  f"named by {Path(spec['dir']) / 'config.json'}")
        return
    check_weights_file(Path(spec["dir"]) / str(info.get("weights")))


def _load_vae(spec, device):
    """A VAE spec → WanVAE (eval): {"dir": encoders/vae} (what ``curate encode``/``train`` save and
    the checkpoint metadata names), {"preset", "path"} (weights file), or a preset name
    (random weights, seeded by ``seed``: tests and demos only)."""
    import torch

    spec = _vae_spec_dict(spec)
    if spec.get("dir") and (Path(spec["dir"]) / "config.json").is_file():
        return load_vae(spec["dir"], device=device)[0].eval()
    cfg = get_vae_config(spec.get("preset", "wan2.2-vae"))
    if spec.get("path"):
        return WanVAE.from_pretrained(spec["path"], cfg, device=device)
    with torch.random.fork_rng():  # a random preset (tests, demos): deterministic for its seed
        torch.manual_seed(int(spec.get("seed", 0)))
        return WanVAE(cfg).to(device).eval()


def _load_text(spec):
    """A text-encoder spec → (TextEncoder, text table {task_key: [L, D]} or {})."""
    if isinstance(spec, str):
        spec = {"preset": spec}
    table = {}
    if spec.get("dir") and (Path(spec["dir"]) / "config.json").is_file():
        enc = load_text_encoder(spec["dir"])[0]
        tdir = Path(spec["dir"]).parent / "text"
        if (tdir / "table.safetensors").is_file():
            table = read_table(tdir)
        return enc, table
    cfg = TEXT_PRESETS[spec.get("preset", "umt5-xxl")]()
    if cfg.kind == "umt5":
        if not spec.get("path"):
            raise StageError("score: the umt5-xxl text encoder needs a local path")
        return TextEncoder.from_pretrained(spec["path"]), table
    if "seed" in spec:
        cfg.seed = int(spec["seed"])
    return TextEncoder.from_config(cfg), table
