"""Open a dataset with the real lerobot (separate env, subprocess) and return what it sees.

``lerobot_read(root, indices, keys)`` -> {"len", "num_episodes", "frames": {idx: {key: uint8 HWC}},
"tasks": {idx: str}}.  Skips the calling test (pytest.skip with the reason) only when the
lerobot environment is absent; any failure inside lerobot is raised as an AssertionError.
"""
from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

LEROBOT_PY = Path(os.environ.get("CURATE_LEROBOT_PY", "/work/venv-lerobot/bin/python"))

_SCRIPT = r"""
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, out, idx, keys = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
ds = LeRobotDataset("local/compat_check", root=root)
res = {"len": len(ds), "num_episodes": ds.num_episodes, "tasks": {}, "episode_index": {}, "frame_index": {}}
for i in idx:
    item = ds[i]
    res["tasks"][str(i)] = item["task"]
    res["episode_index"][str(i)] = int(item["episode_index"])
    res["frame_index"][str(i)] = int(item["frame_index"])
    for k in keys:
        x = item[k].numpy()  # C,H,W float 0-1
        np.save(f"{out}/{i}__{k}.npy", (np.clip(x.transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8))
json.dump(res, open(f"{out}/res.json", "w"))
"""


def lerobot_available() -> tuple[bool, str]:
    if not LEROBOT_PY.exists():
        return False, f"lerobot environment not found at {LEROBOT_PY} (set CURATE_LEROBOT_PY)"
    return True, ""


def lerobot_read(root, indices=(), keys=(), timeout=300) -> dict:
    ok, why = lerobot_available()
    if not ok:
        pytest.skip(why)
    with tempfile.TemporaryDirectory() as td:
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
               "HF_HOME": str(Path(td) / "hf")}
        env.pop("PYTHONPATH", None)
        p = subprocess.run([str(LEROBOT_PY), "-c", _SCRIPT, str(root), td, json.dumps(list(map(int, indices))),
                            json.dumps(list(keys))], capture_output=True, text=True, timeout=timeout, env=env)
        if p.returncode != 0:
            raise AssertionError(f"lerobot failed to read {root}:\n{p.stderr[-4000:]}")
        res = json.loads((Path(td) / "res.json").read_text())
        res["frames"] = {i: {k: np.load(Path(td) / f"{i}__{k}.npy") for k in keys} for i in indices}
    return res
