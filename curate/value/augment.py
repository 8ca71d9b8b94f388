"""Video rewinding (ReWiND-style, paper §3.3) as pure functions over clip indices.

A training window is one of three temporal patterns, chosen before VAE encoding:

* ``rising``     — the clip as recorded;
* ``plateau``    — one frame (the anchor o[t]) repeated over the whole clip, constant value
                   v[t]: what a pause looks like;
* ``descending`` — the clip played backwards, o[t+h] … o[t-h], with the values reversed
                   too: prefix v[t+h], chunk v[t+h-1] … v[t]; the future latents continue the
                   backward motion, so the video loss stays consistent.

``rewind_ratio`` is the probability that a window is rewound at all, and
``plateau_ratio`` the probability that a rewound window is a plateau rather than a
descent (paper: 0.5 and 0.1 ⇒ 50 % rising, 45 % descending, 5 % plateau).

:func:`shift_frames` is the one image augmentation (not in the paper): an augmented copy of an
episode is translated by a few pixels before encoding, so that a value model trained on a few
dozen pre-encoded episodes does not key on exact pixel positions (the cnn-baseline draws the
same translation per window).
"""
from __future__ import annotations

import numpy as np

from .windows import H

PATTERNS = ("rising", "plateau", "descending")


def choose_pattern(rng: np.random.Generator, rewind_ratio: float = 0.5, plateau_ratio: float = 0.1) -> str:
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
    raise ValueError(f"unknown rewind pattern {pattern!r}")


def shift_frames(frames: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """frames [T, H, W, C] translated by (dx, dy) px (right/down positive), edges replicated."""
    T, Hh, W = frames.shape[:3]
    m = max(abs(int(dx)), abs(int(dy)))
    if m == 0:
        return frames
    p = np.pad(frames, ((0, 0), (m, m), (m, m), (0, 0)), mode="edge")
    y0, x0 = m - int(dy), m - int(dx)
    return np.ascontiguousarray(p[:, y0:y0 + Hh, x0:x0 + W])
