"""ingest → score → filter from and to a bucket (moto's S3 server on loopback) give the tables of the
same run on local paths; a run killed part-way and rerun against the bucket gives them too."""
from __future__ import annotations

import contextlib
import json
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

from curate import storage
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


def recipe(path: Path, src: str, out: str, checkpoint: str, **source) -> Path:
    path.write_text(yaml.safe_dump({
        "output": out, "resolution": [64, 64], "ingest": {"episodes_per_shard": 2}, "encode": {"enabled": False},
        "sources": [{"name": "ds", "format": "lerobot", "path": src, "fps": 5.0, **source}],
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
    for rec, out, s, c in ((tmp_path / "l.yaml", loc, dataset["root"], checkpoint),
                           (tmp_path / "r.yaml", rem, src, ck)):
        recipe(rec, str(s), str(out), "unused")
        run("-q", "ingest", rec)
        run("-q", "score", rec, "--checkpoint", c)  # an s3:// checkpoint on the command line
        out_f = run("filter", f"{out}/quality")
    assert "copied (uploaded), not hard-linked" in out_f
    # the filter report names what it read by URI, not this machine's cached copies
    fr = storage.read_json(f"{rem}/filtered/filter_report.json")["inputs"]
    assert (fr["quality"], fr["catalog"], fr["sources"]["ds"]["path"]) == (
        f"{rem}/quality", f"{rem}/ingest/episodes.parquet", src)
    # curate bench with its inputs and output in the bucket: the same figures as the local bench
    ann = tmp_path / "ann.jsonl"
    ann.write_text("".join(json.dumps({"dataset": "ds", "episode_index": e, "type": "expert", "m": None, "n": None,
                                       "T": t}) + "\n" for e, t in enumerate([30, 40, 24, 36])))  # source frames
    ann_uri = f"{bucket}/annotations/ann.jsonl"
    storage.publish(ann, ann_uri)
    run("-q", "bench", "--values", loc / "quality", "--annotations", ann, "--out", loc / "bench")
    run("-q", "bench", "--values", f"{rem}/quality", "--annotations", ann_uri, "--out", f"{rem}/bench")
    got = download_tree(rem, tmp_path / "got")
    assert json.loads((got / "bench" / "metrics.json").read_text()) == json.loads((loc / "bench" / "metrics.json")
                                                                                  .read_text())
    assert pl.read_parquet(got / "bench" / "per_trajectory.parquet").equals(
        pl.read_parquet(loc / "bench" / "per_trajectory.parquet"))
    # curate report of the run in the bucket: the same page files, the source videos fetched by key
    run("-q", "report", loc / "quality", "--annotations", ann, "--out", loc / "report")
    run("-q", "report", f"{rem}/quality", "--annotations", ann_uri, "--out", f"{rem}/report")
    got = download_tree(rem, tmp_path / "got")
    files = [sorted(p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file())
             for d in (loc / "report", got / "report")]
    assert files[0] == files[1] and "index.html" in files[0]
    media = [f for f in files[0] if f.startswith("media/") and f.endswith(".mp4")]
    assert media and all((loc / "report" / f).read_bytes() == (got / "report" / f).read_bytes() for f in media)
    assert "Filter run" in (got / "report" / "index.html").read_text()  # the filter run beside the quality folder
    assert_same(tables(loc), tables(got))
    assert_same(filtered(loc), filtered(got))
    # the manifests: done, listing exactly the keys in the bucket (the ledger included)

    for stage in ("ingest", "quality"):
        m = json.loads((got / stage / "_manifest.json").read_text())
        assert m["status"] == "done"
        have = sorted(p.relative_to(got / stage).as_posix() for p in (got / stage).rglob("*") if p.is_file())
        assert m["files"] == have
    # a rerun has nothing to do: the ledger in the bucket says every unit is done
    out = CliRunner().invoke(main, ["ingest", str(tmp_path / "r.yaml")]).output
    assert "already done" in out
    # the filter manifest in the bucket says so, also to a node with another cache (new copies, new mtimes)
    os.environ["CURATE_CACHE"], cache = str(tmp_path / "another-cache"), os.environ["CURATE_CACHE"]
    try:
        assert "[already done]" in run("filter", f"{rem}/quality")
    finally:
        os.environ["CURATE_CACHE"] = cache
    # --overwrite replaces the filter output: its own keys only
    from tests.s3.test_storage import _put

    _put(f"{rem}/filtered/NOTES.md", b"a user's file")
    r = CliRunner().invoke(main, ["--overwrite", "filter", f"{rem}/quality", "--top", "0.5"])
    assert r.exit_code == 2 and "did not write" in r.output, r.output
    storage.remove(f"{rem}/filtered", ["NOTES.md"])
    os.environ["HF_LEROBOT_HOME"] = str(tmp_path / "hf")
    try:  # --repo-id places the bucket's output dataset in this node's lerobot home
        out_r = run("--overwrite", "filter", f"{rem}/quality", "--top", "0.5", "--repo-id", "lab/ds-top50")
    finally:
        del os.environ["HF_LEROBOT_HOME"]
    assert "-> repo id lab/ds-top50" in out_r
    m = json.loads(storage.local_copy(f"{rem}/filtered/_manifest.json").read_text())
    assert sorted(storage.listing(f"{rem}/filtered")) == m["files"]  # nothing stale, nothing foreign
    placed = tmp_path / "hf" / "lab" / "ds-top50"
    want = {k[len("ds/"):]: v for k, v in storage.listing(f"{rem}/filtered").items() if k.startswith("ds/")}
    assert sorted(p.relative_to(placed).as_posix() for p in placed.rglob("*") if p.is_file()) == sorted(want)
    assert all((placed / k).stat().st_size == v["size"] for k, v in want.items())


def _cli(args, env_extra=None, timeout=300):
    env = {**os.environ, "PYTHONPATH": str(REPO), **(env_extra or {})}
    env.pop("RAY_ADDRESS", None)
    p = subprocess.Popen([sys.executable, "-m", "curate.cli", "--num-cpus", "2", *map(str, args)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)  # Ray's processes of a killed driver too
    return p.returncode, err


@pytest.mark.slow
def test_kill_and_rerun_against_the_bucket(tmp_path, bucket, dataset, checkpoint, ray_local):
    """SIGKILL after some units of ingest and of score (test hook CURATE_STAGE_KILL_AFTER_UNITS); the
    reruns resume from the ledger in the bucket and give the tables of an uninterrupted local run."""
    import fsspec.core

    src = upload_tree(dataset["root"], f"{bucket}/datasets/ds")
    rem = f"{bucket}/runs/killed"
    rec = recipe(tmp_path / "r.yaml", src, rem, str(checkpoint))
    raw = yaml.safe_load(rec.read_text())
    raw["ingest"]["episodes_per_shard"] = 1  # 4 units
    rec.write_text(yaml.safe_dump(raw))
    fs, root = fsspec.core.url_to_fs(rem)
    for stage, sub, total in (("ingest", "ingest", 4), ("score", "quality", 2)):
        rc, err = _cli([stage, rec], {"CURATE_STAGE_KILL_AFTER_UNITS": "1"})
        assert rc == -signal.SIGKILL, err
        fs.invalidate_cache()
        ledger = fs.glob(f"{root}/{sub}/_ledger/*.json")
        assert 1 <= len(ledger) < total, ledger
        assert not fs.exists(f"{root}/{sub}/episodes.parquet")  # not finalized
        assert (json.loads(fs.cat(f"{root}/{sub}/_manifest.json"))["status"]) == "running"
        rc, err = _cli([stage, rec])
        assert rc == 0, err
        assert f"({len(ledger)} already done)" in err
    fs.invalidate_cache()
    assert not [k for k in fs.find(root) if ".tmp-" in k]  # no temporary keys left
    loc = tmp_path / "local"
    lrec = recipe(tmp_path / "l.yaml", dataset["root"], str(loc), str(checkpoint))
    raw["output"], raw["sources"][0]["path"] = str(loc), dataset["root"]
    lrec.write_text(yaml.safe_dump(raw))
    run("-q", "ingest", lrec)
    run("-q", "score", lrec)
    assert_same(tables(loc), tables(download_tree(rem, tmp_path / "got")))


@pytest.mark.slow
def test_ingest_with_encode_bucket_equals_local(tmp_path, bucket, dataset, ray_local):
    """`curate ingest --encode` (a random VAE, as in tests/encode) into a bucket: the encode stage's
    workers fetch the saved encoders from the bucket and read the frame store from it."""
    import hashlib

    import torch

    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(shutil.copytree(dataset["root"], tmp_path / "ds"))  # + progress labels beside the dataset
    rows = [(e, f, f / (n - 1)) for e, n in enumerate([30, 40, 24, 36]) for f in range(n)]
    pq.write_table(pa.table({"episode_index": [r[0] for r in rows], "frame_index": [r[1] for r in rows],
                             "progress": [float(r[2]) ** 2 for r in rows]}), root / "progress.parquet")
    src = upload_tree(root, f"{bucket}/datasets/ds")
    loc, rem = tmp_path / "local", f"{bucket}/runs/enc"
    for rec, out, s in ((tmp_path / "l.yaml", loc, root), (tmp_path / "r.yaml", rem, src)):
        recipe(rec, str(s), str(out), "unused", progress_labels="progress.parquet")
        run("-q", "ingest", rec, "--encode")
    got = download_tree(rem, tmp_path / "got")
    labels = pl.read_parquet(got / "encode" / "encoded.parquet")["label_source"].to_list()
    assert labels == ["progress_labels"] * 4, labels  # read from the bucket, as locally

    def encoded(root: Path) -> dict:
        d = {"encoded": pl.read_parquet(root / "encode" / "encoded.parquet")}
        for p in sorted((root / "encode").rglob("*")):
            if p.is_file() and p.suffix == ".tar":
                d[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif p.is_file() and p.suffix == ".safetensors":  # tensors + metadata (its header order is random)
                from safetensors import safe_open

                h = hashlib.sha256()
                with safe_open(str(p), "pt") as f:
                    h.update(json.dumps(f.metadata(), sort_keys=True).encode())
                    for k in sorted(f.keys()):
                        h.update(k.encode() + f.get_tensor(k).view(-1).view(torch.uint8).numpy().tobytes())
                d[p.relative_to(root).as_posix()] = h.hexdigest()
        index = json.loads((root / "encode" / "shards" / "index.json").read_text())
        index.pop("config_hash")  # hashes the source paths (local vs s3://)
        d["index"] = json.dumps(index, sort_keys=True)
        return d

    a, b = encoded(loc), encoded(got)
    assert any(k.endswith(".tar") for k in a) and any(k.startswith("encode/text/") for k in a)
    assert_same(a, b)
