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
    rp2 = tmp_path / "cnn.yaml"
    rp2.write_text(yaml.safe_dump({**yaml.safe_load(rp.read_text()), "model": {"preset": "cnn-baseline"}}))
    r = CliRunner().invoke(main, ["train", str(rp2)])
    assert r.exit_code == 2 and "cnn-baseline trains on the local frame store" in r.output
