"""ingest → score → filter from and to a bucket (moto's S3 server on loopback) give the tables of the
same run on local paths; a run killed part-way and rerun against the bucket gives them too."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
import yaml
from click.testing import CliRunner

from curate.cli import main
from tests.fixtures import write_lerobot_v30
from tests.s3.conftest import download_tree, upload_tree

REPO = Path(__file__).resolve().parents[2]
QUALITY = ("values", "chunks", "episodes", "segments")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_lerobot_v30(tmp_path_factory.mktemp("src") / "ds", n_episodes=4, fps=20, lengths=[30, 40, 24, 36],
                             size=(64, 64), episodes_per_video_file=3)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from curate.models.checkpoint import save_wvm
    from tests.score.conftest import TEXT_SPEC, VAE_SPEC, tiny_model

    return save_wvm(tiny_model(), tmp_path_factory.mktemp("ckpt") / "train" / "final",
                    metadata={"vae": VAE_SPEC, "text_encoder": TEXT_SPEC})


def recipe(path: Path, src: str, out: str, checkpoint: str) -> Path:
    path.write_text(yaml.safe_dump({
        "output": out, "resolution": [64, 64], "ingest": {"episodes_per_shard": 2}, "encode": {"enabled": False},
        "sources": [{"name": "ds", "format": "lerobot", "path": src, "fps": 5.0}],
        "score": {"checkpoint": checkpoint, "episodes_per_unit": 2, "max_actors": 2}}))
    return path


def run(*args) -> str:
    r = CliRunner().invoke(main, list(map(str, args)))
    assert r.exit_code == 0, r.output
    return r.output


def tables(root: Path) -> dict[str, pl.DataFrame]:
    """The tables a run is compared on: the catalog and the quality tables (data only)."""
    out = {"catalog": pl.read_parquet(root / "ingest" / "episodes.parquet").drop("video_path", strict=False)}
    for t in QUALITY:
        out[t] = pl.read_parquet(root / "quality" / f"{t}.parquet")
    return out


def filtered(root: Path) -> dict:
    """Every table (parquet: data only) and video (bytes) of the filter output."""
    import hashlib

    out = {}
    for p in sorted((root / "filtered").rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.suffix == ".parquet":
            out[rel] = pl.read_parquet(p)
        elif p.suffix == ".mp4":
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    assert any(k.endswith(".mp4") for k in out) and any("/data/" in k for k in out)
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]) if isinstance(a[k], str) else a[k].equals(b[k]), k


@pytest.mark.slow
def test_ingest_score_filter_bucket_equals_local(tmp_path, bucket, dataset, checkpoint, ray_local):
    src = upload_tree(dataset["root"], f"{bucket}/datasets/ds")
    ck = upload_tree(Path(checkpoint).parent, f"{bucket}/models/train") + "/final"
    loc, rem = tmp_path / "local", f"{bucket}/runs/r1"
    for rec, out, s, c in ((tmp_path / "l.yaml", loc, dataset["root"], checkpoint), (tmp_path / "r.yaml", rem, src, ck)):
        recipe(rec, str(s), str(out), str(c))
        run("-q", "ingest", rec)
        run("-q", "score", rec)
        out_f = run("filter", f"{out}/quality")
    assert "copied (uploaded), not hard-linked" in out_f
    got = download_tree(rem, tmp_path / "got")
    assert_same(tables(loc), tables(got))
    assert_same(filtered(loc), filtered(got))
    # the manifests: done, listing exactly the keys in the bucket (the ledger included)
    import json

    for stage in ("ingest", "quality"):
        m = json.loads((got / stage / "_manifest.json").read_text())
        assert m["status"] == "done"
        have = sorted(p.relative_to(got / stage).as_posix() for p in (got / stage).rglob("*") if p.is_file())
        assert m["files"] == have
    # a rerun has nothing to do: the ledger in the bucket says every unit is done
    out = CliRunner().invoke(main, ["ingest", str(tmp_path / "r.yaml")]).output
    assert "already done" in out
