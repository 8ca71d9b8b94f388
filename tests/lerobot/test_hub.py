"""Repo ids offline: `lerobot:ORG/NAME` sources resolve through HF_LEROBOT_HOME, `curate filter
--repo-id` places the output there, and lerobot (reader env) opens it by repo id with no root."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from click.testing import CliRunner

from curate.lerobot import hub
from curate.stage import StageError
from tests.filter.helpers import lerobot_episodes, setup
from tests.filter.lerobot_env import lerobot_python

V30 = Path(__file__).resolve().parents[2].parent / "shared" / "samples" / "lerobot-v3.0"


@pytest.fixture
def home(tmp_path, monkeypatch):
    if not V30.is_dir():
        pytest.skip("shared samples not found")
    h = tmp_path / "lerobot_home"
    monkeypatch.setenv("HF_LEROBOT_HOME", str(h))
    hub._copy_tree(V30, h / "local" / "src")
    return h


def test_home_resolution_follows_lerobot(monkeypatch, tmp_path):
    monkeypatch.delenv("HF_LEROBOT_HOME", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    assert hub.lerobot_home() == tmp_path / "hf" / "lerobot"
    monkeypatch.delenv("HF_HOME")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert hub.lerobot_home() == Path("~/.cache/huggingface/lerobot").expanduser()
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "h"))
    assert hub.lerobot_home() == tmp_path / "h"
    for bad in ("../x", "a/b/c", "/abs/x", "a/..", "noslash"):
        with pytest.raises(StageError, match="not a repo id"):
            hub.repo_root(bad)


def test_source_repo_id_resolves_offline(home):
    from curate.cli import _source_spec

    assert hub.resolve("lerobot:local/src") == str(home / "local" / "src")
    assert hub.resolve(str(V30)) == str(V30)  # a path stays a path
    with pytest.raises(StageError, match=r"no LeRobot dataset at .*local/absent"):
        hub.resolve("lerobot:local/absent")
    s = _source_spec("lerobot:local/src")  # `curate ingest --source lerobot:local/src`
    assert s == {"name": "src", "format": "lerobot", "path": str(home / "local" / "src")}


def test_filter_repo_id_output_opens_by_repo_id_in_lerobot(home, tmp_path):
    from curate.cli import main

    q = setup(tmp_path, [("src", "lerobot", "/nonexistent", *lerobot_episodes("src", str(V30)))])
    args = ["filter", str(q), "--out", str(tmp_path / "out"), "--source", "src=lerobot:local/src",
            "--repo-id", "local/src_curated"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    dst = home / "local" / "src_curated"
    assert "lerobot-train --dataset.repo_id=local/src_curated" in r.output
    info = json.loads((dst / "meta" / "info.json").read_text())
    rep = json.loads((tmp_path / "out" / "filter_report.json").read_text())
    assert info["total_frames"] == rep["datasets"]["src"]["frames_out"]
    assert rep["inputs"]["sources"]["src"]["path"] == str(home / "local" / "src")
    assert (dst / "sarm_progress.parquet").is_file() and (dst / "meta" / "curate_lineage.parquet").is_file()
    r = CliRunner().invoke(main, args)  # exists: refused without --overwrite
    assert r.exit_code == 2 and "exists" in r.output
    py = lerobot_python()
    if py is None:
        pytest.skip("no lerobot reader environment")
    env = {**os.environ, "HF_LEROBOT_HOME": str(home), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_HOME": str(tmp_path / "hf")}
    env.pop("PYTHONPATH", None)
    code = ("import json; from lerobot.datasets.lerobot_dataset import LeRobotDataset as D; "
            "d = D('local/src_curated'); it = d[len(d) - 1]; "
            "print(json.dumps({'root': str(d.root), 'len': len(d), 'eps': d.num_episodes, 'i': int(it['index'])}))")
    p = subprocess.run([str(py), "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"root": str(dst), "len": info["total_frames"], "eps": info["total_episodes"],
                   "i": info["total_frames"] - 1}
