"""Listing cost of a LeRobot v3.0 source at catalog scale (metadata only).

    PYTHONPATH=. python benchmarks/catalog_scale.py [--episodes 400000] [--root /tmp/curate_catalog]

Generates (once, cached) ``meta/info.json``, ``meta/tasks.parquet`` (5,000 tasks) and
``meta/episodes/chunk-XXX/file-XXX.parquet`` with the real column set (base columns, two
cameras' ``videos/*`` columns, ``stats/*`` list columns for 4 features x 10 stats, as
lerobot 0.4 writes), 10,000 episodes per episodes file, 100 episodes per video file
(empty placeholder mp4s, since listing checks that the video file exists). Then times
``LeRobotV30Reader.list_episodes`` in a fresh subprocess and reports its wall time and
peak RSS (``ru_maxrss``). Targets: <= 120 s, <= 4 GB.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CAMS = ("observation.images.cam_high_rgb", "observation.images.cam_left_wrist_rgb")
FEATS = {"observation.state": 26, "action": 26, "timestamp": 1, "frame_index": 1}
STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")


def generate(root: str, n: int, per_file: int = 10_000, per_video: int = 100, fps: int = 30) -> None:
    done = os.path.join(root, ".complete")
    if os.path.exists(done):
        with open(done) as f:
            if f.read().strip() == str(n):
                return
    t0 = time.time()
    rng = np.random.default_rng(0)
    os.makedirs(os.path.join(root, "meta"), exist_ok=True)
    feats = {c: {"dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"],
                 "info": {"video.height": 480, "video.width": 640, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                          "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
             for c in CAMS}
    feats.update({k: {"dtype": "float32", "shape": [d], "names": None} for k, d in FEATS.items()})
    for k in ("episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    lengths = rng.integers(150, 1500, n)
    info = {"codebase_version": "v3.0", "robot_type": "agilex", "total_episodes": n, "total_frames": int(lengths.sum()),
            "total_tasks": 5000, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": fps, "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": feats}
    with open(os.path.join(root, "meta", "info.json"), "w") as f:
        json.dump(info, f, indent=4)
    tasks = [f"task number {i}: pick the object and place it in the bin" for i in range(5000)]
    pq.write_table(pa.table({"task_index": pa.array(range(5000), pa.int64()),
                             "__index_level_0__": pa.array(tasks, pa.large_string())}),
                   os.path.join(root, "meta", "tasks.parquet"))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # video files: per_video episodes per file, 1000 files per chunk folder
    vfile = np.arange(n) // per_video
    vchunk, vfi = vfile // 1000, vfile % 1000
    first = np.arange(n) - (np.arange(n) % per_video)
    cum = np.cumsum(lengths)
    vfrom = (starts - starts[first]) / fps
    vto = vfrom + lengths / fps
    for cam in CAMS:
        for c, fi in sorted(set(zip(vchunk.tolist(), vfi.tolist()))):
            p = os.path.join(root, "videos", cam, f"chunk-{c:03d}", f"file-{fi:03d}.mp4")
            os.makedirs(os.path.dirname(p), exist_ok=True)
            open(p, "wb").close()
    del cum
    for k, a in enumerate(range(0, n, per_file)):
        b = min(n, a + per_file)
        m = b - a
        cols = {"episode_index": pa.array(np.arange(a, b), pa.int64()),
                "tasks": pa.array([[tasks[i % 5000]] for i in range(a, b)], pa.list_(pa.string())),
                "length": pa.array(lengths[a:b], pa.int64()),
                "data/chunk_index": pa.array(np.zeros(m, np.int64)), "data/file_index": pa.array(np.arange(a, b) // 2000),
                "dataset_from_index": pa.array(starts[a:b]), "dataset_to_index": pa.array(starts[a:b] + lengths[a:b])}
        for cam in CAMS:
            cols[f"videos/{cam}/chunk_index"] = pa.array(vchunk[a:b])
            cols[f"videos/{cam}/file_index"] = pa.array(vfi[a:b])
            cols[f"videos/{cam}/from_timestamp"] = pa.array(vfrom[a:b])
            cols[f"videos/{cam}/to_timestamp"] = pa.array(vto[a:b])
        for feat, d in FEATS.items():
            for st in STATS:
                vals = rng.standard_normal((m, d)).astype(np.float64)
                cols[f"stats/{feat}/{st}"] = pa.FixedSizeListArray.from_arrays(pa.array(vals.ravel()), d).cast(
                    pa.list_(pa.float64()))
        cols["meta/episodes/chunk_index"] = pa.array(np.full(m, k // 1000))
        cols["meta/episodes/file_index"] = pa.array(np.full(m, k % 1000))
        p = os.path.join(root, "meta", "episodes", f"chunk-{k // 1000:03d}", f"file-{k % 1000:03d}.parquet")
        os.makedirs(os.path.dirname(p), exist_ok=True)
        pq.write_table(pa.table(cols), p)
    with open(done, "w") as f:
        f.write(str(n))
    print(f"  generated {n} episodes of v3.0 metadata in {time.time() - t0:.1f}s under {root}", flush=True)


def child(root: str) -> None:
    from curate.sources import EpisodeRef, SourceConfig, get_reader

    t = time.perf_counter()
    r = get_reader(SourceConfig(name="scale", format="lerobot", path=root))
    n_ok = n_err = 0
    for item in r.list_episodes():
        if isinstance(item, EpisodeRef):
            n_ok += 1
        else:
            n_err += 1
    dt = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"LIST_RESULT episodes={n_ok} errors={n_err} seconds={dt:.1f} peak_rss_mb={peak:.0f} "
          f"rate={n_ok / dt:.0f}/s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=400_000)
    ap.add_argument("--root", default="/tmp/curate_catalog")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    root = f"{a.root}_{a.episodes}"
    if a.child:
        child(root)
        return
    generate(root, a.episodes)
    r = subprocess.run([sys.executable, __file__, "--child", "--episodes", str(a.episodes), "--root", a.root],
                       check=True, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    line = [x for x in r.stdout.splitlines() if x.startswith("LIST_RESULT")][0]
    print(f"list_episodes over {a.episodes} v3.0 episodes (materialised EpisodeRefs, consumed one by one): {line}")
    print("targets: <= 120 s and <= 4096 MB peak RSS")


if __name__ == "__main__":
    main()
