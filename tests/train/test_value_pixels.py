"""model.arch.value_pixels: value windows store their anchor frame, the WVM trains on it and
`curate score` feeds each window's frame to the value stream (the validation hook agrees)."""
from __future__ import annotations

import copy
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from curate.framestore import decode_frames, iter_samples
from curate.shards import decode_sample, shard_paths
from curate.stage import StageError, run_stage
from curate.stages.encode import EncodeStage
from curate.stages.train import run_training
from curate.value.augment import shift_frames
from tests.encode._data import encode_tiny, make_tiny_ingest, tiny_recipe

ARCH = {"value_pixels": True, "pixel_grid": 2, "pixel_shift": 2}


def _pixel_recipe(root, **encode):
    r = tiny_recipe(root, **encode)
    r["model"]["arch"] = dict(ARCH)
    return r


@pytest.fixture(scope="module")
def encoded(tmp_path_factory, ray_local):
    root = make_tiny_ingest(tmp_path_factory.mktemp("pix"))
    r = _pixel_recipe(root, copies=2, shift=3)
    rep = run_stage(EncodeStage(root / "encode", r, root / "ingest"))
    assert rep.exit_code == 0, rep.line()
    return root, r


def _train_recipe(root, r, out, **train):
    r = copy.deepcopy(r)
    r["output"] = str(out)
    r["train"] = {"encode_dir": str(root / "encode"), "steps": 6, "batch_size": 4, "warmup_steps": 2,
                  "checkpoint_every": 0, "threads": 1, "shuffle_buffer": 8, "lr": 3e-3, **train}
    return r


def test_windows_store_their_anchor_frame(encoded):
    root, r = encoded
    frames = {}
    for p in sorted((root / "ingest" / "frames").glob("*.tar")):
        for s in iter_samples(p):
            frames[s["__key__"]] = decode_frames(s["frames.safetensors"])
    n = shifted = 0
    for p in shard_paths(root / "encode"):
        for raw in iter_samples(p):
            s = decode_sample(raw)
            m = s["meta"]
            want = shift_frames(frames[m["episode_key"]], *m.get("shift", (0, 0)))[m["clip"][4]]
            assert s["pix"].dtype == torch.uint8 and np.array_equal(s["pix"].numpy(), want)
            n += 1
            shifted += m.get("shift", [0, 0]) != [0, 0]
    assert n > 0 and shifted > 0
    # only a pixel model's windows carry frames, and only they change the encode's identity
    h = lambda rr: EncodeStage(root / "encode", rr, root / "ingest").config_hash()
    plain = tiny_recipe(root, copies=2, shift=3)
    assert h(r) != h(plain) and "anchor_frames" not in EncodeStage(root / "encode", plain, root / "ingest").config()


def test_trains_scores_and_validates_on_the_anchor_frames(encoded, tmp_path, ray_local):
    from curate.models.checkpoint import load_wvm
    from curate.stages.score import ScoreStage
    from curate.stages.train import run_validation

    root, r = encoded
    tr = _train_recipe(root, r, tmp_path / "run")
    summary = run_training(tr, quiet=True)
    assert summary["steps"] == 6
    model = load_wvm(tmp_path / "run" / "train" / "final")
    assert model.cfg.value_pixels and model.value.pixel_stem is not None
    tr["score"] = {"checkpoint": str(tmp_path / "run" / "train" / "final"), "ingest": str(root / "ingest"), "stride": 2}
    rep = run_stage(ScoreStage(tmp_path / "run" / "quality", tr))
    assert rep.exit_code == 0, rep.line()
    vals = pq.read_table(tmp_path / "run" / "quality" / "values.parquet").to_pylist()
    assert vals and all(np.isfinite(v["value"]) for v in vals)
    tr["train"]["ingest_dir"] = str(root / "ingest")
    res = run_validation(tr, model, tmp_path / "run" / "train", 1, stride=2)
    key = next(iter(res["curves"]))
    got = [v["value"] for v in vals if v["episode_key"] == key]
    assert np.allclose(got, res["curves"][key], atol=1e-5)


def test_shards_without_frames_are_refused_with_one_line(encoded, tmp_path):
    root, r = encoded
    shutil.copytree(root / "ingest", tmp_path / "ingest")
    _, rep = encode_tiny(tmp_path)  # a plain recipe: windows without their frames
    assert rep.exit_code == 0
    tr = _train_recipe(tmp_path, r, tmp_path / "run")
    with pytest.raises(StageError, match="carry no anchor frames"):
        run_training(tr, quiet=True)
