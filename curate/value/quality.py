"""From a value curve to curation signals: non-progress segments and episode quality.

Pure functions over one episode's values at the scoring fps (``v`` in [0, 1], shape [T]).

Segment detection. The curve is smoothed (centred moving average over ``smooth`` frames)
and differenced. A frame is *flat* when its slope is below ``flat_frac`` of the
episode's expected progress rate 1/(T-1), and *falling* when its slope is below
-``flat_frac``/(T-1). Maximal runs become segments:

* hesitation — a flat run of at least ``min_len`` frames that is not the finished plateau
  at the end (value below ``done_value``);
* retry — a falling run whose total drop is at least ``min_drop``.

Confidence (0–1): for a hesitation, how flat it is relative to the threshold times how
long it is relative to 2·min_len; for a retry, the drop relative to 0.2 (a fifth of the
task undone is certain).

Quality score (documented in schemas/quality.schema.json):
``quality = final_value · (1 − non_progress_fraction) · (0.5 + 0.5·max(monotonicity, 0))``
— high for episodes that finish, waste few frames and progress in order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .metrics import spearman  # noqa: F401  (one Spearman for the bench and the tables)


@dataclass(frozen=True)
class Segment:
    type: str  # "hesitation" | "retry"
    start: int  # inclusive frame index (scoring fps)
    end: int  # inclusive
    confidence: float


def _smooth(v: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or len(v) < 3:
        return v.astype(np.float64)
    pad = k // 2
    vp = np.pad(v.astype(np.float64), pad, mode="edge")
    return np.convolve(vp, np.ones(k) / k, mode="valid")[: len(v)]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) of every maximal True run."""
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(mask) - 1))
    return out


def frame_slopes(v: np.ndarray, smooth: int = 3) -> np.ndarray:
    s = _smooth(np.asarray(v, np.float64), smooth)
    return np.gradient(s) if len(s) > 1 else np.zeros(len(s))


def detect_segments(v: np.ndarray, *, smooth: int = 3, flat_frac: float = 0.3, min_len: int = 2,
                    min_drop: float = 0.05, done_value: float = 0.9) -> list[Segment]:
    v = np.asarray(v, np.float64)
    T = len(v)
    if T < 3:
        return []
    rate = 1.0 / (T - 1)
    d = frame_slopes(v, smooth)
    thr = flat_frac * rate
    segs: list[Segment] = []
    for s, e in _runs(d < -thr):
        drop = float(v[s: e + 1].max() - v[s: e + 1].min())
        if drop >= min_drop and e > s:
            segs.append(Segment("retry", s, e, float(min(1.0, drop / 0.2))))
    for s, e in _runs(np.abs(d) <= thr):
        n = e - s + 1
        if n >= min_len and float(np.median(v[s: e + 1])) < done_value:
            flatness = 1.0 - float(np.abs(d[s: e + 1]).mean()) / thr
            segs.append(Segment("hesitation", s, e, float(np.clip(flatness, 0, 1) * min(1.0, n / (2 * min_len)))))
    return sorted(segs, key=lambda g: (g.start, g.type))


def episode_quality(v: np.ndarray, segments: list[Segment] | None = None, *, success_value: float = 0.8,
                    **detect_kw) -> dict:
    """Per-episode curation signals (one row of quality/episodes.parquet)."""
    v = np.asarray(v, np.float64)
    T = len(v)
    segs = detect_segments(v, **detect_kw) if segments is None else segments
    non_progress = np.zeros(T, bool)
    for g in segs:
        non_progress[g.start: g.end + 1] = True
    regressions = [g for g in segs if g.type == "retry"]
    mono = spearman(v, np.arange(T)) if T > 1 else float("nan")
    final = float(v[-1]) if T else float("nan")
    frac = float(non_progress.mean()) if T else 0.0
    m = 0.0 if not np.isfinite(mono) else max(mono, 0.0)
    quality = float(np.clip(final, 0, 1) * (1 - frac) * (0.5 + 0.5 * m))
    return {
        "n_frames": T, "final_value": final, "max_value": float(v.max()) if T else float("nan"),
        "monotonicity": mono, "non_progress_fraction": frac,
        "n_hesitations": sum(g.type == "hesitation" for g in segs),
        "hesitation_frames": int(sum(g.end - g.start + 1 for g in segs if g.type == "hesitation")),
        "n_regressions": len(regressions),
        "regression_frames": int(sum(g.end - g.start + 1 for g in regressions)),
        "quality": quality, "success_estimate": bool(final >= success_value),
    }
