"""The quality tables of ``curate score``: their column contracts (``schemas/quality.schema.json``),
the per-episode rows (:func:`episode_tables`: values and Δ interpolated to every source frame,
episode quality, segments in source frames) and the LeRobot global frame index they carry."""
from __future__ import annotations

import os

import numpy as np

from ..lerobot import meta
from ..value.advantage import chunk_delta
from ..value.quality import detect_segments, episode_quality

TABLES = ("values", "chunks", "episodes", "segments")

# column name -> pyarrow type alias (the on-disk contract; schemas/quality.schema.json)
VALUES_COLUMNS = {"dataset": "string", "episode_key": "string", "episode_index": "int64", "frame_index": "int64",
                  "source_index": "int64", "timestamp": "float64", "value": "float32", "value_std": "float32"}
CHUNKS_COLUMNS = {"dataset": "string", "episode_key": "string", "episode_index": "int64", "frame_index": "int64",
                  "source_index": "int64", "chunk": "int64", "delta": "float32"}
EPISODES_COLUMNS = {
    "dataset": "string", "episode_key": "string", "episode_index": "int64", "n_frames": "int64",
    "n_source_frames": "int64", "fps": "float64", "source_fps": "float64", "n_windows": "int64",
    "final_value": "float64", "max_value": "float64", "mean_value": "float64", "monotonicity": "float64",
    "non_progress_fraction": "float64", "n_hesitations": "int64", "hesitation_frames": "int64",
    "n_regressions": "int64", "regression_frames": "int64", "regression_source_frames": "int64",
    "quality": "float64", "success_estimate": "bool", "mean_value_std": "float64"}
SEGMENTS_COLUMNS = {"dataset": "string", "episode_key": "string", "episode_index": "int64", "type": "string",
                    "start": "int64", "end": "int64", "confidence": "float64", "start_frame": "int64",
                    "end_frame": "int64"}
COLUMNS = {"values": VALUES_COLUMNS, "chunks": CHUNKS_COLUMNS, "episodes": EPISODES_COLUMNS,
           "segments": SEGMENTS_COLUMNS}

# ----------------------------------------------------------------------------- pure helpers
def to_source_frames(values: np.ndarray, timestamps: np.ndarray, n_source_frames: int, source_fps: float,
                     t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation (by timestamp) of per-frame values at the scoring fps to every
    source frame i (timestamp ``t0 + i/source_fps``); constant beyond the first/last scored
    frame. → (source timestamps [n], values [n])."""
    ts = t0 + np.arange(int(n_source_frames), dtype=np.float64) / float(source_fps)
    tt = np.asarray(timestamps, np.float64)
    v = np.asarray(values, np.float64)
    if len(tt) != len(v) or len(v) == 0:
        raise ValueError(f"{len(v)} values for {len(tt)} timestamps")
    order = np.argsort(tt, kind="stable")
    return ts, np.interp(ts, tt[order], v[order])


def segment_to_source(start: int, end: int, source_index: np.ndarray, n_source_frames: int) -> tuple[int, int]:
    """A segment [start, end] of scoring-fps frames → inclusive source frames: from the source
    frame of ``start`` to the last source frame before the frame after ``end``."""
    si = np.asarray(source_index, np.int64)
    s = int(si[start])
    e = int(si[end + 1]) - 1 if end + 1 < len(si) else int(n_source_frames) - 1
    return s, max(s, min(e, int(n_source_frames) - 1))


def lerobot_from_index(root: str | os.PathLike, fmt: str) -> dict[int, int]:
    """episode_index → global index of its first frame in a LeRobot dataset (v3.0:
    ``dataset_from_index``, else the cumulative ``length`` in episode order)."""
    info = meta.read_info(root)
    lengths: dict[int, int] = {}
    explicit: dict[int, int] = {}
    if meta.codebase_version(info).startswith("v3"):
        for _, t in meta.read_episodes_v30(root, info, extra_columns=False):
            d = t.to_pydict()
            for j, ei in enumerate(d["episode_index"]):
                lengths[int(ei)] = int(d["length"][j])
                if "dataset_from_index" in d and d["dataset_from_index"][j] is not None:
                    explicit[int(ei)] = int(d["dataset_from_index"][j])
    else:
        for _, row in meta.read_episodes_v21(root):
            if isinstance(row, dict):
                lengths[int(row["episode_index"])] = int(row["length"])
    out, acc = {}, 0
    for ei in sorted(lengths):
        out[ei] = explicit.get(ei, acc)
        acc += lengths[ei]
    return out


def _table(columns: dict[str, str], rows: dict[str, list] | list[dict]):
    import pyarrow as pa

    if isinstance(rows, list):
        rows = {c: [r.get(c) for r in rows] for c in columns}
    return pa.table({c: pa.array(rows[c], type=pa.type_for_alias(t)) for c, t in columns.items()})


def _schema(columns: dict[str, str]):
    import pyarrow as pa

    return pa.schema([(c, pa.type_for_alias(t)) for c, t in columns.items()])


def episode_tables(e: dict, store: dict, res, cfg: dict) -> dict:
    """The four tables' rows of one scored episode (pyarrow tables)."""
    v, sd = np.asarray(res.values, np.float64), np.asarray(res.std, np.float64)
    T = len(v)
    ts_t = np.asarray(store.get("timestamp") or np.arange(T) / float(e["fps"]), np.float64)
    src_idx = np.asarray(store.get("source_index") or np.round(np.arange(T) * e["source_fps"] / e["fps"]), np.int64)
    n_src = int(e["n_source_frames"] or (int(src_idx[-1]) + 1))
    ts_s, vs = to_source_frames(v, ts_t, n_src, float(e["source_fps"]))
    _, ss = to_source_frames(sd, ts_t, n_src, float(e["source_fps"]))
    fi = np.arange(n_src, dtype=np.int64)
    base = e.get("from_index")
    idx = (fi + int(base)).tolist() if base is not None else [None] * n_src
    common = {"dataset": [e["dataset"]] * n_src, "episode_key": [e["episode_key"]] * n_src,
              "episode_index": [e["episode_index"]] * n_src, "frame_index": fi, "source_index": idx}
    values = _table(VALUES_COLUMNS, {**common, "timestamp": ts_s, "value": vs.astype(np.float32),
                                     "value_std": ss.astype(np.float32)})
    H = int(e["action_chunk"])
    chunks = _table(CHUNKS_COLUMNS, {**common, "chunk": [H] * n_src,
                                     "delta": chunk_delta(vs.astype(np.float32), H).astype(np.float32)})
    seg_kw = cfg["segments"]
    segs = detect_segments(v, **seg_kw)
    q = episode_quality(v, segs, success_value=float(cfg["success_value"]))
    seg_rows, reg_src = [], 0
    for g in segs:
        s, en = segment_to_source(g.start, g.end, src_idx, n_src)
        if g.type == "retry":
            reg_src += en - s + 1
        seg_rows.append({"dataset": e["dataset"], "episode_key": e["episode_key"], "episode_index": e["episode_index"],
                         "type": g.type, "start": s, "end": en, "confidence": g.confidence,
                         "start_frame": g.start, "end_frame": g.end})
    ep_row = {"dataset": e["dataset"], "episode_key": e["episode_key"], "episode_index": e["episode_index"],
              "n_source_frames": n_src, "fps": float(e["fps"]), "source_fps": float(e["source_fps"]),
              "n_windows": int(res.n_windows), "mean_value": float(v.mean()),
              "regression_source_frames": int(reg_src), "mean_value_std": float(sd.mean()), **q}
    return {"values": values, "chunks": chunks, "episodes": _table(EPISODES_COLUMNS, [ep_row]),
            "segments": _table(SEGMENTS_COLUMNS, seg_rows)}
