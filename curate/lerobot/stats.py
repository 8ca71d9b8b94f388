"""Per-episode and dataset stats for a v3.0 dataset: non-finite filling, feature / image stats,
count-weighted aggregation, and the strict ``meta/stats.json`` text."""
from __future__ import annotations

import json

import numpy as np

from .layout import QUANTILES, STAT_KEYS

QKEYS = STAT_KEYS[5:]

MAX_IMAGE_STAT_FRAMES = 100  # per-episode frames sampled for image stats (lerobot samples too)


def fill_non_finite(x: np.ndarray, starts: np.ndarray | None = None, lengths: np.ndarray | None = None) -> np.ndarray:
    """x [M, ...] with NaN / inf replaced by the mean of the finite values of its column in
    its segment (rows ``starts[i]:starts[i]+lengths[i]``; one segment when not given), so
    stats describe the finite values and never hold NaN (NaN stays only where a column of a
    segment has no finite value at all; :func:`stats_json` writes those as null)."""
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating) or np.isfinite(x).all():
        return x
    x = x.astype(np.float64, copy=True)
    if starts is None:
        starts, lengths = np.zeros(1, np.int64), np.array([len(x)])
    for a, n in zip(starts, lengths):
        seg = x[a:a + n]
        ok = np.isfinite(seg)
        if ok.all():
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            fill = np.where(ok, seg, 0).sum(0) / ok.sum(0)  # NaN where no finite value
        seg[~ok] = np.broadcast_to(fill, seg.shape)[~ok]
    return x


def stats_json(stats: dict) -> str:
    """``meta/stats.json`` text: strict JSON (NaN / inf become null; never ``NaN``/``Infinity``)."""
    def clean(v):
        if isinstance(v, list):
            return [clean(u) for u in v]
        return None if isinstance(v, float) and not np.isfinite(v) else v

    return json.dumps({k: {sk: clean(np.asarray(sv).tolist()) for sk, sv in v.items()} for k, v in stats.items()},
                      indent=4, allow_nan=False)


def feature_stats(x: np.ndarray, keep_int: bool = False) -> dict:
    """Stats over axis 0 of x [N, ...] -> min/max/mean/std/count/q01..q99 (numpy arrays);
    NaN / inf are left out (:func:`fill_non_finite`)."""
    x = fill_non_finite(np.asarray(x))
    xf = x.astype(np.float64)
    out = {
        "min": x.min(axis=0) if keep_int else xf.min(axis=0),
        "max": x.max(axis=0) if keep_int else xf.max(axis=0),
        "mean": xf.mean(axis=0),
        "std": xf.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(xf, QUANTILES, axis=0)
    for q, v in zip(("q01", "q10", "q50", "q90", "q99"), qs):
        out[q] = v
    return out


def _hist_quantiles(counts: np.ndarray, qs) -> np.ndarray:
    """np.quantile(..., method='linear') of integer data given its value histogram."""
    cum = np.cumsum(counts)
    n = cum[-1]
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo, hi = int(np.floor(pos)), int(np.ceil(pos))
        vlo = np.searchsorted(cum, lo, side="right")
        vhi = np.searchsorted(cum, hi, side="right")
        out.append(vlo + (vhi - vlo) * (pos - lo))
    return np.array(out, np.float64)


def image_stats(frames: np.ndarray) -> dict:
    """Per-channel stats of uint8 frames [N,H,W,3] on a 0-1 scale, each shaped (3,1,1).
    Exact (histogram based) over up to MAX_IMAGE_STAT_FRAMES evenly sampled frames."""
    frames = np.asarray(frames)
    n = frames.shape[0]
    if n > MAX_IMAGE_STAT_FRAMES:
        idx = np.linspace(0, n - 1, MAX_IMAGE_STAT_FRAMES).round().astype(int)
        frames = frames[idx]
    px = frames.reshape(-1, 3)
    vals = np.arange(256, dtype=np.float64)
    s = {k: np.zeros(3) for k in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99")}
    for c in range(3):
        h = np.bincount(px[:, c], minlength=256).astype(np.float64)
        tot = h.sum()
        nz = np.nonzero(h)[0]
        mean = (h * vals).sum() / tot
        s["min"][c], s["max"][c] = nz[0], nz[-1]
        s["mean"][c] = mean
        s["std"][c] = np.sqrt(max((h * (vals - mean) ** 2).sum() / tot, 0.0))
        for k, v in zip(("q01", "q10", "q50", "q90", "q99"), _hist_quantiles(h, QUANTILES)):
            s[k][c] = v
    out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in s.items()}
    out["count"] = np.array([frames.shape[0]], dtype=np.int64)
    return out


def aggregate(stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """lerobot-style aggregation of one feature's per-episode stats arrays [S, ...] into one:
    count-weighted mean, pooled variance, min/max, count-weighted average of the quantiles."""
    cnt = stats["count"].reshape(-1).astype(np.float64)
    tot = cnt.sum()
    w = (cnt / tot).reshape((-1,) + (1,) * (stats["mean"].ndim - 1))
    mean = (stats["mean"] * w).sum(0)
    var = ((stats["std"] ** 2 + (stats["mean"] - mean) ** 2) * w).sum(0)
    out = {"min": stats["min"].min(0), "max": stats["max"].max(0), "mean": mean, "std": np.sqrt(np.maximum(var, 0)),
           "count": np.array([int(tot)], np.int64)}
    for qk in QKEYS:
        if qk in stats:
            out[qk] = (stats[qk] * w).sum(0)
    return out


def stack_episode_stats(stats_list: list[dict], key: str) -> dict[str, np.ndarray]:
    """One feature's stats of the episodes that have it, stacked [S, ...]: min/max as they are,
    count int64, the rest float64; a quantile only where every episode has it."""
    ss = [s[key] for s in stats_list if key in s]
    out = {"min": np.stack([np.asarray(s["min"]) for s in ss]), "max": np.stack([np.asarray(s["max"]) for s in ss]),
           "count": np.stack([np.asarray(s["count"], np.int64).reshape(-1)[:1] for s in ss])}
    for k in ("mean", "std") + QKEYS:
        if all(k in s for s in ss):
            out[k] = np.stack([np.asarray(s[k], np.float64) for s in ss])
    return out


def aggregate_stats(stats_list: list[dict]) -> dict:
    """Combine per-episode stats (a list of {feature: {stat: array}}) with :func:`aggregate`."""
    keys = sorted({k for s in stats_list for k in s}, key=lambda k: list(stats_list[0]).index(k)
                  if k in stats_list[0] else 10**6)
    return {k: aggregate(stack_episode_stats(stats_list, k)) for k in keys}
