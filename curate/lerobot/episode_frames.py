"""Decoded episode frames of a LeRobot v3.0 dataset (for the bench's frame-based baselines).

The general readers live in ``curate/sources``; this walks ``meta/episodes`` (parsed by
:func:`.meta.episodes_table_v30`) and decodes each video file once with PyAV, slicing it
into episodes by their from/to timestamps.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Iterator

import numpy as np

from curate.paths import safe_join

from . import meta
from ._video import decode_frames


def episodes_table(root: str | Path) -> list[dict]:
    """The episode rows (no ``stats/*``) sorted by ``episode_index``."""
    return meta.episodes_table_v30(root).to_pylist()


def video_keys(root: str | Path) -> list[str]:
    return meta.video_keys(meta.read_info(root))


def iter_episode_frames(root: str | Path, video_key: str | None = None,
                        episodes: set[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (episode_index, uint8 frames [N,H,W,3]) for the episodes (all if None)."""
    root = Path(root)
    info = meta.read_info(root)
    keys = meta.video_keys(info)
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
        path = safe_join(root, meta.format_path(info, "video_path", video_key=key, chunk_index=c, file_index=f))
        lo = min(r[f"videos/{key}/from_timestamp"] for r in rows)
        hi = max(r[f"videos/{key}/to_timestamp"] for r in rows)
        allf = decode_frames(path, lo, hi, fps)
        for r in rows:
            a = int(round((r[f"videos/{key}/from_timestamp"] - lo) * fps))
            yield r["episode_index"], allf[a:a + r["length"]]
