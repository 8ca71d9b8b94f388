"""Segment stats for a cut: per-segment min/max/mean/std/count and quantiles, the global quantiles,
closed-form stats of index-like columns and decoded video stats (the aggregation is :func:`.stats.aggregate`).
Split out of :mod:`.cut`, which re-exports it."""
from __future__ import annotations

import numpy as np

from .cut_common import GLOBAL_QUANTILE_ROWS, QKEYS, QUANTILE_ROWS, QUANTILES, VIDEO_STAT_FRAMES, CutError, expand_segments
from .stats import aggregate, fill_non_finite, image_stats  # noqa: F401  (aggregate: re-exported)


def _segment_stats(x: np.ndarray, starts: np.ndarray, lengths: np.ndarray, seg: np.ndarray,
                   quantiles: bool = True) -> dict[str, np.ndarray]:
    """Per-segment stats of x [M, D] (rows of segment i: starts[i]:starts[i]+lengths[i]),
    arrays [S, D]. min/max/mean/std exact; with ``quantiles`` also q01…q99, exact for
    segments up to QUANTILE_ROWS rows, else from QUANTILE_ROWS evenly spaced rows."""
    x = fill_non_finite(x, starts, lengths)  # NaN / inf left out: stats.json stays strict JSON
    S, D = len(starts), x.shape[1]
    xt = np.ascontiguousarray(x.T, dtype=np.float64)  # [D, M]: reduceat along contiguous rows
    cnt = lengths.astype(np.float64)
    out = {"min": np.minimum.reduceat(xt, starts, axis=1).T, "max": np.maximum.reduceat(xt, starts, axis=1).T}
    mean = np.add.reduceat(xt, starts, axis=1) / cnt
    np.multiply(xt, xt, out=xt)  # reuse the buffer for the squares
    sq = np.add.reduceat(xt, starts, axis=1) / cnt
    out["mean"] = mean.T
    out["std"] = np.sqrt(np.maximum(sq - mean * mean, 0.0)).T
    out["count"] = lengths.astype(np.int64)[:, None]
    del xt
    if not quantiles:
        return out
    # sample at most QUANTILE_ROWS rows per segment; sort within segments with ONE float64 sort
    # of (segment id + value scaled into [0, 0.5]) per dimension; linear interpolation (np.quantile)
    m = np.minimum(lengths, QUANTILE_ROWS)
    _, sseg, off = expand_segments(np.zeros(S, np.int64), m)
    src_rows = starts[sseg] + np.where(lengths[sseg] > QUANTILE_ROWS,
                                       (off * (lengths[sseg] - 1)) // np.maximum(m[sseg] - 1, 1), off)
    base = np.zeros(S, np.int64)
    base[1:] = np.cumsum(m)[:-1]
    for qk in QKEYS:
        out[qk] = np.empty((S, D))
    p = np.outer(QUANTILES, m - 1)  # [5, S]
    i0 = np.floor(p).astype(np.int64)
    i1 = np.minimum(i0 + 1, m - 1)
    fr = p - i0
    for d in range(D):
        v = x[src_rows, d].astype(np.float64)
        lo, hi = v.min(), v.max()
        scale = (hi - lo) if hi > lo else 1.0
        key = sseg + (v - lo) * (0.5 / scale)
        key.sort()  # sseg is non-decreasing: sorted row i still belongs to segment sseg[i]
        vs = (key - sseg) * (2 * scale) + lo
        qv = vs[base + i0] * (1 - fr) + vs[base + i1] * fr  # [5, S]
        for j, qk in enumerate(QKEYS):
            out[qk][:, d] = qv[j]
    for qk in QKEYS:  # recovered values carry float64 rounding: keep them inside [min, max]
        np.clip(out[qk], out["min"], out["max"], out=out[qk])
    return out


def _global_quantiles(x: np.ndarray) -> dict[str, np.ndarray]:
    """q01…q99 over the rows of x [M, D]: exact up to GLOBAL_QUANTILE_ROWS rows, else over
    that many evenly strided rows."""
    if len(x) > GLOBAL_QUANTILE_ROWS:
        x = x[np.linspace(0, len(x) - 1, GLOBAL_QUANTILE_ROWS).astype(np.int64)]
    x = fill_non_finite(x)
    q = np.quantile(x if x.dtype in (np.float32, np.float64) else x.astype(np.float64), QUANTILES, axis=0)
    return {k: q[i].astype(np.float64) for i, k in enumerate(QKEYS)}


def _closed_form_stats(lengths: np.ndarray, offset: np.ndarray, scale: float) -> dict[str, np.ndarray]:
    """Stats of offset + scale * arange(n) per segment (frame_index, timestamp, index)."""
    n = lengths.astype(np.float64)
    out = {"min": offset.astype(np.float64), "max": offset + scale * (n - 1), "mean": offset + scale * (n - 1) / 2,
           "std": scale * np.sqrt((n * n - 1) / 12.0)}
    for qk, q in zip(QKEYS, QUANTILES):
        out[qk] = offset + scale * q * (n - 1)
    out = {k: v[:, None] for k, v in out.items()}
    out["count"] = lengths.astype(np.int64)[:, None]
    return out


def _decode_video_stats(path: str, from_ts: np.ndarray, lengths: np.ndarray, fps: int) -> dict[str, np.ndarray]:
    """Per-segment image stats from up to VIDEO_STAT_FRAMES evenly spaced frames (PyAV, one pass)."""
    import av

    want: dict[int, list[int]] = {}
    for s, (f0, n) in enumerate(zip(from_ts, lengths)):
        k = min(int(n), VIDEO_STAT_FRAMES)
        first = int(round(f0 * fps))
        for j in np.unique(np.linspace(0, n - 1, k).round().astype(int)):
            want.setdefault(first + int(j), []).append(s)
    frames: dict[int, list] = {s: [] for s in range(len(lengths))}
    last = max(want) if want else -1
    with av.open(path) as c:
        st = c.streams.video[0]
        st.thread_type = "AUTO"
        for i, fr in enumerate(c.decode(st)):
            if i > last:
                break
            if i in want:
                img = fr.to_ndarray(format="rgb24")
                for s in want[i]:
                    frames[s].append(img)
    per = []
    for s in range(len(lengths)):
        if not frames[s]:
            raise CutError(f"{path}: no frames decoded for a segment at {from_ts[s]:.3f} s")
        per.append(image_stats(np.stack(frames[s])))
    out = {k: np.stack([p[k] for p in per]) for k in ("min", "max", "mean", "std") + QKEYS}
    return out
