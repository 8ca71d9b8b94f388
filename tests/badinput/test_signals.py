"""Ctrl-C / SIGTERM to a running `curate ingest` (a subprocess): exit 130 / 143, no
traceback, no Ray process of that run left, a message saying how to resume; a rerun resumes.
Processes of a run are found by an environment tag every Ray process inherits (never the
test session's own Ray)."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml

from tests.fixtures import write_lerobot_v30

REPO = Path(__file__).resolve().parents[2]
TAG = "CURATE_SIGNAL_TEST_RUN"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_lerobot_v30(tmp_path_factory.mktemp("sig") / "v30", n_episodes=8, fps=30, lengths=[60] * 8,
                             episodes_per_video_file=4)


def _recipe(tmp_path, ds) -> Path:
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump({"output": str(tmp_path / "out"), "resolution": [32, 24],
                                 "ingest": {"episodes_per_shard": 1}, "encode": {"enabled": False},
                                 "sources": [{"name": "d", "format": "lerobot", "path": ds["root"], "fps": 10.0}]}))
    return p


def _tagged(tag: str) -> list[int]:
    """pids of live processes started with TAG=tag in their environment."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            env = Path(f"/proc/{d}/environ").read_bytes()
            state = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if f"{TAG}={tag}".encode() in env.split(b"\0") and state != "Z":
            out.append(int(d))
    return out


class Run:
    def __init__(self, rec: Path):
        self.tag = uuid.uuid4().hex
        env = {**os.environ, "PYTHONPATH": str(REPO), TAG: self.tag}
        env.pop("RAY_ADDRESS", None)
        self.p = subprocess.Popen([sys.executable, "-m", "curate.cli", "--num-cpus", "1", "ingest", str(rec)],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self.t = threading.Thread(target=lambda: self.lines.extend(iter(self.p.stderr.readline, "")), daemon=True)
        self.t.start()

    def wait_for(self, cond, timeout=180.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if cond():
                return True
            if self.p.poll() is not None:
                return False
            time.sleep(0.02)
        raise AssertionError("timed out: " + "".join(self.lines))

    def finish(self) -> tuple[int, str]:
        rc = self.p.wait(timeout=120)
        self.t.join(timeout=10)
        return rc, "".join(self.lines)

    def assert_no_ray_left(self):
        t0 = time.monotonic()
        while _tagged(self.tag) and time.monotonic() - t0 < 20:
            time.sleep(0.2)
        assert _tagged(self.tag) == [], "Ray processes of the run are still alive"


def _clean(stderr: str):
    for bad in ("Traceback", "Exception ignored", "*** SIG", "Stack trace", "KeyboardInterrupt"):
        assert bad not in stderr, stderr


def _ledger(tmp_path) -> list[Path]:
    d = tmp_path / "out" / "ingest" / "_ledger"
    return sorted(d.glob("*.json")) if d.is_dir() else []


@pytest.mark.slow
@pytest.mark.parametrize("sig,rc", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_mid_run_stops_and_a_rerun_resumes(tmp_path, dataset, sig, rc):
    rec = _recipe(tmp_path, dataset)
    run = Run(rec)
    assert run.wait_for(lambda: len(_ledger(tmp_path)) >= 1), "finished before the signal"
    run.p.send_signal(sig)
    code, err = run.finish()
    assert code == rc, err
    _clean(err)
    assert "interrupted" in err and "rerun the same command to resume" in err and "_ledger" in err
    run.assert_no_ray_left()
    done = len(_ledger(tmp_path))
    said = re.search(r"ingest: (\d+)/(\d+) units done", err)
    assert said, err
    # the line reports what the ledger holds, and the run stopped before its last unit
    assert int(said.group(1)) == done and 0 < done < int(said.group(2)), err
    if sig == signal.SIGINT:  # the rerun resumes (SIGTERM leaves the same state)
        again = Run(rec)
        code, err = again.finish()
        assert code == 0, err
        assert f"({done} already done)" in err
        again.assert_no_ray_left()


@pytest.mark.slow
def test_ctrl_c_during_shutdown(tmp_path, dataset):
    """Ctrl-C right after the summary line, while Ray shuts down: still no traceback, no
    'Exception ignored in atexit', no Ray process left; 130 (or 0 if it had already exited)."""
    rec = _recipe(tmp_path, dataset)
    run = Run(rec)
    run.wait_for(lambda: any(ln.startswith("ingest: ") for ln in run.lines), timeout=300)
    if run.p.poll() is None:
        run.p.send_signal(signal.SIGINT)
    code, err = run.finish()
    assert code in (0, 130), err
    _clean(err)
    if code == 130:
        assert "interrupted (Ctrl-C)" in err
    run.assert_no_ray_left()
    assert (tmp_path / "out" / "ingest" / "episodes.parquet").is_file()


def test_ctrl_c_during_training_names_the_checkpoint_to_resume_from(tmp_path):
    """Ctrl-C to `curate train` after a checkpoint: 130, no traceback, and the line names the run folder
    and the step of the last checkpoint saved (what a rerun resumes from), not "no unit had finished"."""
    import json

    from tests.encode._data import TASKS, smooth_episode
    from tests.helpers import make_ingested
    from tests.train.test_cnn_baseline import _recipe as cnn_recipe

    make_ingested(tmp_path / "ingest", [{"frames": smooth_episode(T, i), "task": TASKS[i % 2]}
                                        for i, T in enumerate([12, 16, 10, 14])], per_shard=2)
    r = cnn_recipe(tmp_path, 100_000)
    r["train"]["checkpoint_every"] = 5
    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump(r))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-m", "curate.cli", "train", str(rec)], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    latest = tmp_path / "train" / "latest.json"
    t0 = time.monotonic()
    while not latest.exists() and p.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    assert latest.exists(), "no checkpoint before the deadline"
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=120)[1]
    assert p.returncode == 130, err
    _clean(err)
    step = json.loads(latest.read_text())["step"]
    assert f"{tmp_path / 'train'}: checkpoint of step {step} saved; rerun the same command to resume from it" in err, err
