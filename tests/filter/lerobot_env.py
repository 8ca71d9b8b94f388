"""Open a filtered dataset with the real lerobot (separate environment, subprocess).

The interpreter is the one ``tests/lerobot_compat.py`` finds (``$CURATE_LEROBOT_PY[THON]``,
else ``<repo>/.venv-lerobot``, which CI installs). Tests skip, with the reason, only when
it does not exist.
"""
from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

import pytest

from tests.lerobot_compat import LEROBOT_PY

REPO = Path(__file__).resolve().parents[2]


def lerobot_python() -> Path | None:
    return LEROBOT_PY if LEROBOT_PY.exists() else None


# For every probe: the item LeRobotDataset returns for the output index, and the source
# frame decoded by lerobot's own decode_video_frames (same backend, same tolerance) from
# the source video at the source timestamp. Returns max |difference| per probe.
_SCRIPT = r"""
import json, sys
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import decode_video_frames
spec_path, out_path = sys.argv[1], sys.argv[2]
out = {}
for job in json.load(open(spec_path)):
    ds = LeRobotDataset("local/filtered", root=job["root"])
    res = {"len": len(ds), "num_episodes": ds.num_episodes, "fps": ds.fps, "items": []}
    for p in job["probes"]:
        item = ds[p["index"]]
        r = {"index": int(item["index"]), "episode_index": int(item["episode_index"]),
             "frame_index": int(item["frame_index"]), "timestamp": float(item["timestamp"]), "task": item["task"],
             "diff": {}, "frame": {}, "features": {k: item[k].tolist() for k in p.get("features", [])}}
        for key, (src, ts) in p["videos"].items():
            ref = decode_video_frames(src, [ts], ds.tolerance_s, ds.video_backend).squeeze(0)
            got = item[key]
            r["diff"][key] = float((got - ref).abs().max())
            r["frame"][key] = (got.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy().tolist()
        res["items"].append(r)
    out[job["root"]] = res
json.dump(out, open(out_path, "w"))
"""


def lerobot_probe(jobs: list[dict], timeout: int = 300) -> dict:
    """jobs: [{"root": path, "probes": [{"index": i, "videos": {key: [src_path, src_timestamp]},
    "features": [key, ...]}]}] (``features``: per-frame columns returned as lists) —
    one subprocess for all (lerobot's import costs ~10-20 s). Returns {root: result}."""
    py = lerobot_python()
    if py is None:
        pytest.skip("no lerobot reader environment ($CURATE_LEROBOT_PYTHON, <repo>/.venv-lerobot, "
                    ".venv-lerobot): cannot check the output with LeRobotDataset")
    with tempfile.TemporaryDirectory() as td:
        spec = Path(td) / "spec.json"
        spec.write_text(json.dumps(jobs))
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(Path(td) / "hf"),
               "SVT_LOG": "1"}
        env.pop("PYTHONPATH", None)
        p = subprocess.run([str(py), "-c", _SCRIPT, str(spec), str(Path(td) / "out.json")],
                           capture_output=True, text=True, timeout=timeout, env=env)
        if p.returncode != 0:
            raise AssertionError(f"lerobot failed to read the filtered datasets:\n{p.stderr[-4000:]}")
        return json.loads((Path(td) / "out.json").read_text())
