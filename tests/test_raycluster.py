"""A local Ray start binds loopback only, even in a process that never set Ray's environment itself
(a user's shell: the test session's conftest sets it, so this runs in a fresh interpreter)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PROBE = """
from curate.raycluster import init_ray, shutdown_ray
init_ray(num_cpus=1)
import ray
print("GCS", ray.get_runtime_context().gcs_address)
shutdown_ray()
"""


def test_local_start_binds_loopback_without_ray_env():
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    p = subprocess.run([sys.executable, "-c", PROBE], env={**env, "PYTHONPATH": str(REPO)}, capture_output=True,
                       text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    gcs = [ln.split()[1] for ln in p.stdout.splitlines() if ln.startswith("GCS ")]
    assert gcs and gcs[0].startswith("127.0.0.1:"), p.stdout
