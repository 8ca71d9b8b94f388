"""`curate train` with its output and encode folder in a bucket (moto's S3 server on loopback):
checkpoints are published as they are saved, a SIGKILLed run resumes from the last one in the
bucket and ends on the loss trajectory of an uninterrupted local run; pruned checkpoints leave
the bucket; the manifest goes last."""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from curate.cli import main
from curate.stages.train import read_log, run_train, run_training
from tests.s3.conftest import download_tree, upload_tree
from tests.train.test_train import encoded  # noqa: F401  (the tiny encoded run, a module fixture)

REPO = Path(__file__).resolve().parents[2]


def _recipe(encoded, out: str, **train) -> dict:
    root, r = encoded
    r = copy.deepcopy(r)
    r["output"] = out
    r["train"] = {"steps": 8, "batch_size": 4, "warmup_steps": 3, "checkpoint_every": 3, "keep_checkpoints": 2,
                  "threads": 1, "shuffle_buffer": 8, "lr": 1e-3, **train}
    return r


def test_train_to_a_bucket_resumes_after_sigkill(encoded, bucket, tmp_path):
    import fsspec.core

    root, _ = encoded
    ref = _recipe(encoded, str(tmp_path / "ref"), encode_dir=str(root / "encode"))
    run_training(ref, quiet=True)
    want = read_log(tmp_path / "ref" / "train" / "log.jsonl")

    rem = f"{bucket}/runs/t"
    upload_tree(root / "encode", f"{rem}/encode")
    rp = tmp_path / "r.yaml"
    rp.write_text(yaml.safe_dump(_recipe(encoded, rem)))
    env = dict(os.environ, CURATE_TRAIN_KILL_AT_STEP="5", PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "curate.cli", "train", str(rp), "-q"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -9, p.stderr[-2000:]
    fs, key = fsspec.core.url_to_fs(f"{rem}/train")
    fs.invalidate_cache()
    assert json.loads(fs.cat(f"{key}/latest.json"))["step"] == 3
    m = json.loads(fs.cat(f"{key}/_manifest.json"))
    assert m["status"] == "running" and "checkpoints/step_0000003/model.safetensors" in m["files"]
    assert not fs.exists(f"{key}/final")

    rep = run_train(yaml.safe_load(rp.read_text()), quiet=True)  # the rerun resumes from the bucket
    assert rep["steps"] == 8 and rep["plot"] == f"{rem}/train/loss.png"
    got_dir = download_tree(f"{rem}/train", tmp_path / "got")
    got = read_log(got_dir / "log.jsonl")
    assert [x["step"] for x in got] == list(range(1, 9))
    for k in ("loss", "value_loss", "video_loss", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in got], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    assert sorted(d.name for d in (got_dir / "checkpoints").iterdir()) == ["step_0000006", "step_0000008"]
    m = json.loads((got_dir / "_manifest.json").read_text())
    on_disk = sorted(p.relative_to(got_dir).as_posix() for p in got_dir.rglob("*") if p.is_file())
    assert m["status"] == "done" and sorted(m["files"]) == on_disk
    assert m["inputs"]["encode_dir"] == f"{rem}/encode" and not _local_paths(m["inputs"]), m["inputs"]
    assert not [k for k in fs.find(key) if ".tmp-" in k]
    from curate.models.checkpoint import load_wvm

    assert sum(p.numel() for p in load_wvm(got_dir / "final").parameters()) > 0
    # the published checkpoint scores straight from the bucket (with the encoders beside it)
    import pyarrow.parquet as pq

    from curate.stage import run_stage
    from curate.stages.score import ScoreStage

    sr = {**yaml.safe_load(rp.read_text()), "score": {"checkpoint": f"{rem}/train/final",
                                                      "ingest": str(root / "ingest"), "stride": 2}}
    srep = run_stage(ScoreStage(tmp_path / "quality", sr))
    assert srep.exit_code == 0, srep.line()
    assert all(np.isfinite(v) for v in pq.read_table(tmp_path / "quality" / "values.parquet").column("value").to_pylist())
    # a rerun of the finished run is refused only for another configuration; --overwrite deletes listed keys
    r = CliRunner().invoke(main, ["train", str(rp), "--lr", "0.002"])
    assert r.exit_code == 2 and "another configuration" in r.output
    # its provenance names the bucket's folders, not this machine's scratch and cache
    meta = json.loads((got_dir / "final" / "curate.json").read_text())
    assert meta["encode_dir"] == f"{rem}/encode"
    assert meta["vae"]["dir"] == f"{rem}/train/encoders/vae"
    assert meta["text_encoder"]["dir"] == f"{rem}/train/encoders/text_encoder"


def _local_paths(x) -> list[str]:
    """Every string in a JSON value that names a local absolute path."""
    if isinstance(x, dict):
        return [p for v in x.values() for p in _local_paths(v)]
    if isinstance(x, list):
        return [p for v in x for p in _local_paths(v)]
    return [x] if isinstance(x, str) and x.startswith("/") else []


def _trained_in_two_runs(r: dict, first: int, rem: str, tmp_path) -> tuple[Path, list[dict]]:
    """``curate train`` of ``r`` (output ``rem``) stopped at the step-``first`` checkpoint, then run to the
    end, resuming from the bucket: (the bucket's train folder downloaded, its log)."""
    import fsspec.core

    run_train({**r, "train": {**r["train"], "steps": first}}, quiet=True)
    rep = run_train(r, quiet=True)
    assert rep["steps"] == r["train"]["steps"] and rep["plot"] == f"{rem}/train/loss.png"
    got_dir = download_tree(f"{rem}/train", tmp_path / "got")
    m = json.loads((got_dir / "_manifest.json").read_text())
    assert m["status"] == "done" and m["resumed_from_step"] == first
    assert not _local_paths(m["inputs"]), m["inputs"]  # names the bucket's folders, not the caches
    assert sorted(m["files"]) == sorted(p.relative_to(got_dir).as_posix() for p in got_dir.rglob("*") if p.is_file())
    fs, key = fsspec.core.url_to_fs(rem)
    assert not [k for k in fs.find(key) if ".tmp-" in k]
    return got_dir, read_log(got_dir / "log.jsonl")


def test_cnn_baseline_trains_from_and_to_a_bucket(bucket, tmp_path):
    """The no-world-model reference reads a bucket's frame store and publishes its checkpoints there:
    the losses of a local run, resumed from the bucket's checkpoint, and it scores from the bucket."""
    import pyarrow.parquet as pq

    from curate.stage import StageError, run_stage
    from curate.stages.score import ScoreStage
    from tests.encode._data import TASKS, smooth_episode
    from tests.helpers import make_ingested
    from tests.train.test_cnn_baseline import _recipe as cnn_recipe

    root = tmp_path / "c"
    make_ingested(root / "ingest", [{"frames": smooth_episode(T, i), "task": TASKS[i % 2]}
                                    for i, T in enumerate([12, 16, 10, 14])], per_shard=2)
    ref = cnn_recipe(root, 6)
    ref["train"]["checkpoint_every"] = 3
    run_train(ref, quiet=True)
    want = read_log(root / "train" / "log.jsonl")

    rem = f"{bucket}/runs/cnn"
    upload_tree(root / "ingest", f"{rem}/ingest")
    r = {**copy.deepcopy(ref), "output": rem}
    got_dir, got = _trained_in_two_runs(r, 3, rem, tmp_path)
    assert [x["step"] for x in got] == list(range(1, 7))
    assert np.allclose([x["loss"] for x in got], [x["loss"] for x in want], rtol=1e-5, atol=1e-7)
    meta = json.loads((got_dir / "final" / "curate.json").read_text())
    assert meta["ingest_dir"] == f"{rem}/ingest" and not _local_paths(meta), meta

    srep = run_stage(ScoreStage(tmp_path / "quality", {**r, "score": {"checkpoint": f"{rem}/train/final",
                                                                      "ingest": str(root / "ingest")}}))
    assert srep.exit_code == 0, srep.line()
    vals = pq.read_table(tmp_path / "quality" / "values.parquet").column("value").to_pylist()
    assert vals and all(np.isfinite(vals))
    with pytest.raises(StageError, match="another configuration"):
        run_train({**r, "train": {**r["train"], "lr": 1e-2}}, quiet=True)


def test_two_ray_train_workers_train_to_a_bucket(encoded, bucket, tmp_path, ray_local):
    """train.workers 2 with the output and encode folder in a bucket: each rank works in a folder of
    its own and reads its node's cached copy of the encode folder; rank 0 publishes. A rerun with more
    steps resumes from the bucket's checkpoint and ends on the losses of a local two-worker run."""
    root, _ = encoded
    kw = dict(steps=4, checkpoint_every=2, workers=2, cpus_per_worker=1)
    ref = _recipe(encoded, str(tmp_path / "ref"), encode_dir=str(root / "encode"), **kw)
    run_train(ref, quiet=True)
    want = read_log(tmp_path / "ref" / "train" / "log.jsonl")

    rem = f"{bucket}/runs/dp"
    upload_tree(root / "encode", f"{rem}/encode")
    r = _recipe(encoded, rem, **kw)
    got_dir, got = _trained_in_two_runs(r, 2, rem, tmp_path)
    assert [x["samples"] for x in got] == [x["samples"] for x in want] == [8, 16, 24, 32]
    for k in ("loss", "value_loss", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in got], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    assert not _local_paths(json.loads((got_dir / "final" / "curate.json").read_text())["encode_dir"])
