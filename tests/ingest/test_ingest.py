"""curate ingest end to end: every source family, bad input, resume after SIGKILL, clusters."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import yaml
from click.testing import CliRunner

from curate.cli import main
from curate.framestore import iter_samples, read_episode
from tests.fixtures import (corrupt, read_frame_id, write_egodex, write_lerobot_v21, write_lerobot_v30,
                            write_roboreward, write_videofolder)

REPO = Path(__file__).resolve().parents[2]


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.fixture(scope="module")
def families(tmp_path_factory):
    base = tmp_path_factory.mktemp("families")
    return {
        "v30": write_lerobot_v30(base / "v30", n_episodes=3, fps=30, lengths=[45, 60, 30], episodes_per_video_file=2),
        "v21": write_lerobot_v21(base / "v21", n_episodes=2, fps=30, lengths=[40, 50]),
        "egodex": write_egodex(base / "egodex", parts={"part1": {"fold_towel": 2}}),
        "rr": write_roboreward(base / "rr"),
        "vf": write_videofolder(base / "vf"),
    }


def _recipe(tmp_path, sources, **extra) -> Path:
    r = {"output": str(tmp_path / "out"), "resolution": [32, 24], "ingest": {"episodes_per_shard": 2},
         "encode": {"enabled": False},  # these test the catalog + frame store; tests/encode the shards
         "sources": sources, **extra}
    p = tmp_path / "recipe.yaml"
    p.write_text(yaml.safe_dump(r))
    return p


def _sources(f):
    return [
        {"name": "v30", "format": "lerobot", "path": f["v30"]["root"], "fps": 10.0, "embodiment": "panda"},
        {"name": "v21", "format": "lerobot", "path": f["v21"]["root"], "fps": 5.0},
        {"name": "ego", "format": "egodex", "path": f["egodex"]["root"], "fps": 10.0},
        {"name": "rr", "format": "roboreward", "path": f["rr"]["root"], "fps": 5.0, "splits": ["train"]},
        {"name": "vf", "format": "videofolder", "path": f["vf"]["root"], "fps": 6.0},
    ]


def test_all_families(tmp_path, families, ray_local):
    before = {k: _tree_digest(Path(v["root"])) for k, v in families.items()}
    r = CliRunner().invoke(main, ["ingest", str(_recipe(tmp_path, _sources(families)))])
    assert r.exit_code == 0, r.output
    out = tmp_path / "out" / "ingest"
    cat = pl.read_parquet(out / "episodes.parquet")
    assert cat.height == 3 + 2 + 2 + 4 + 3
    assert (cat["status"] == "ok").all()
    assert cat["episode_key"].n_unique() == cat.height
    counts = dict(cat.group_by("dataset").len().iter_rows())
    assert counts == {"v30": 3, "v21": 2, "ego": 2, "rr": 4, "vf": 3}
    # resampled frame counts: round(duration * fps) (nearest-frame picks at j / fps)
    v30 = cat.filter(pl.col("dataset") == "v30").sort("episode_index")
    assert v30["n_frames"].to_list() == [15, 20, 10]
    assert v30["n_source_frames"].to_list() == [45, 60, 30]
    rr = cat.filter(pl.col("dataset") == "rr")
    assert sorted(rr["reward"].to_list()) == [3.0, 5.0, 5.0, 5.0]
    # the stored frames are the source frames nearest to j / fps (the fixture embeds the frame id)
    row = v30.row(1, named=True)
    meta, frames = read_episode(out / "frames", row["frames_shard"], row["episode_key"])
    assert meta["source_index"] == [3 * j for j in range(20)]
    assert frames.shape == (20, 24, 32, 3)
    assert meta["timestamp"][1] == pytest.approx(0.1)
    # the catalog schema holds what the issue names
    for col in ("episode_key", "dataset", "format", "embodiment", "source_id", "task", "task_key", "source_fps",
                "n_source_frames", "fps", "n_frames", "camera", "video_path", "from_timestamp", "to_timestamp",
                "width", "height", "split", "reward", "success", "status"):
        assert col in cat.columns
    assert cat.filter(pl.col("dataset") == "v30")["embodiment"].to_list() == ["panda"] * 3
    # sources are never modified
    assert {k: _tree_digest(Path(v["root"])) for k, v in families.items()} == before
    # a rerun skips everything; an incompatible rerun needs --overwrite
    r = CliRunner().invoke(main, ["ingest", str(_recipe(tmp_path, _sources(families)))])
    assert r.exit_code == 0 and "8/8 units (8 already done)" in r.output
    r = CliRunner().invoke(main, ["ingest", str(_recipe(tmp_path, _sources(families), resolution=[16, 16]))])
    assert r.exit_code == 2 and "--overwrite" in r.output


def test_frame_pick_is_nearest_source_frame(tmp_path, ray_local):
    ds = write_lerobot_v30(tmp_path / "d", n_episodes=1, fps=30, lengths=[61], size=(128, 96))
    rec = _recipe(tmp_path, [{"name": "d", "format": "lerobot", "path": ds["root"], "fps": 7.0}],
                  resolution=[128, 96])
    assert CliRunner().invoke(main, ["ingest", str(rec)]).exit_code == 0
    cat = pl.read_parquet(tmp_path / "out" / "ingest" / "episodes.parquet")
    meta, frames = read_episode(tmp_path / "out" / "ingest" / "frames", cat["frames_shard"][0], cat["episode_key"][0])
    want = [int(round(j / 7 * 30)) for j in range(len(frames))]
    assert meta["source_index"] == want
    assert [read_frame_id(f) for f in frames] == want


def _bad_sources(tmp_path, families):
    import shutil

    def copy(key, name):
        dst = tmp_path / name
        shutil.copytree(families[key]["root"], dst)
        return dst

    srcs = []
    # LeRobot v3.0: truncated video file holding episodes 0 and 1
    d = copy("v30", "trunc")
    corrupt.truncate_file(next((d / "videos").rglob("file-000.mp4")))
    srcs.append({"name": "trunc", "format": "lerobot", "path": str(d), "fps": 10.0})
    # LeRobot v2.1: zero-frame video for episode 0, video length mismatch for episode 1
    d = copy("v21", "v21bad")
    vids = sorted((d / "videos").rglob("*.mp4"))
    corrupt.write_zero_frame_video(vids[0])
    corrupt.rewrite_video_length(vids[1], 20, codec="h264")
    srcs.append({"name": "v21bad", "format": "lerobot", "path": str(d), "fps": 5.0})
    # missing info.json; wrong fps in info.json
    d = copy("v30", "noinfo")
    corrupt.remove_info(d)
    srcs.append({"name": "noinfo", "format": "lerobot", "path": str(d), "fps": 5.0})
    d = copy("v30", "wrongfps")
    corrupt.set_info_fps(d, 12)
    srcs.append({"name": "wrongfps", "format": "lerobot", "path": str(d), "fps": 5.0})
    d = copy("v30", "nofeature")
    corrupt.drop_feature(d, "observation.images.front")
    srcs.append({"name": "nofeature", "format": "lerobot", "path": str(d), "fps": 5.0,
                 "camera": "observation.images.front"})
    # EgoDex: unreadable HDF5 and one without instruction attributes
    d = copy("egodex", "egobad")
    h5 = sorted(d.rglob("*.hdf5"))
    corrupt.write_unreadable_hdf5(h5[0])
    corrupt.strip_instruction(h5[1])
    srcs.append({"name": "egobad", "format": "egodex", "path": str(d), "fps": 10.0})
    # RoboReward: a non-JSON line and file names escaping the root (../, absolute, symlink outside)
    d = copy("rr", "rrbad")
    meta = d / "train" / "metadata.jsonl"
    corrupt.append_raw_line(meta, b"{not json")
    corrupt.append_json_line(meta, {"file_name": "../../etc/passwd.mp4", "task": "x", "reward": 5})
    corrupt.append_json_line(meta, {"file_name": "/etc/hosts.mp4", "task": "x", "reward": 5})
    outside = tmp_path / "outside.mp4"
    outside.write_bytes(Path(next((d / "train").rglob("*.mp4"))).read_bytes())
    corrupt.symlink_outside(d / "train" / "bridge" / "evil.mp4", outside)
    corrupt.append_json_line(meta, {"file_name": "bridge/evil.mp4", "task": "x", "reward": 5})
    srcs.append({"name": "rrbad", "format": "roboreward", "path": str(d), "fps": 5.0})
    # non-UTF-8 task string; an empty source
    d = copy("v30", "nonutf8")
    corrupt.v30_non_utf8_task(d, 0)
    srcs.append({"name": "nonutf8", "format": "lerobot", "path": str(d), "fps": 5.0})
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "manifest.jsonl").write_text("")
    srcs.append({"name": "empty", "format": "videofolder", "path": str(tmp_path / "empty"), "fps": 5.0})
    srcs.append({"name": "good", "format": "videofolder", "path": families["vf"]["root"], "fps": 6.0})
    return srcs


def test_bad_input_is_recorded_and_the_rest_completes(tmp_path, families, ray_local):
    srcs = _bad_sources(tmp_path, families)
    digests = {s["name"]: _tree_digest(Path(s["path"])) for s in srcs}
    r = CliRunner().invoke(main, ["ingest", str(_recipe(tmp_path, srcs))])
    assert r.exit_code == 3, r.output
    assert "failed: see" in r.output and "errors.parquet" in r.output
    out = tmp_path / "out" / "ingest"
    errs = pq.read_table(out / "errors.parquet").to_pylist()
    by_unit = {}
    for e in errs:
        by_unit.setdefault(e["unit_id"].split(":")[0].split("-")[0], []).append(e)

    def has(ds, cls, *words):
        rows = [e for e in by_unit.get(ds, []) if e["error_class"] == cls]
        assert rows, f"{ds}: no {cls} among {by_unit.get(ds)}"
        msg = " ".join(e["message"] for e in rows)
        for w in words:
            assert w in msg, f"{ds}: {w!r} not in {msg!r}"

    has("trunc", "VideoDecodeError", "file-000.mp4")
    has("v21bad", "VideoDecodeError", "episode_000000.mp4")
    has("v21bad", "LengthMismatch", "episode_000001")
    has("noinfo", "MissingMetadata", "info.json")
    has("wrongfps", "BadMetadata", "fps")
    has("nofeature", "BadMetadata", "observation.images.front")
    has("egobad", "BadMetadata", "0.hdf5")
    has("egobad", "MissingInstruction", "1.hdf5")
    has("rrbad", "BadMetadata", "metadata.jsonl")
    assert sum(e["error_class"] == "PathEscapes" for e in by_unit["rrbad"]) == 3
    has("nonutf8", "MissingInstruction", "not valid UTF-8")
    has("empty", "EmptySource")
    cat = pl.read_parquet(out / "episodes.parquet")
    good = cat.filter(pl.col("dataset") == "good")
    assert good.height == 3 and (good["status"] == "ok").all()
    # episodes that failed while decoding are in the catalog with their reason
    failed = cat.filter(pl.col("status") == "failed")
    assert set(failed["dataset"].to_list()) >= {"trunc", "v21bad"}
    assert all(e for e in failed["error"].to_list())
    # the intact episode of the truncated dataset (its own video file) is ingested
    assert cat.filter((pl.col("dataset") == "trunc") & (pl.col("status") == "ok")).height == 1
    assert {s["name"]: _tree_digest(Path(s["path"])) for s in srcs} == digests


def _store_digest(out: Path) -> dict:
    cat = pq.read_table(out / "episodes.parquet")
    shards = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((out / "frames").glob("*.tar"))}
    return {"catalog": cat.to_pylist(), "shards": shards}


@pytest.mark.slow
def test_resume_after_sigkill(tmp_path):
    """Kill ingest part-way (SIGKILL), rerun: same catalog and frame store as one clean run."""
    ds = write_lerobot_v30(tmp_path / "src", n_episodes=16, fps=30, lengths=[90] * 16, size=(64, 48),
                           episodes_per_video_file=4)
    src = [{"name": "d", "format": "lerobot", "path": ds["root"], "fps": 10.0}]
    clean = _recipe(tmp_path / "clean", src) if (tmp_path / "clean").mkdir() is None else None
    killed_dir = tmp_path / "killed"
    killed_dir.mkdir()
    killed = _recipe(killed_dir, src, ingest={"episodes_per_shard": 1})
    clean = _recipe(tmp_path / "clean", src, ingest={"episodes_per_shard": 1})
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "curate.cli", "--num-cpus", "1", "ingest"]
    p = subprocess.Popen(cmd + [str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    ledger = killed_dir / "out" / "ingest" / "_ledger"
    t0 = time.time()
    while time.time() - t0 < 120:
        if ledger.is_dir() and len(list(ledger.glob("*.json"))) >= 4:
            break
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done_before = len(list(ledger.glob("*.json")))
    assert 4 <= done_before < 16, done_before  # really part-way
    assert not (killed_dir / "out" / "ingest" / "episodes.parquet").exists()
    r = subprocess.run(cmd + [str(killed)], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"({done_before} already done)" in r.stderr or "already done" in r.stderr
    r = subprocess.run(cmd + [str(clean)], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    a, b = _store_digest(killed_dir / "out" / "ingest"), _store_digest(tmp_path / "clean" / "out" / "ingest")
    assert a["shards"] == b["shards"]
    assert a["catalog"] == b["catalog"]
    assert len(a["catalog"]) == 16
    # no leftover temporary files
    assert not [p for p in (killed_dir / "out").rglob(".*tmp-*")]


@pytest.mark.slow
def test_joins_a_ray_cluster(tmp_path, families):
    """--address joins an existing (here: two-node, loopback) cluster instead of starting Ray."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, connect=False,
                      head_node_args={"num_cpus": 1, "node_ip_address": "127.0.0.1", "include_dashboard": False})
    cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
    try:
        rec = _recipe(tmp_path, _sources(families)[:2])
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        env.pop("RAY_ADDRESS", None)
        r = subprocess.run([sys.executable, "-m", "curate.cli", "--address", cluster.address, "ingest", str(rec)],
                           env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert "Started a local Ray instance" not in r.stderr
        cat = pl.read_parquet(tmp_path / "out" / "ingest" / "episodes.parquet")
        assert cat.height == 5 and (cat["status"] == "ok").all()
        # without --address: a local start of its own, not an attempt to join the cluster running here
        r = subprocess.run([sys.executable, "-m", "curate.cli", "--num-cpus", "1", "ingest", str(rec), "--overwrite"],
                           env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    finally:
        cluster.shutdown()
