"""Video rewinding (ReWiND-style, paper §3.3) as pure functions over clip indices.

A training window is one of three temporal patterns, chosen before VAE encoding:

* ``rising``     — the clip as recorded;
* ``plateau``    — one frame (the anchor o[t]) repeated over the whole clip, constant value
                   v[t]: what a pause looks like;
* ``descending`` — the clip played backwards, o[t+h] … o[t-h], with the values reversed
                   too: prefix v[t+h], chunk v[t+h-1] … v[t]; the future latents continue the
                   backward motion, so the video loss stays consistent.
* ``slow``       — the clip at half speed around the anchor (frame t + k/2, each frame shown
                   twice), with the values at those times (interpolated): progress is a function
                   of the state, not of how fast the robot moves (not in the paper).

``rewind_ratio`` is the probability that a window is rewound at all, and
``plateau_ratio`` the probability that a rewound window is a plateau rather than a
descent (paper: 0.5 and 0.1 ⇒ 50 % rising, 45 % descending, 5 % plateau). ``slow_ratio``
(default 0) is the probability that a window is a ``slow`` one, drawn first; 0 draws nothing, so
the other patterns are those of a recipe without it.

:func:`shift_frames` is the one image augmentation (not in the paper): an augmented copy of an
episode is translated by a few pixels before encoding, so that a value model trained on a few
dozen pre-encoded episodes does not key on exact pixel positions (the cnn-baseline draws the
same translation per window).
"""
from __future__ import annotations

import numpy as np

from .windows import H

PATTERNS = ("rising", "plateau", "descending", "slow")


def choose_pattern(rng: np.random.Generator, rewind_ratio: float = 0.5, plateau_ratio: float = 0.1,
                   slow_ratio: float = 0.0) -> str:
    if slow_ratio > 0 and rng.random() < slow_ratio:
        return "slow"
    if rng.random() >= rewind_ratio:
        return "rising"
    return "plateau" if rng.random() < plateau_ratio else "descending"


def rewound_clip(t: int, T: int, progress: np.ndarray, pattern: str, h: int = H) -> tuple[np.ndarray, np.ndarray]:
    """(clip frame indices [2h+1], targets [h+1] = prefix + chunk) of a window under ``pattern``."""
    pos = np.arange(t - h, t + h + 1)
    v = np.asarray(progress, np.float32)[np.clip(pos, 0, T - 1)].copy()
    v[pos < 0] = 0.0  # before the first frame nothing has been done
    idx = np.clip(pos, 0, T - 1)
    if pattern == "rising":
        return idx, v[: h + 1]
    if pattern == "plateau":
        a = min(max(t, 0), T - 1)
        return np.full(2 * h + 1, a), np.full(h + 1, progress[a], np.float32)
    if pattern == "descending":
        return idx[::-1].copy(), v[::-1][: h + 1].copy()
    if pattern == "slow":
        return slow_clip(t, T, progress, h)
    raise ValueError(f"unknown rewind pattern {pattern!r}")


def slow_clip(t: int, T: int, progress: np.ndarray, h: int = H, speed: float = 0.5,
              length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A window at ``speed`` × real time, ending its chunk at the anchor: times t + (k - h) · speed for
    k = 0 … ``length`` - 1 (default 2h + 1) → (frame indices: the nearest earlier frame, clamped;
    values at those times, linearly interpolated, 0 before the first frame; the first h + 1 of them
    for the default length)."""
    n = 2 * h + 1 if length is None else int(length)
    times = t + (np.arange(n) - h) * speed
    idx = np.clip(np.floor(times + 1e-9).astype(np.int64), 0, T - 1)
    prog = np.asarray(progress, np.float32)
    v = np.interp(np.clip(times, 0, T - 1), np.arange(T), prog).astype(np.float32)
    v[times < 0] = 0.0
    return idx, v[: h + 1] if length is None else v


def shift_frames(frames: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """frames [T, H, W, C] translated by (dx, dy) px (right/down positive), edges replicated."""
    T, Hh, W = frames.shape[:3]
    m = max(abs(int(dx)), abs(int(dy)))
    if m == 0:
        return frames
    p = np.pad(frames, ((0, 0), (m, m), (m, m), (0, 0)), mode="edge")
    y0, x0 = m - int(dy), m - int(dx)
    return np.ascontiguousarray(p[:, y0:y0 + Hh, x0:x0 + W])
