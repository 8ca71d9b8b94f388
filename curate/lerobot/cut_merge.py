"""Sources combined or carried whole: :func:`link_tree` (``--mode weights``: the dataset linked /
copied unchanged) and :func:`merge_sources` (``curate filter --merge``). Split out of :mod:`.cut`,
which re-exports it."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..paths import walk_inside
from .cut_common import QKEYS, CutError
from .cut_sources import CutSource, VideoKey, link_or_copy


def link_tree(src_root: str, dst_root: Path, allow_link: bool = True, copy_dirs: tuple[str, ...] = ("meta",)) -> dict:
    """``--mode weights`` on a LeRobot v3.0 source: the dataset unchanged — data and video
    files hard-linked (copied where refused), ``meta/`` copied (small, and never shared with
    the source). Returns byte counts, and in ``skipped_outside_root`` the entries (symlinked
    files or folders) that resolve outside the source root: they are left out, never read,
    linked or copied (:func:`curate.paths.walk_inside`; the data and video files the episodes
    need were checked when the source was opened: :func:`source_file`)."""
    out: dict[str, Any] = {"bytes_linked": 0, "bytes_copied": 0, "files_linked": 0, "files_copied": 0}
    files, escapes = walk_inside(src_root, tops=("meta", "data", "videos"))
    for rel, real in files:
        d = dst_root / rel
        if rel.split(os.sep)[0] in copy_dirs:
            d.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(real, d)
            how = "copied_meta"
        else:
            how = link_or_copy(real, d, allow_link)
        size = os.path.getsize(real)
        if how == "linked":
            out["bytes_linked"] += size
            out["files_linked"] += 1
        elif how == "copied":
            out["bytes_copied"] += size
            out["files_copied"] += 1
    out["skipped_outside_root"] = [{"path": rel.replace(os.sep, "/"), "resolves_to": real} for rel, real in escapes]
    return out


def merge_sources(name: str, sources: list[CutSource]) -> tuple[CutSource, np.ndarray]:
    """One source over several (``curate filter --merge``): same fps, same per-frame features
    (names, dtype, shape) and the same video keys (same frame size). Episodes are concatenated
    in the given order; returns (merged source, episode offset of each source)."""
    if not sources:
        raise CutError("nothing to merge")
    a = sources[0]
    probs = []
    for s in sources[1:]:
        if s.fps != a.fps:
            probs.append(f"{s.name} has fps {s.fps}, {a.name} has {a.fps}")
        fa = {k: (v["dtype"], list(v["shape"])) for k, v in a.features.items()}
        fs = {k: (v["dtype"], list(v["shape"])) for k, v in s.features.items()}
        if fa != fs:
            probs.append(f"{s.name} has per-frame features {fs}, {a.name} has {fa}")
        ka = {v.key: list(v.feature.get("shape", [])) for v in a.videos}
        ks = {v.key: list(v.feature.get("shape", [])) for v in s.videos}
        if ka != ks:
            probs.append(f"{s.name} has videos {ks}, {a.name} has {ka}")
    if probs:
        raise CutError("cannot merge into one LeRobot dataset: " + "; ".join(probs))
    offs = np.concatenate([[0], np.cumsum([s.n_episodes for s in sources])]).astype(np.int64)
    videos = []
    for i, vk in enumerate(a.videos):
        files, ep_file, ep_from, stats = [], [], [], {}
        parts = [next(v for v in s.videos if v.key == vk.key) for s in sources]
        for s, v in zip(sources, parts):
            ep_file.append(v.ep_file + len(files))
            files += v.files
            ep_from.append(v.ep_from)
        for st in ("min", "max", "mean", "std") + QKEYS:
            blocks = []
            for s, v in zip(sources, parts):
                if v.ep_stats is not None and st in v.ep_stats:
                    blocks.append(v.ep_stats[st])
                else:  # NaN: computed by decoding for this source's segments
                    blocks.append(np.full((s.n_episodes, 3, 1, 1), np.nan))
            stats[st] = np.concatenate(blocks)
        videos.append(VideoKey(vk.key, vk.feature, files, np.concatenate(ep_file), np.concatenate(ep_from), stats))
    names = None
    t_off = np.zeros(len(sources), np.int64)
    if all(s.task_names is not None for s in sources):
        names = np.concatenate([s.task_names for s in sources])
        t_off = np.concatenate([[0], np.cumsum([len(s.task_names) for s in sources])[:-1]]).astype(np.int64)

    def read_rows(src_ep: np.ndarray, frame: np.ndarray) -> pa.Table:
        which = np.searchsorted(offs, src_ep, side="right") - 1
        tabs = []
        bounds = np.flatnonzero(np.diff(which)) + 1
        for lo, hi in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [len(src_ep)]])):
            i = int(which[lo])
            t = sources[i].read_rows(src_ep[lo:hi] - offs[i], frame[lo:hi])
            if names is None and "task_index" in t.column_names:
                t = t.drop_columns(["task_index"])
            elif "task_index" in t.column_names:
                ti = t.column("task_index").to_numpy() + t_off[i]
                t = t.set_column(t.column_names.index("task_index"), "task_index", pa.array(ti))
            tabs.append(t)
        return pa.concat_tables(tabs, promote_options="permissive") if tabs else pa.table({})

    merged = CutSource(name=name, family="merged:" + ",".join(s.family for s in sources), root=a.root, fps=a.fps,
                       robot_type=a.robot_type if all(s.robot_type == a.robot_type for s in sources) else None,
                       features=a.features, videos=videos,
                       ep_index=np.concatenate([s.ep_index for s in sources]),
                       ep_length=np.concatenate([s.ep_length for s in sources]),
                       ep_task=[t for s in sources for t in s.ep_task], read_rows=read_rows, info=a.info,
                       hf_schema_metadata=a.hf_schema_metadata, task_names=names)
    return merged, offs[:-1]
