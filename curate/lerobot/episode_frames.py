"""Minimal local reader of a LeRobot v3.0 dataset's episode frames (for the bench baselines).

The general readers live in curate/sources; this only walks meta/episodes and decodes each
video file once with PyAV, slicing it into episodes by from/to timestamps.
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow.parquet as pq

from ._video import decode_frames


def episodes_table(root: str | Path) -> list[dict]:
    root = Path(root)
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no meta/episodes/chunk-*/file-*.parquet (not a LeRobot v3.0 dataset?)")
    rows = []
    for f in files:
        cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
        rows += pq.read_table(f, columns=cols).to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


def video_keys(root: str | Path) -> list[str]:
    info = json.loads((Path(root) / "meta" / "info.json").read_text())
    return [k for k, v in info["features"].items() if v.get("dtype") == "video"]


def iter_episode_frames(root: str | Path, video_key: str | None = None,
                        episodes: set[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (episode_index, uint8 frames [N,H,W,3]) for the episodes (all if None)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    keys = video_keys(root)
    if not keys:
        raise ValueError(f"{root}: dataset has no video features")
    key = video_key or keys[0]
    if key not in keys:
        raise ValueError(f"{root}: no video feature {key!r} (has {keys})")
    fps = info["fps"]
    by_file = defaultdict(list)
    for r in episodes_table(root):
        if episodes is not None and r["episode_index"] not in episodes:
            continue
        by_file[(r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"])].append(r)
    for (c, f), rows in sorted(by_file.items()):
        path = root / info["video_path"].format(video_key=key, chunk_index=c, file_index=f)
        lo = min(r[f"videos/{key}/from_timestamp"] for r in rows)
        hi = max(r[f"videos/{key}/to_timestamp"] for r in rows)
        allf = decode_frames(path, lo, hi, fps)
        for r in rows:
            a = int(round((r[f"videos/{key}/from_timestamp"] - lo) * fps))
            yield r["episode_index"], allf[a:a + r["length"]]
