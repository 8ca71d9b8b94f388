"""Simulator tests (skipped where robosuite is not installed, i.e. without curate[sim]):
the scripted oracle solves Lift in every mode, injects a valid segment, and the recorder
writes a LeRobot v3.0 dataset + annotations the rest of the pipeline reads."""
from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is first imported
pytest.importorskip("robosuite")
pytest.importorskip("mujoco")

from benchmarks.policy import curation, recorder, sim  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = sim.make_env("Lift", horizon=recorder.ORACLE_HORIZON["Lift"] + 10)
    yield e
    e.close()


@pytest.mark.parametrize("mode", ["expert", "hesitation", "retry"])
def test_oracle_solves_lift(env, mode):
    ep = recorder.run_oracle_episode(env, "Lift", mode, np.random.default_rng(3), render=None, seed=3)
    assert ep["success"]
    assert ep["states"].shape == (ep["T"], sim.STATE_DIM) and ep["actions"].shape == (ep["T"], 7)
    assert np.all(np.abs(ep["actions"]) <= 1)
    if mode == "expert":
        assert ep["m"] is None
    else:
        assert 0 < ep["m"] < ep["n"] < ep["T"] - 1


def test_seeded_reset_is_reproducible(env):
    a = sim.state_vector(sim.reset_seeded(env, 7), "Lift", None)
    sim.reset_seeded(env, 8)
    b = sim.state_vector(sim.reset_seeded(env, 7), "Lift", None)
    np.testing.assert_array_equal(a, b)


def test_recorder_writes_dataset_and_annotations(env, tmp_path):
    try:
        s = recorder.record(tmp_path / "sub", "Lift", ["hesitation"], seed=0, res=32,
                            codec="h264", env=env)
    except Exception as exc:  # no offscreen GL on this machine
        if "gl" in str(exc).lower():
            pytest.skip(f"no offscreen rendering: {exc}")
        raise
    assert s["episodes"] == 1
    anns = recorder.read_annotations(tmp_path / "sub")
    assert [a["type"] for a in anns] == ["hesitation"] and 0 < anns[0]["m"] < anns[0]["n"]
    fr = curation.read_frames(tmp_path / "sub")
    assert len(fr["index"]) == sum(a["T"] for a in anns) == s["frames"]
    v = curation.oracle_values(tmp_path / "sub")
    assert v.min() == 0 and v.max() == 1


def test_env_model_is_seeded(env):
    """robosuite draws the cube size from env.rng at construction: same model every time."""
    other = sim.make_env("Lift")
    try:
        np.testing.assert_array_equal(env.sim.model.geom_size, other.sim.model.geom_size)
    finally:
        other.close()
