"""Resampled-frame throughput: curate's LeRobot reader vs iterating lerobot's LeRobotDataset.

    PYTHONPATH=. python benchmarks/ingest_vs_lerobot.py [--episodes 12] [--fps 30] [--target-fps 2]

A LeRobot v3.0 dataset (AV1, keyframe every 2 frames, as lerobot writes it) is generated
with ``curate synth`` at ``--fps``. Both sides produce the same resampled frames (target
frame j of each episode = source frame nearest to j / target_fps):

* curate: ``get_reader(...).frames(ep, target_fps, size)`` for every episode, in this process;
* lerobot 0.4.4 (its own environment, ``.venv-lerobot``): ``LeRobotDataset(root=...)``, timed
  inside the subprocess (import and dataset opening excluded), two ways: ``ds[i]`` for exactly
  the global indices of those frames (random access, its torchcodec decoding), and iterating
  the whole dataset as ``for item in ds`` does, keeping the resampled frames.

Prints frames/s for each and the ratio (target ≥ 10×). Skips lerobot when its env is absent.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

LEROBOT_SCRIPT = r"""
import json, sys, time
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, idx = sys.argv[1], json.loads(sys.argv[2])
ds = LeRobotDataset("local/bench", root=root)
key = ds.meta.video_keys[0]
ds[idx[0]]  # warm-up: opens the decoder
t = time.perf_counter()
for i in idx:
    x = ds[i][key]
direct = time.perf_counter() - t
want = set(idx)
t = time.perf_counter()
kept = 0
for i in range(len(ds)):  # what `for item in ds` does, keeping the resampled frames
    x = ds[i][key]
    kept += i in want
full = time.perf_counter() - t
print(json.dumps({"direct": direct, "iterate": full, "frames": len(idx), "total": len(ds), "kept": kept}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--target-fps", type=float, default=2.0)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()

    from curate.sources import SourceConfig, get_reader
    from curate.sources.base import EpisodeRef
    from curate.synth import run_synth

    work = Path(tempfile.mkdtemp(prefix="curate_vs_lerobot_"))
    root = work / "ds"
    run_synth(root, episodes=args.episodes, seed=0, fps=args.fps, resolution=(args.size, args.size),
              length_range=(60, 120))
    reader = get_reader(SourceConfig(name="ds", format="lerobot", path=str(root), fps=args.target_fps))
    eps = [e for e in reader.list_episodes() if isinstance(e, EpisodeRef)]

    import pyarrow.parquet as pq

    epmeta = pq.read_table(next((root / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    start = {r["episode_index"]: r["dataset_from_index"] for r in epmeta}
    t = time.perf_counter()
    global_idx = []
    n = 0
    for ep in eps:
        for fr in reader.frames(ep, args.target_fps, (args.size, args.size)):
            global_idx.append(start[ep.episode_index] + fr.source_index)
            n += 1
    ours = time.perf_counter() - t
    print(f"curate:  {n} resampled frames in {ours:.3f} s = {n / ours:,.0f} frames/s "
          f"({args.episodes} episodes, {args.fps} -> {args.target_fps} fps, {args.size}px)")

    lerobot_py = Path(os.environ.get("CURATE_LEROBOT_PY") or REPO / ".venv-lerobot" / "bin" / "python")
    if not lerobot_py.exists():
        print(f"lerobot: skipped (no environment at {lerobot_py})")
        return
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(work / "hf")}
    env.pop("PYTHONPATH", None)
    p = subprocess.run([str(lerobot_py), "-c", LEROBOT_SCRIPT, str(root), json.dumps(global_idx)],
                       capture_output=True, text=True, env=env, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"lerobot failed:\n{p.stderr[-3000:]}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"lerobot, ds[i] for exactly those {res['frames']} frames: {res['direct']:.3f} s = "
          f"{res['frames'] / res['direct']:,.0f} frames/s -> curate is {res['direct'] / ours:.1f}x faster")
    print(f"lerobot, iterating all {res['total']} frames and keeping those: {res['iterate']:.3f} s = "
          f"{res['frames'] / res['iterate']:,.1f} resampled frames/s -> curate is {res['iterate'] / ours:.1f}x faster "
          f"(target >= 10x)")


if __name__ == "__main__":
    main()
