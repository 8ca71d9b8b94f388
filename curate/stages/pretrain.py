"""``curate pretrain vae`` / ``curate pretrain video``: the world-model prior on a user's own data.

Both train on what ``curate ingest`` stored, need no value labels, resume exactly after a kill
(:mod:`curate.stages.pretrain_run`), and write a deliverable folder the value step loads:

* ``<output>/pretrain/vae/`` — ``config.json`` (``preset``, ``vae_config``: the
  :class:`~curate.models.wan_vae.VAEConfig`, ``weights``, ``weights_sha256``, ``provenance``)
  + ``model.safetensors`` (Wan2.2 VAE key names). ``model.vae_path: <output>/pretrain/vae``
  encodes with it (:func:`curate.textstore.save_vae` reads the architecture from the folder).
* ``<output>/pretrain/video/`` — a Wan-format DiT folder: ``config.json`` (Wan's fields:
  ``_class_name``, ``model_type``, ``dim``, ``ffn_dim``, …, + ``curate`` provenance),
  ``diffusion_pytorch_model-0000i-of-0000N.safetensors`` + ``diffusion_pytorch_model.safetensors.index.json``
  with the official key names. ``model.wan_dir`` + ``video_init: wan`` load it through
  :func:`curate.models.checkpoint.load_wan_video`, the loader of Wan2.2-TI2V-5B (strict).

Training state lives in ``<output>/pretrain/_runs/{vae,video}/`` (checkpoints, ``log.jsonl``,
``log.csv``, ``loss.png``, ``_manifest.json``).

VAE (generalises :mod:`curate.synth.vae_pretrain` from the generator to any frame store):
clips of ``clip_frames`` (5 = the value window's prefix + current frames) from the ingested
episodes of ``pools``, random crops aligned to the latent grid, loss L1 + MSE of the
reconstruction from the latent + N(0, ``latent_noise``²), × (1 + ``motion_weight`` × the
pixel's temporal deviation) where set, + ``latent_l2`` × the latent's second moment.
``spatial_compression`` 16 (Wan2.2), 8 or 4 picks the down-sampling depth (and patch size):
at 64 px 16× leaves a 4 × 4 latent grid, 8× an 8 × 8 one. The clips of step s are drawn from
a generator seeded by (seed, s), so the data position is the step.

Video: the WVM's video stream (``model.preset`` / ``model.arch``: the shapes the value step will
build) trained with L_video alone (:meth:`curate.models.wvm.WVM.video_training_loss`: the
paper's video flow-matching objective, future latent given the current latent and the text,
the same computation as the video term of co-training) on windows of every episode of the
pretraining sources (``encode.purpose: pretrain`` into ``<output>/pretrain/encode``; no labels,
forward windows only by default). Data order: :class:`curate.stages.train.ShardStream`.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np

from ..framestore import iter_catalog_episodes
from ..models.checkpoint import load_wan_video, save_sharded
from ..models.configs import get_vae_config
from ..models.wan_vae import WanVAE
from ..models.wvm import WVM
from ..shards import read_index, shard_paths
from .. import atomic
from ..recipe import section_defaults, setting
from ..stage import StageError
from ..storage import is_remote, join
from ..synth.vae_pretrain import motion_weights
from ..textstore import file_sha256, read_table
from . import pretrain_run as R
from .remote_run import run_remote_pretrain
from .train_config import build_model_config
from .train_data import ShardStream, collate

# recipe.schema.json $defs.pretrain: the defaults, written once
VAE_DEFAULTS = section_defaults("pretrain")["vae"]
VIDEO_DEFAULTS = section_defaults("pretrain")["video"]
# not part of a run's identity: changing them continues (or re-plots) the same run
_UNHASHED = ("enabled", "steps", "checkpoint_every", "keep_checkpoints", "threads")


def pretrain_root(recipe: dict) -> Path | str:
    return join(recipe["output"], "pretrain")


def vae_config_of(recipe: dict) -> dict:
    return {**VAE_DEFAULTS, **((recipe.get("pretrain") or {}).get("vae") or {})}


def video_config_of(recipe: dict) -> dict:
    return {**VIDEO_DEFAULTS, **((recipe.get("pretrain") or {}).get("video") or {})}


def is_done(run_dir: Path, deliverable: Path, chash: str, steps: int) -> bool:
    man = run_dir / "_manifest.json"
    if not (man.exists() and (deliverable / "config.json").exists()):
        return False
    m = json.loads(man.read_text())
    return m.get("status") == "done" and m.get("config_hash") == chash and m["summary"]["steps"] == int(steps)


# ----------------------------------------------------------------------------- VAE
def build_vae_config(c: dict):
    """VAEConfig from ``preset``, ``spatial_compression`` (16 | 8 | 4) and ``arch`` overrides."""
    from dataclasses import replace

    try:
        cfg = get_vae_config(c["preset"])
    except KeyError:
        raise StageError(f"pretrain.vae.preset: unknown VAE preset {c['preset']!r}") from None
    comp = int(c["spatial_compression"])
    if comp not in (4, 8, 16):
        raise StageError(f"pretrain.vae.spatial_compression must be 4, 8 or 16, got {comp}")
    patch = 2 if comp >= 8 else 1
    downs = int(math.log2(comp // patch))  # >= 2: the causal VAE packs 4 frames per latent (2 temporal halvings)
    # drop Wan2.2's first (spatial-only) down-sampling; the last two widths stay equal (as the
    # parameter-free shortcut of the last, non-sampling block requires)
    cfg = replace(cfg, patch_size=patch, dim_mult=[1, 2, 4, 4][-(downs + 1):],
                  temporal_downsample=[False] * (downs - 2) + [True, True])
    arch = dict(c.get("arch") or {})
    bad = sorted(set(arch) - set(cfg.__dataclass_fields__))
    if bad:
        raise StageError(f"pretrain.vae.arch: unknown VAEConfig field(s) {bad}")
    return replace(cfg, **arch)


def compression_of(cfg) -> int:
    return cfg.patch_size * 2 ** (len(cfg.dim_mult) - 1)


def _ingest_dirs(recipe: dict, key) -> list[Path]:
    d = key or str(Path(recipe["output"]) / "ingest")
    return [Path(x) for x in ([d] if isinstance(d, (str, Path)) else d)]


def load_frame_pool(ingest_dirs: list[Path], pools, max_episodes=None) -> tuple[list[np.ndarray], list[str]]:
    """uint8 frames [T, H, W, 3] of every ok episode in ``pools`` of the ingest folders."""
    import pyarrow.parquet as pq

    frames, keys = [], []
    for d in ingest_dirs:
        cat = d / "episodes.parquet"
        if not cat.exists():
            raise StageError(f"{cat}: no ingest catalog; run `curate ingest` first")
        rows = [r for r in pq.read_table(cat).to_pylist() if r["status"] == "ok" and (r["pool"] or "train") in pools]
        for r, f in iter_catalog_episodes(d, rows):
            frames.append(f)
            keys.append(f"{d.name}/{r['episode_key']}")
    if max_episodes:
        frames, keys = frames[:int(max_episodes)], keys[:int(max_episodes)]
    if not frames:
        raise StageError(f"no ingested episodes in pools {list(pools)} of {[str(d) for d in ingest_dirs]}")
    return frames, keys


def vae_clips(frames: list[np.ndarray], rng: np.random.Generator, batch: int, n: int, crop: int, align: int):
    """[batch, 3, n, crop, crop] in [-1, 1]: random episode, start (clamped at the end) and an
    ``align``-aligned crop (crop 0: whole frames)."""
    import torch

    out = []
    for _ in range(batch):
        f = frames[int(rng.integers(len(frames)))]
        t = int(rng.integers(0, max(len(f) - n, 0) + 1))
        idx = np.clip(np.arange(t, t + n), 0, len(f) - 1)
        H, W = f.shape[1:3]
        if crop:
            y0 = int(rng.integers(0, (H - crop) // align + 1)) * align
            x0 = int(rng.integers(0, (W - crop) // align + 1)) * align
            out.append(f[idx, y0:y0 + crop, x0:x0 + crop])
        else:
            out.append(f[idx])
    return torch.from_numpy(np.stack(out)).permute(0, 4, 1, 2, 3).float().div(127.5).sub(1.0)


def run_pretrain_vae(recipe: dict, overwrite: bool = False, quiet: bool = False, on_checkpoint=None) -> dict:
    """``curate pretrain vae``; ``on_checkpoint()`` runs after each saved checkpoint."""
    import torch
    from safetensors.torch import save_file

    if is_remote(recipe.get("output")):
        return run_remote_pretrain(recipe, "vae", run_pretrain_vae, R.RUN_FILES, overwrite=overwrite, quiet=quiet)

    c = vae_config_of(recipe)
    seed = int(setting(recipe, "seed"))
    cfg = build_vae_config(c)
    align = compression_of(cfg)
    crop, n = int(c["crop"] or 0), int(c["clip_frames"])
    if (n - 1) % 4:
        raise StageError(f"pretrain.vae.clip_frames must be 1 + 4k, got {n}")
    res = [int(x) for x in recipe.get("resolution") or []]
    if any(x % align for x in res) or (crop and (crop % align or (res and crop > min(res)))):
        raise StageError(f"pretrain.vae: resolution {res} and crop {crop} must be multiples of the VAE's "
                         f"{align}x compression (crop <= the frame)")
    ingest_dirs = _ingest_dirs(recipe, c["ingest_dir"])
    root = pretrain_root(recipe)
    run_dir, dest = root / "_runs" / "vae", root / "vae"
    blob = {k: v for k, v in c.items() if k not in _UNHASHED + ("ingest_dir",)}
    ing_hash = [json.loads((d / "_manifest.json").read_text()).get("config_hash")
                if (d / "_manifest.json").exists() else None for d in ingest_dirs]
    chash = R.config_hash({"vae": blob, "vae_config": cfg.to_dict(), "seed": seed, "ingest": ing_hash})
    if not overwrite and is_done(run_dir, dest, chash, c["steps"]):
        return {"skipped": True, "out": str(dest), **json.loads((run_dir / "_manifest.json").read_text())["summary"]}
    with R.claim_run(run_dir, chash, overwrite, "pretrain-vae", [("ingest folder", d) for d in ingest_dirs]):
        frames, keys = load_frame_pool(ingest_dirs, c["pools"], c["max_episodes"])
        torch.manual_seed(seed)
        model = WanVAE(cfg)
        noise, l2, mw = float(c["latent_noise"]), float(c["latent_l2"]), float(c["motion_weight"])

        def loss_fn(step, gen):
            x = vae_clips(frames, np.random.default_rng([seed, 7, step]), int(c["batch_size"]), n, crop, align)
            z = model.encode(x)
            rec = model.decode(z + noise * torch.randn(z.shape, generator=gen))
            err = (rec - x).abs() + (rec - x).pow(2)
            rec_loss = (err * motion_weights(x, mw)).mean() if mw else err.mean()
            return {"loss": rec_loss + l2 * z.pow(2).mean(), "reconstruction": rec_loss}

        man = {"inputs": {"ingest": [str(d) for d in ingest_dirs], "episodes": len(frames),
                          "frames": int(sum(len(f) for f in frames))}, "config": {"vae": c, "vae_config": cfg.to_dict()}}
        summary = R.run_loop(run_dir, chash=chash, model=model, params=list(model.parameters()), loss_fn=loss_fn, cfg=c,
                             seed=seed, what="pretrain-vae", manifest=man, quiet=quiet,
                             on_checkpoint=on_checkpoint)
        rows = R.read_log(run_dir / "log.jsonl")
        tail = [r["reconstruction"] for r in rows[-50:]]
        with atomic.atomic_path(dest) as tmp:
            tmp.mkdir(parents=True)
            save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"),
                      metadata={"format": "pt", "curate": "pretrain-vae"})
            prov = {"trained_by": "curate pretrain vae", "steps": summary["steps"], "seed": seed,
                    "episodes": len(frames), "frames": man["inputs"]["frames"], "ingest": [str(d.resolve()) for d in ingest_dirs],
                    "config": c, "final_reconstruction": float(np.mean(tail)) if tail else None,
                    "config_hash": chash, "torch": torch.__version__, "run": str(run_dir.resolve())}
            atomic.write_json(tmp / "config.json", {
                "preset": c["preset"], "vae_config": cfg.to_dict(), "spatial_compression": align,
                "weights": "model.safetensors", "weights_sha256": file_sha256(tmp / "model.safetensors"),
                "provenance": prov})
        summary.update(out=str(dest), final_reconstruction=prov["final_reconstruction"])
        R.finish(run_dir, summary)
        return summary


# ----------------------------------------------------------------------------- video
def pretrain_encode_recipe(recipe: dict) -> dict:
    """The recipe of the pretraining encode run: purpose pretrain, forward windows, the
    pretrained VAE where ``curate pretrain vae`` made one (and none is set)."""
    c = video_config_of(recipe)
    r = copy.deepcopy(recipe)
    enc = dict(r.get("encode") or {})
    enc.update(purpose="pretrain", rewind_ratio=float(c["rewind_ratio"]), plateau_ratio=float(c["plateau_ratio"]),
               pools=list(c["pools"]), enabled=True)
    if c["window_stride"]:
        enc["window_stride"] = int(c["window_stride"])
    r["encode"] = enc
    return r


def pretrain_encode_dir(recipe: dict) -> Path | str:
    c = video_config_of(recipe)
    d = c["encode_dir"] or join(pretrain_root(recipe), "encode")
    return d if is_remote(d) else Path(d)


def wan_config_json(dcfg) -> dict:
    """Wan2.2's DiT ``config.json`` fields for a :class:`~curate.models.wan_dit.DiTConfig`."""
    d = dcfg.to_dict()
    return {"_class_name": "WanModel", "_diffusers_version": "0.33.0", "model_type": "ti2v",
            **{k: d[k] for k in ("dim", "ffn_dim", "freq_dim", "in_dim", "out_dim", "num_heads", "num_layers",
                                 "text_len", "eps", "patch_size")},
            "text_dim": d["text_dim"]}


def run_pretrain_video(recipe: dict, overwrite: bool = False, quiet: bool = False, on_checkpoint=None) -> dict:
    """``curate pretrain video`` on the windows of :func:`pretrain_encode_dir`; ``on_checkpoint()`` as above."""
    import torch

    if is_remote(recipe.get("output")):
        return run_remote_pretrain(recipe, "video", run_pretrain_video, R.RUN_FILES, overwrite=overwrite, quiet=quiet)

    c = video_config_of(recipe)
    seed = int(setting(recipe, "seed"))
    enc_dir = pretrain_encode_dir(recipe)
    if not (enc_dir / "shards" / "index.json").exists():
        raise StageError(f"{enc_dir}: no pretraining windows; run `curate pretrain video` (it encodes first) "
                         f"or `curate fit`")
    table = read_table(enc_dir / "text")
    text_dim = next(iter(table.values())).shape[-1]
    r = copy.deepcopy(recipe)
    r["model"] = {**(r.get("model") or {}), "lam": 1.0, "freeze_video": False, "video_init": "scratch", "wan_dir": None}
    cfg = build_model_config(r, text_dim, "cpu")
    root = pretrain_root(recipe)
    run_dir, dest = root / "_runs" / "video", root / "video"
    enc_hash = json.loads((enc_dir / "_manifest.json").read_text()).get("config_hash")
    blob = {k: v for k, v in c.items() if k not in _UNHASHED + ("encode_dir",)}
    vae_sha = json.loads((enc_dir / "vae" / "config.json").read_text()).get("weights_sha256")
    chash = R.config_hash({"video": blob, "dit": cfg.video.to_dict(), "tau": cfg.tau_sampling, "seed": seed,
                           "encode": enc_hash, "vae": vae_sha})
    if not overwrite and is_done(run_dir, dest, chash, c["steps"]):
        return {"skipped": True, "out": str(dest), **json.loads((run_dir / "_manifest.json").read_text())["summary"]}
    with R.claim_run(run_dir, chash, overwrite, "pretrain-video", [("encode folder", enc_dir)]):
        torch.manual_seed(seed)
        model = WVM(cfg)
        if c["init_dir"]:  # continue from another Wan-format DiT (e.g. an earlier pretraining)
            load_wan_video(model, c["init_dir"])
        video = model.video
        stream = ShardStream(shard_paths(enc_dir), seed, int(c["shuffle_buffer"]),
                             epoch_size=sum(int(s["samples"]) for s in read_index(enc_dir)) or None)
        pos = {"epoch": 0, "pos": 0}
        it = [stream.iterate(0, 0)]

        def restore(d):
            pos.update(epoch=int(d.get("epoch", 0)), pos=int(d.get("pos", 0)))
            it[0] = stream.iterate(pos["epoch"], pos["pos"])

        def loss_fn(step, gen):
            samples = []
            for _ in range(int(c["batch_size"])):
                s, pos["epoch"], pos["pos"] = next(it[0])
                samples.append(s)
            return model.video_training_loss(collate(samples, table, cfg.video.text_len, cfg.h), generator=gen)

        man = {"inputs": {"encode": str(enc_dir), "windows": stream.epoch_size},
               "config": {"video": c, "dit": cfg.video.to_dict()}}
        summary = R.run_loop(run_dir, chash=chash, model=video, params=list(video.parameters()), loss_fn=loss_fn,
                             cfg=c, seed=seed, what="pretrain-video", manifest=man, data_state=lambda: dict(pos),
                             restore_data=restore, quiet=quiet, on_checkpoint=on_checkpoint)
        rows = R.read_log(run_dir / "log.jsonl")
        tail = [x["video_loss"] for x in rows[-50:]]
        with atomic.atomic_path(dest) as tmp:
            save_sharded(video.state_dict(), tmp, max_shard_bytes=int(2 ** 30))
            atomic.write_json(tmp / "config.json", {**wan_config_json(cfg.video), "curate": {
                "trained_by": "curate pretrain video", "objective": "L_video (future latent | current latent, text)",
                "steps": summary["steps"], "seed": seed, "windows": stream.epoch_size, "encode": str(enc_dir.resolve()),
                "vae": vae_sha,  # checked by curate train (check_wan_dir_encoders)
                "text_encoder": json.loads((enc_dir / "text" / "encoder" / "config.json").read_text()).get("weights_sha256"),
                "final_video_loss": float(np.mean(tail)) if tail else None, "config": c, "config_hash": chash,
                "run": str(run_dir.resolve())}})
        summary.update(out=str(dest), final_video_loss=float(np.mean(tail)) if tail else None)
        R.finish(run_dir, summary)
        return summary


def check_wan_dir_encoders(wan_dir, meta: dict) -> None:
    """A ``curate pretrain video`` folder (its ``config.json`` has a ``curate`` block) learnt the
    latents of one VAE and the embeddings of one text encoder: value training on shards of other
    encoders would start from a prior for another latent space, silently. ``meta``: the
    ``vae_sha256`` / ``text_encoder_sha256`` of the value shards' encoders. Official Wan folders
    (no ``curate`` block) are not checked."""
    p = Path(wan_dir) / "config.json" if wan_dir else None
    if p is None or not p.is_file():
        return
    made = json.loads(p.read_text()).get("curate") or {}
    for key, have in (("vae", meta.get("vae_sha256")), ("text_encoder", meta.get("text_encoder_sha256"))):
        if made.get(key) and have and made[key] != have:
            raise StageError(f"model.wan_dir {wan_dir} was pretrained on latents of another {key.replace('_', ' ')} "
                             f"({made[key][:12]}) than the training shards ({have[:12]}); encode with the same "
                             f"model.vae_path / text encoder, or pretrain again")
