"""Score-suite fixtures: a tiny random WVM checkpoint and small ingested datasets."""
from __future__ import annotations

import numpy as np
import pytest
import torch

VAE_SPEC = {"preset": "vae-small", "seed": 0}
TEXT_SPEC = "text-tiny"
RES = 64  # frames 64x64 -> latents 4x4 -> 4 video tokens


def tiny_model(seed: int = 0, **arch):
    from curate.models.configs import get_wvm_config
    from curate.models.wvm import WVM

    with torch.random.fork_rng():
        torch.manual_seed(seed)
        m = WVM(get_wvm_config("wvm-tiny", arch or None, video_init="scratch")).eval()
        with torch.no_grad():  # the head is zero-initialised: make the output depend on the input
            for p in m.value.head.parameters():
                p.normal_(0, 0.2)
    return m


def tiny_vae():
    from curate.stages.score import _load_vae

    return _load_vae(VAE_SPEC, "cpu")


def smooth_episode(rng, T: int, res: int = RES) -> np.ndarray:
    """A moving blob on a gradient: frames that change smoothly over time."""
    yy, xx = np.mgrid[0:res, 0:res] / res
    out = np.empty((T, res, res, 3), np.uint8)
    c = rng.uniform(0.2, 0.8, 3)
    for t in range(T):
        cx, cy = 0.2 + 0.6 * t / max(T - 1, 1), 0.5 + 0.2 * np.sin(t)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.02)
        for k in range(3):
            out[t, :, :, k] = np.clip(255 * (0.3 * xx + c[k] * blob), 0, 255)
    return out


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    from curate.models.checkpoint import save_wvm

    return save_wvm(tiny_model(), tmp_path_factory.mktemp("ckpt") / "wvm",
                    metadata={"vae": VAE_SPEC, "text_encoder": TEXT_SPEC})


def episodes_spec(n: int = 5, seed: int = 0):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        T = int(rng.integers(3, 11))
        eps.append({"frames": smooth_episode(rng, T), "task": ["pick the cube", "push the block"][i % 2],
                    "source_fps": 10.0, "n_source_frames": T * 5 - int(rng.integers(0, 3)),
                    "action_chunk": [10, 50][i % 2], "episode_index": 100 + i})
    return eps


@pytest.fixture(scope="session")
def ingested(tmp_path_factory):
    from tests.helpers import make_ingested

    return make_ingested(tmp_path_factory.mktemp("ing") / "ingest", episodes_spec(), dataset="synth",
                         per_shard=3)


def recipe_for(out, ingest, checkpoint, **score) -> dict:
    from curate import recipe as rcp

    return rcp.validate({"output": str(out), "sources": [{"name": "synth", "format": "lerobot", "path": "/nonexistent"}],
                         "score": {"checkpoint": str(checkpoint), "ingest": str(ingest), "episodes_per_unit": 2,
                                   "max_actors": 1, **score}})


@pytest.fixture(scope="session")
def scored(tmp_path_factory, ray_local, ingested, checkpoint):
    out = tmp_path_factory.mktemp("scored")
    r = recipe_for(out, ingested, checkpoint, samples=2)
    from curate.stage import RunOptions, run_stage
    from curate.stages.score import ScoreStage, quality_out_dir as _qdir

    rep = run_stage(ScoreStage(_qdir(r), r), RunOptions(quiet=True))
    assert rep.exit_code == 0, rep.line()
    return _qdir(r), r


