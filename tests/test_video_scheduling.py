"""Encoding a LeRobot video must leave the process on the normal scheduler: SVT-AV1 switches
the encoding thread to SCHED_FIFO where it may (root), which starved a shared 2-core box."""
from __future__ import annotations

import os

import numpy as np
import pytest

from curate.lerobot._video import encode_episode


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling API")
def test_av1_encode_leaves_normal_scheduling():
    frames = np.random.default_rng(0).integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    assert encode_episode(frames, fps=10)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling API")
def test_av1_test_fixture_leaves_normal_scheduling(tmp_path):
    # the tests' own AV1 fixture writer: a real-time pytest process makes every curate subprocess
    # and Ray worker it starts real-time too
    from tests.fixtures.video import write_video

    write_video(tmp_path / "a.mp4", 6, codec="av1")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
