"""Suboptimal-Value-Bench metrics (paper §4), pure functions.

* Hesitation-RMSE: sqrt(mean((v_hat_t - v_t)^2)) over the annotated frames t in [m, n].
* Retry-VOC: Spearman rank correlation (average ranks for ties) between predictions and
  ground truth over t in [m, n] (the falling window): +1 tracks the drop, -1 is inverted.
* Expert-VOC: Spearman rank correlation between predictions and frame order on an expert
  trajectory.
* Paired comparison of two methods on the same trajectories: the mean of the per-trajectory
  differences with a percentile-bootstrap 95 % interval (:func:`paired_difference`).

A VOC is **undefined** (NaN here, ``None`` in JSON) when either side is constant over the
window (or it has < 2 frames); undefined scores are counted and reported, never averaged in
as 0 or 1.

Predictions may cover only some frames (a coarser value grid): every metric is evaluated at
the frames present in both, and the number of frames used is returned.
"""
from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

from .labels import gt_curve

METRICS = ("hesitation_rmse", "retry_voc", "expert_voc")
METRIC_OF_TYPE = {"hesitation": "hesitation_rmse", "retry": "retry_voc", "expert": "expert_voc"}
LOWER_IS_BETTER = {"hesitation_rmse"}
METRIC_LABEL = {"hesitation_rmse": "Hesitation-RMSE ↓", "retry_voc": "Retry-VOC ↑", "expert_voc": "Expert-VOC ↑"}


class MissingDataError(ValueError):
    """Values needed for an annotated trajectory are absent (names the trajectories / frames)."""


def rankdata(x: Sequence[float]) -> np.ndarray:
    """Ranks 1..N with ties given their average rank (like scipy.stats.rankdata 'average')."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    ranks = np.empty(len(x), np.float64)
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and xs[j + 1] == xs[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return ranks


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rho with average ranks for ties; NaN (undefined) if either side is constant
    or there are fewer than 2 points."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"length mismatch: {a.shape} vs {b.shape}")
    if len(a) < 2 or not np.all(np.isfinite(a)) or not np.all(np.isfinite(b)):
        return math.nan
    if np.all(a == a[0]) or np.all(b == b[0]):
        return math.nan
    ra, rb = rankdata(a) - (len(a) + 1) / 2, rankdata(b) - (len(b) + 1) / 2
    den = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return float(np.clip((ra * rb).sum() / den, -1.0, 1.0))


def _window(frames: np.ndarray, values: np.ndarray, lo: int, hi: int, what: str):
    sel = (frames >= lo) & (frames <= hi)
    if not sel.any():
        raise MissingDataError(f"{what}: no predicted values on frames [{lo}, {hi}]")
    return frames[sel], values[sel]


def _as_pairs(T: int, values, frames=None, what: str = "trajectory"):
    values = np.asarray(values, np.float64).reshape(-1)
    if frames is None:
        if len(values) != T:
            raise MissingDataError(f"{what}: expected {T} values (one per frame), got {len(values)}; "
                                   f"pass frames= for a subset")
        frames = np.arange(T)
    frames = np.asarray(frames).astype(np.int64).reshape(-1)
    if len(frames) != len(values):
        raise ValueError(f"{what}: {len(frames)} frames but {len(values)} values")
    bad = frames[(frames < 0) | (frames > T - 1)]
    if len(bad):
        raise ValueError(f"{what}: frames outside [0, {T - 1}]: {bad[:10].tolist()}")
    if len(np.unique(frames)) != len(frames):
        raise ValueError(f"{what}: duplicate frame indices")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{what}: non-finite predicted values")
    o = np.argsort(frames)
    return frames[o], values[o]


def hesitation_rmse(values, m: int, n: int, T: int, frames=None, what: str = "trajectory") -> float:
    f, v = _window(*_as_pairs(T, values, frames, what), m, n, what)
    gt = gt_curve("hesitation", m, n, T)[f]
    return float(np.sqrt(np.mean((v - gt) ** 2)))


def retry_voc(values, m: int, n: int, T: int, frames=None, what: str = "trajectory") -> float:
    f, v = _window(*_as_pairs(T, values, frames, what), m, n, what)
    return spearman(v, gt_curve("retry", m, n, T)[f])


def expert_voc(values, T: int, frames=None, what: str = "trajectory") -> float:
    f, v = _as_pairs(T, values, frames, what)
    return spearman(v, f.astype(np.float64))


def score_trajectory(type: str, m, n, T: int, values, frames=None, what: str = "trajectory") -> dict:
    """The bench metric for one annotated trajectory -> {metric, value (NaN = undefined),
    frames_used, frames_annotated}.  Types without a metric (e.g. failure) return metric None."""
    f, v = _as_pairs(int(T), values, frames, what)
    if type == "hesitation":
        val = hesitation_rmse(v, m, n, T, f, what)
        used, ann = int(((f >= m) & (f <= n)).sum()), int(n - m + 1)
    elif type == "retry":
        val = retry_voc(v, m, n, T, f, what)
        used, ann = int(((f >= m) & (f <= n)).sum()), int(n - m + 1)
    elif type == "expert":
        val = expert_voc(v, T, f, what)
        used, ann = len(f), int(T)
    else:
        return {"metric": None, "value": math.nan, "frames_used": len(f), "frames_annotated": int(T)}
    return {"metric": METRIC_OF_TYPE[type], "value": float(val), "frames_used": used, "frames_annotated": ann}


def summarize(values: Iterable[float]) -> dict:
    """Mean over the defined scores, with the count of defined and undefined ones."""
    arr = np.asarray(list(values), np.float64)
    ok = arr[np.isfinite(arr)]
    return {"mean": float(ok.mean()) if len(ok) else None, "n": int(len(ok)), "undefined": int(len(arr) - len(ok))}


def paired_difference(a: Sequence[float], b: Sequence[float], lower_is_better: bool = False,
                      n_boot: int = 10000, seed: int = 0, level: float = 0.95) -> dict:
    """Mean of a_i - b_i over the pairs where both are defined, with a percentile-bootstrap
    interval (trajectories resampled with replacement; fixed seed) and how many pairs ``a``
    wins (lower or higher is better by ``lower_is_better``; ties count for neither)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"length mismatch: {a.shape} vs {b.shape}")
    d = (a - b)[np.isfinite(a) & np.isfinite(b)]
    n = len(d)
    if n == 0:
        return {"mean": None, "lo": None, "hi": None, "n": 0, "wins": 0}
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
    q = (1 - level) / 2
    lo, hi = np.quantile(boot, [q, 1 - q])
    wins = int((d < 0).sum() if lower_is_better else (d > 0).sum())
    return {"mean": float(d.mean()), "lo": float(lo), "hi": float(hi), "n": n, "wins": wins}


def linear_baseline(T: int, frames=None) -> np.ndarray:
    """Linear-in-time progress v_t = t / (T-1)."""
    f = np.arange(T) if frames is None else np.asarray(frames)
    return f.astype(np.float64) / max(T - 1, 1)
