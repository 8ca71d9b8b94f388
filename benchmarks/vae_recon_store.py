"""Is what the value needs still in the VAE latents? A copy of an ingest folder whose frames are
the VAE's reconstructions, for the no-world-model CNN reference to train and score on (issue 16).

If the CNN reference keeps its figures on reconstructed frames, the information the values need
(arm pose, small objects, a still start) survives the VAE, and what loses it is the WVM's value
stream; if its figures fall to the WVM's, the latents are the limit.

Every episode is encoded whole (the causal VAE: first frame alone, then groups of 4, the last
frame repeated up to 1 + 4k: the latents the WVM reads pack 4 frames each) and decoded; with
``--per-frame`` every frame is encoded alone instead (the single-frame, image latent). Frame i of
the copy is the reconstruction of frame i, JPEG-encoded as ingest does. Everything else in the
folder (catalog, manifests, text table) is copied as it is, so ``curate train`` (``train.ingest_dir``) and ``curate score --ingest`` read the
copy like the original. The source folder is only read.

Usage (curate's environment)::

    PYTHONPATH=. .venv/bin/python benchmarks/vae_recon_store.py --ingest RUN/ingest \
        --vae OUT/pretrain/s0/pretrain/vae --out RUN_recon/ingest
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from curate import atomic
from curate.framestore import JpegAccumulator, ShardWriter, decode_frames, iter_samples
from curate.textstore import load_vae
from curate.value.encoding import to_vae_input


def reconstruct(vae, frames: np.ndarray, per_frame: bool = False) -> np.ndarray:
    """uint8 frames [T, H, W, 3] -> their VAE reconstructions, uint8 [T, H, W, 3] (the episode as
    one clip, or with ``per_frame`` each frame as a clip of its own)."""
    T = len(frames)
    # clips of frame indices: T clips of one frame, or one clip with the last frame repeated to 1 + 4k
    idx = np.arange(T)[:, None] if per_frame else np.minimum(np.arange(T + (-(T - 1)) % 4), T - 1)[None]
    with torch.no_grad():
        y = vae.decode(vae.encode(to_vae_input(frames, idx)))  # [clips, 3, frames, H, W]
    y = y[:, :, 0] if per_frame else y[0, :, :T].permute(1, 0, 2, 3)  # [T, 3, H, W]
    return y.add(1).mul(127.5).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()


def rewrite_shard(vae, src: Path, dst: Path, per_frame: bool) -> int:
    n = 0
    with atomic.atomic_path(dst) as tmp, ShardWriter(tmp) as w:
        for s in iter_samples(src):
            meta = json.loads(s["json"])
            rec = reconstruct(vae, decode_frames(s["frames.safetensors"], where=src), per_frame)
            acc = JpegAccumulator()
            for img, si, ts in zip(rec, meta["source_index"], meta["timestamp"]):
                acc.add(img, si, ts)
            w.add(s["__key__"], {"json": s["json"], "frames.safetensors": acc.safetensors_bytes()})
            n += 1
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ingest", type=Path, required=True, help="an ingest output folder (read only)")
    ap.add_argument("--vae", type=Path, required=True, help="a `curate pretrain vae` folder")
    ap.add_argument("--out", type=Path, required=True, help="the new ingest folder (must not exist)")
    ap.add_argument("--per-frame", action="store_true", help="encode every frame alone (the image latent)")
    a = ap.parse_args(argv)
    if a.out.exists():
        sys.exit(f"error: {a.out} exists")
    torch.set_num_threads(1)
    vae, _ = load_vae(a.vae)
    shutil.copytree(a.ingest, a.out, ignore=lambda d, names: [n for n in names if n.endswith(".tar")
                                                              and Path(d).name == "frames"])
    t0, n = time.time(), 0
    for shard in sorted((a.ingest / "frames").glob("*.tar")):
        n += rewrite_shard(vae, shard, a.out / "frames" / shard.name, a.per_frame)
        print(f"{shard.name}: {n} episodes, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
