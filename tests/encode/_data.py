"""Shared data for the encode/train suites: a few tiny smooth episodes, ingested once."""
from __future__ import annotations

import numpy as np

from tests.helpers import make_ingested

TASKS = ["pick the red block", "push the blue ball"]


def smooth_episode(T: int, seed: int, size: int = 32) -> np.ndarray:
    """A bright square moving left to right over a gradient: progress is visible."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    base = np.stack([xx * 4, yy * 4, np.full_like(xx, 60 + 20 * (seed % 3))], -1).astype(np.float32)
    out = []
    for t in range(T):
        img = base.copy()
        cx = int(2 + (size - 10) * t / max(T - 1, 1))
        img[10:18, cx:cx + 8] = [250, 250, 40]
        out.append(np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8))
    return np.stack(out)


def tiny_recipe(out, **encode) -> dict:
    from curate import recipe as rcp

    r = {"output": str(out), "seed": 0, "resolution": [32, 32],
         "sources": [{"name": "synth", "format": "lerobot", "path": str(out / "src")}],
         "encode": {"window_stride": 2, "shard_max_samples": 7, **encode},
         "model": {"preset": "wvm-tiny", "vae": "vae-small", "text": "text-tiny"}}
    return rcp.validate(r)


def make_tiny_ingest(root):
    eps = [{"frames": smooth_episode(T, i), "task": TASKS[i % 2]} for i, T in enumerate([9, 14, 3, 12])]
    eps[3]["pool"] = "eval"
    make_ingested(root / "ingest", eps, per_shard=2)
    return root


def encode_tiny(root, **encode):
    from curate.stage import run_stage
    from curate.stages.encode import EncodeStage

    r = tiny_recipe(root, **encode)
    rep = run_stage(EncodeStage(root / "encode", r, root / "ingest"))
    return r, rep
