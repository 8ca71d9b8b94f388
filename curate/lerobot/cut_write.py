"""Writing a cut (:func:`write_cut`): the LeRobot v3.0 dataset of the kept segments — data rows,
video entries pointing into the source files, ``meta/`` and the sidecars — and its
:class:`CutResult`; ``meta/`` through :mod:`.meta_writer` (shared with the encoding writer). Split out
of :mod:`.cut`, which re-exports it."""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .cut_common import (DATA_PATH, DEFAULT_COLUMNS, DEFAULT_FEATURES, EPISODE_QUANTILE_BUDGET, NUMERIC, QKEYS,
                         QUANTILE_ROWS, VIDEO_PATH, CutError, expand_segments)
from .cut_sources import CutSource
from .cut_stats import _closed_form_stats, _decode_video_stats, _global_quantiles, _segment_stats
from .layout import ARROW as _ARROW, arrow_type, chunk_file as _chunk_file, hf_feature as _hf_feature, is_list_type, row_matrix  # noqa: F401
from .meta_writer import (_list_array, hf_metadata, link_or_copy, write_episodes, write_info,  # noqa: F401
                          write_stats, write_tasks)
from .sidecars import write_sidecars  # stamped with the finished dataset's identity
from .stats import aggregate
from .stats import stats_json as strict_stats_json  # noqa: F401

log = logging.getLogger(__name__)


def _arrow_type(ft: dict) -> pa.DataType:
    """A cut keeps an unknown dtype's column as it is: float32 only as the type it tries to cast to."""
    return arrow_type(ft, fallback=pa.float32())


@dataclass
class CutResult:
    root: str
    episodes: int
    frames: int
    tasks: int
    data_files: int
    video_files: dict
    bytes_linked: int = 0
    bytes_copied: int = 0
    bytes_reencoded: int = 0
    files_linked: int = 0
    files_copied: int = 0
    phases: dict = field(default_factory=dict)  # seconds per step


def _one_per_row(c: pa.ChunkedArray) -> bool:
    """Every row of a list column holds exactly one element (and none is null)."""
    if pa.types.is_fixed_size_list(c.type):
        return c.type.list_size == 1 and c.null_count == 0
    return c.null_count == 0 and all(pc.all(pc.equal(pc.list_value_length(ch), 1)).as_py() in (True, None)
                                     for ch in c.chunks)


def write_cut(root: str | os.PathLike, src: CutSource, seg_ep: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray,
              **kw) -> "CutResult":
    """See :func:`_write_cut`. Runs the parquet writes on a second thread and always waits for
    it — also when something fails — so the caller's atomic clean-up never races a writer."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(1)
    try:
        return _write_cut(root, src, seg_ep, seg_a, seg_b, _pool=pool, **kw)
    finally:
        pool.shutdown(wait=True)


def _write_cut(root: str | os.PathLike, src: CutSource, seg_ep: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray,
              *, _pool, row_weight: np.ndarray | None = None, row_progress: np.ndarray | None = None,
              chunks_size: int = 1000, data_files_size_in_mb: float = 100, video_files_size_in_mb: float = 200,
              allow_link: bool = True, provenance: dict | None = None, lineage: dict | None = None,
              progress_meta: dict | None = None, rabc_progress: np.ndarray | None = None) -> CutResult:
    """Write the LeRobot v3.0 dataset of segments ``[seg_a, seg_b)`` of source episodes
    ``seg_ep`` (positions into ``src``'s episode arrays) under ``root`` (must not exist;
    the caller makes the whole output atomic). ``row_weight`` / ``row_progress``: per
    output row (segment order), written as ``sample_weights.parquet`` /
    ``wvm_progress.parquet`` (+ ``sarm_progress.parquet``, the name lerobot looks for)."""
    import time

    tick = [time.perf_counter(), time.process_time()]
    phases: dict[str, float] = {}

    def lap(name: str) -> None:  # wall and CPU seconds per step
        now, cpu = time.perf_counter(), time.process_time()
        phases[name] = round(phases.get(name, 0.0) + now - tick[0], 3)
        phases[name + "_cpu"] = round(phases.get(name + "_cpu", 0.0) + cpu - tick[1], 3)
        tick[0], tick[1] = now, cpu

    root = Path(root)
    seg_ep = np.asarray(seg_ep, np.int64)
    seg_a = np.asarray(seg_a, np.int64)
    seg_b = np.asarray(seg_b, np.int64)
    S = len(seg_ep)
    if S == 0:
        raise CutError(f"{src.name}: nothing kept — no episode to write")
    lengths = seg_b - seg_a
    if (lengths <= 0).any() or (seg_b > src.ep_length[seg_ep]).any() or (seg_a < 0).any():
        raise CutError(f"{src.name}: segment outside its episode")
    fps = src.fps
    M = int(lengths.sum())
    ep_from = np.zeros(S, np.int64)
    ep_from[1:] = np.cumsum(lengths)[:-1]
    src_frame_pos, row_seg, row_off = expand_segments(seg_a, lengths)  # source frame number per row
    src_ep_row = seg_ep[row_seg]

    # ---- data rows
    data = src.read_rows(src_ep_row, src_frame_pos) if src.features else pa.table({})
    if data.num_rows not in (0, M) or (src.features and data.num_rows != M):
        raise CutError(f"{src.name}: read {data.num_rows} data rows, expected {M}")
    # ---- tasks: per frame where the source has task_index (LeRobot), else the episode's task;
    # compacted to the tasks used, numbered in order of first use
    if src.task_names is not None and "task_index" in data.column_names:
        sti = data.column("task_index").to_numpy().astype(np.int64)
        if sti.min(initial=0) < 0 or sti.max(initial=-1) >= len(src.task_names) or \
                any(x is None for x in src.task_names[np.unique(sti)]):
            raise CutError(f"{src.name}: data rows carry task_index values missing from the tasks table")
        # small integers: first use and compaction without sorting the 10M-row column
        K = len(src.task_names)
        firsts = np.full(K, M, np.int64)
        firsts[sti[::-1]] = np.arange(M - 1, -1, -1)  # the last write per index is its first row
        u = np.flatnonzero(firsts < M)
        first = firsts[u]
        lookup = np.full(K, -1, np.int64)
        lookup[u] = np.arange(len(u))
        inv = lookup[sti]
        names = src.task_names[u].astype(str)
    else:
        sti = np.asarray(src.ep_task, dtype=object)[seg_ep].astype(str)
        u, first, inv_seg = np.unique(sti, return_index=True, return_inverse=True)
        names = u.astype(str)
        first = ep_from[first]
        inv = inv_seg[row_seg]
    # equal strings under different source indices collapse into one output task
    uniq_names, name_of = np.unique(names, return_inverse=True)
    name_first = np.full(len(uniq_names), M, np.int64)
    np.minimum.at(name_first, name_of, first)
    rank = np.empty(len(uniq_names), np.int64)
    rank[np.argsort(name_first, kind="stable")] = np.arange(len(uniq_names))
    tasks = [str(x) for x in uniq_names[np.argsort(rank)]]
    row_task = rank[name_of][inv].astype(np.int64)
    T = len(tasks)
    code = row_seg * T + row_task
    change = np.empty(M, bool)
    change[0] = True
    np.not_equal(code[1:], code[:-1], out=change[1:])
    pair = np.unique(code[change])  # distinct (episode, task), episode-major (sorting runs, not rows)
    pair_seg, pair_task = pair // T, pair % T
    ep_tasks = pa.ListArray.from_arrays(
        pa.array(np.searchsorted(pair_seg, np.arange(S + 1)).astype(np.int32)),
        pa.array(np.array(tasks, dtype=object)[pair_task].tolist() if T else [], pa.string()))
    if "task_index" in data.column_names:
        data = data.drop_columns(["task_index"])
    frame_index = row_off
    default = {"timestamp": pa.array((frame_index / fps).astype(np.float32)),
               "frame_index": pa.array(frame_index), "episode_index": pa.array(row_seg),
               "index": pa.array(np.arange(M, dtype=np.int64)), "task_index": pa.array(row_task)}
    feats = dict(src.features)
    cols, fields = [], []
    for k, ft in feats.items():
        c = data.column(k)
        want = _arrow_type(ft)
        same = c.type == want or (pa.types.is_fixed_size_list(c.type) and pa.types.is_fixed_size_list(want)
                                   and c.type.list_size == want.list_size and c.type.value_type == want.value_type)
        if not same and is_list_type(c.type) and not is_list_type(want) and _one_per_row(c):
            # a shape-[1] feature stored as 1-element lists (a v2.1 writer's choice): lerobot 0.4.4 reads a
            # shape-[1] feature as a scalar column and cannot cast lists, so the cut writes scalars
            c = pa.chunked_array([ch.flatten() for ch in c.chunks], c.type.value_type)
            same = c.type == want
        if not same:
            try:
                c = c.cast(want)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                # the source's own column is copied as it is (lerobot reads what the source wrote);
                # say so, since info.json then declares a type the column does not have
                log.warning("cut: column %r kept as %s (not castable to %s: %s)", k, c.type, want, exc)
        cols.append(c)
        fields.append(pa.field(k, c.type))
    for k in DEFAULT_COLUMNS:
        cols.append(default[k])
        fields.append(pa.field(k, default[k].type))
    all_feats = {**feats, **DEFAULT_FEATURES}
    hf = src.hf_schema_metadata if src.hf_schema_metadata is not None else hf_metadata(all_feats)
    schema = pa.schema(fields, metadata={b"huggingface": hf})
    table = pa.Table.from_arrays(cols, schema=schema)
    lap("read_rows")

    # data files: roll over at data_files_size_in_mb, only on episode boundaries
    row_bytes = max(table.nbytes / max(M, 1), 1.0)
    limit = data_files_size_in_mb * 1024 * 1024
    seg_file = (ep_from * row_bytes // limit).astype(np.int64)
    seg_file = np.unique(seg_file, return_inverse=True)[1].astype(np.int64)  # 0..F-1 without gaps
    n_data_files = int(seg_file.max()) + 1
    file_first_seg = np.searchsorted(seg_file, np.arange(n_data_files + 1))
    def write_data_files() -> None:
        for f in range(n_data_files):
            r0 = int(ep_from[file_first_seg[f]])
            r1 = M if f == n_data_files - 1 else int(ep_from[file_first_seg[f + 1]])
            c, fi = _chunk_file(f, chunks_size)
            p = root / DATA_PATH.format(chunk_index=c, file_index=fi)
            p.parent.mkdir(parents=True, exist_ok=True)
            part = table.slice(r0, r1 - r0)
            # row groups of ~100k rows (lerobot writes one per episode: 400k tiny groups at this scale)
            pq.write_table(part, p, compression="snappy", row_group_size=max(1, min(part.num_rows, 131072)),
                           use_dictionary=["episode_index", "task_index"])

    # parquet writing releases the GIL: the data files (and later the sidecars) are written on a
    # second thread while the stats and metadata are computed here (2 cores: ~30% less wall time)
    pool = _pool
    pending = [pool.submit(write_data_files)]

    lap("write_data")
    # ---- videos: link each referenced source file once (renumbered per key)
    res = CutResult(str(root), S, M, len(tasks), n_data_files, {}, phases=phases)
    ep_cols: dict[str, Any] = {
        "episode_index": pa.array(np.arange(S, dtype=np.int64)),
        "tasks": ep_tasks,
        "length": pa.array(lengths),
        "data/chunk_index": pa.array(seg_file // chunks_size),
        "data/file_index": pa.array(seg_file % chunks_size),
        "dataset_from_index": pa.array(ep_from),
        "dataset_to_index": pa.array(ep_from + lengths),
    }
    stats_per: dict[str, dict[str, np.ndarray]] = {}
    features_json: dict[str, dict] = {}
    for vk in src.videos:
        src_file = vk.ep_file[seg_ep]
        used, out_id = np.unique(src_file, return_inverse=True)
        # number output files in order of first use
        first_use = np.full(len(used), S, np.int64)
        np.minimum.at(first_use, out_id, np.arange(S))
        rank = np.empty(len(used), np.int64)
        rank[np.argsort(first_use, kind="stable")] = np.arange(len(used))
        out_file = rank[out_id]
        for u, r in zip(used, rank):
            c, fi = _chunk_file(int(r), chunks_size)
            dst = root / VIDEO_PATH.format(video_key=vk.key, chunk_index=c, file_index=fi)
            s = vk.files[int(u)]
            if not os.path.isfile(s):
                raise CutError(f"{src.name}: video {s} does not exist")
            how = link_or_copy(s, dst, allow_link)
            size = os.path.getsize(s)
            if how == "linked":
                res.bytes_linked += size
                res.files_linked += 1
            else:
                res.bytes_copied += size
                res.files_copied += 1
        res.video_files[vk.key] = len(used)
        frm = vk.ep_from[seg_ep] + seg_a / fps
        to = vk.ep_from[seg_ep] + seg_b / fps
        ep_cols[f"videos/{vk.key}/chunk_index"] = pa.array(out_file // chunks_size)
        ep_cols[f"videos/{vk.key}/file_index"] = pa.array(out_file % chunks_size)
        ep_cols[f"videos/{vk.key}/from_timestamp"] = pa.array(frm)
        ep_cols[f"videos/{vk.key}/to_timestamp"] = pa.array(to)
        if vk.ep_stats is not None and all(k in vk.ep_stats for k in ("min", "max", "mean", "std")):
            st = {k: v[seg_ep] for k, v in vk.ep_stats.items()}
            todo = np.isnan(st["mean"].reshape(S, -1)).any(1)  # merged sources: some carry none
        else:
            st = {k: np.full((S, 3, 1, 1), np.nan) for k in ("min", "max", "mean", "std") + QKEYS}
            todo = np.ones(S, bool)
        if todo.any():
            for k in ("min", "max", "mean", "std") + QKEYS:
                st.setdefault(k, np.full((S, 3, 1, 1), np.nan))
            for u in np.unique(src_file[todo]):
                sel = np.flatnonzero(todo & (src_file == u))
                d = _decode_video_stats(vk.files[int(u)], frm[sel], lengths[sel], fps)
                for k in d:
                    st[k][sel] = d[k]
            st = {k: v for k, v in st.items() if not np.isnan(v).any()}
        st["count"] = lengths[:, None].astype(np.int64)
        stats_per[vk.key] = st
        ft = json.loads(json.dumps(vk.feature))
        ft.setdefault("info", {})["video.fps"] = fps
        features_json[vk.key] = ft

    lap("videos")
    # ---- per-episode stats of the data features
    numeric = [k for k, ft in feats.items() if ft["dtype"] in NUMERIC]
    dims = sum(int(np.prod(feats[k]["shape"])) for k in numeric)
    ep_quantiles = int(np.minimum(lengths, QUANTILE_ROWS).sum()) * dims <= EPISODE_QUANTILE_BUDGET
    global_q: dict[str, dict] = {}
    for k in numeric:
        ft = feats[k]
        x = row_matrix(table.column(k))  # [M, prod(shape)]
        if x.dtype == np.bool_:
            x = x.astype(np.float64)
        stats_per[k] = _segment_stats(x, ep_from, lengths, row_seg, quantiles=ep_quantiles)
        global_q[k] = _global_quantiles(x)
        if ft["dtype"].startswith(("int", "uint")):
            stats_per[k]["min"] = stats_per[k]["min"].astype(np.int64)
            stats_per[k]["max"] = stats_per[k]["max"].astype(np.int64)
    stats_per["timestamp"] = _closed_form_stats(lengths, np.zeros(S), 1.0 / fps)
    stats_per["frame_index"] = _closed_form_stats(lengths, np.zeros(S), 1.0)
    stats_per["episode_index"] = _closed_form_stats(np.ones(S, np.int64), np.arange(S, dtype=np.float64), 0.0)
    stats_per["episode_index"]["std"][:] = 0
    stats_per["episode_index"]["count"] = lengths[:, None].astype(np.int64)
    stats_per["index"] = _closed_form_stats(lengths, ep_from.astype(np.float64), 1.0)
    stats_per["task_index"] = _segment_stats(row_task[:, None], ep_from, lengths, row_seg,
                                             quantiles=ep_quantiles)
    global_q["task_index"] = _global_quantiles(row_task[:, None])
    for k in ("frame_index", "episode_index", "index", "task_index"):
        for s in ("min", "max"):
            stats_per[k][s] = np.round(stats_per[k][s]).astype(np.int64)
    lap("episode_stats")
    order_keys = [v.key for v in src.videos] + [k for k in all_feats if k in stats_per]
    write_episodes(root, ep_cols, {k: stats_per[k] for k in order_keys})
    write_tasks(root, tasks)

    # ---- stats.json
    stats_json = {}
    for k in order_keys:
        agg = aggregate(stats_per[k])
        if k in global_q:  # quantiles of the kept frames themselves (not averaged over episodes)
            agg.update(global_q[k])
        if k in feats and feats[k]["dtype"].startswith(("int", "uint")) or k in DEFAULT_COLUMNS[1:]:
            agg["min"], agg["max"] = agg["min"].astype(np.int64), agg["max"].astype(np.int64)
        shape = list(feats[k]["shape"]) if k in feats and len(feats[k]["shape"]) > 1 else None
        # a feature above 1-D: its stats in its own shape (as lerobot computes them; count stays [1])
        stats_json[k] = {s: (np.asarray(v).reshape(shape) if shape and s != "count" else np.asarray(v)).tolist()
                         for s, v in agg.items()}
    write_stats(root, stats_json)

    # ---- info.json
    features_json.update({k: {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v.get("names")}
                          for k, v in all_feats.items()})
    src_feats = (src.info or {}).get("features", {})
    for k in all_feats:  # keep the source's own description of its features (names etc.)
        if k in src_feats and src_feats[k].get("dtype") == all_feats[k]["dtype"]:
            features_json[k] = {kk: vv for kk, vv in src_feats[k].items()}
    order = [v.key for v in src.videos] + list(feats) + list(DEFAULT_COLUMNS)
    write_info(root, robot_type=src.robot_type, total_episodes=S, total_frames=M, total_tasks=len(tasks),
               chunks_size=chunks_size, data_files_size_in_mb=data_files_size_in_mb,
               video_files_size_in_mb=video_files_size_in_mb, fps=fps,
               features={k: features_json[k] for k in order})

    lap("meta")
    for fut in pending:
        fut.result()
    lap("data_wait")
    # ---- sidecars keyed by the output's global index, stamped with the finished dataset's identity
    write_sidecars(root, np.arange(M, dtype=np.int64), row_seg, frame_index, row_progress, row_weight, provenance,
                   lineage=lineage, progress_meta=progress_meta, rabc_progress=rabc_progress)
    lap("sidecars")
    return res
