"""Suboptimal-Value-Bench ground truth (paper Appendix B, "Per-frame label to ground-truth value").

Piecewise-linear through (0, 0), (m, v_m), (n, v_n), (T-1, 1) with x = n - m:

* hesitation: v_m = v_n = m / (T - 1 - x)              (a plateau on [m, n])
* retry:      v_m = m / (T - 2x),  v_n = max(0, (m - x) / (T - 2x))   (falls on [m, n])
* expert:     v_t = t / (T - 1)

m, n are inclusive frame indices with 0 < m < n < T - 1.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

TYPES = ("expert", "hesitation", "retry")


def control_points(type: str, m: int | None, n: int | None, T: int) -> list[tuple[float, float]]:
    """The control points (frame, value) of the ground-truth curve."""
    T = int(T)
    if T < 2:
        raise ValueError(f"T must be >= 2, got {T}")
    if type == "expert":
        return [(0.0, 0.0), (float(T - 1), 1.0)]
    if type not in ("hesitation", "retry"):
        raise ValueError(f"no ground truth for trajectory type {type!r} (expected one of {TYPES})")
    if m is None or n is None:
        raise ValueError(f"{type} needs m and n, got m={m}, n={n}")
    m, n = int(m), int(n)
    if not (0 < m < n < T - 1):
        raise ValueError(f"need 0 < m < n < T-1, got m={m}, n={n}, T={T}")
    x = n - m
    if type == "hesitation":
        vm = vn = m / (T - 1 - x)
    else:
        if T - 2 * x <= 0:
            raise ValueError(f"retry segment too long for the trajectory: T - 2x = {T - 2 * x} <= 0 (m={m}, n={n}, T={T})")
        vm = m / (T - 2 * x)
        vn = max(0.0, (m - x) / (T - 2 * x))
    return [(0.0, 0.0), (float(m), vm), (float(n), vn), (float(T - 1), 1.0)]


def gt_curve(type: str, m: int | None, n: int | None, T: int) -> np.ndarray:
    """Per-frame ground-truth value v_t for t = 0..T-1 (float64, clipped to [0, 1])."""
    pts = control_points(type, m, n, T)
    xs = np.array([p[0] for p in pts])
    ys = np.array([p[1] for p in pts])
    return np.clip(np.interp(np.arange(int(T), dtype=np.float64), xs, ys), 0.0, 1.0)


def load_annotations(path: str | Path) -> tuple[list[dict], bool]:
    """The benchmark annotations (``annotations.parquet`` or ``*.annotations.jsonl``: episode_index,
    type, m, n, T[, dataset, ...]) -> (rows, has_dataset). Rows get a 'dataset' label (from the
    file name when they carry none). Used by ``curate bench`` and ``curate report``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"annotations not found: {path}")
    if path.suffix == ".jsonl":
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        default = path.name[: -len(".annotations.jsonl")] if path.name.endswith(".annotations.jsonl") else path.stem
    else:
        import pyarrow.parquet as pq

        rows = pq.read_table(path).to_pylist()
        default = path.parent.name if path.name == "annotations.parquet" else path.stem
    if not rows:
        raise ValueError(f"{path}: no annotations")
    need = {"episode_index", "type", "m", "n", "T"}
    for i, r in enumerate(rows):
        miss = need - set(r)
        if miss:
            raise ValueError(f"{path}: row {i} lacks {sorted(miss)}")
    has_ds = all(r.get("dataset") not in (None, "") for r in rows)
    out = []
    for r in rows:
        r = dict(r)
        r["dataset"] = str(r["dataset"]) if has_ds else default
        r["episode_index"] = int(r["episode_index"])
        r["T"] = int(r["T"])
        r["m"] = None if r["m"] is None or (isinstance(r["m"], float) and math.isnan(r["m"])) else int(r["m"])
        r["n"] = None if r["n"] is None or (isinstance(r["n"], float) and math.isnan(r["n"])) else int(r["n"])
        out.append(r)
    keys = [(r["dataset"], r["episode_index"]) for r in out]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})[:5]
        raise ValueError(f"{path}: duplicate annotations for {dup}")
    return out, has_ds
