"""Non-learned value baselines for Suboptimal-Value-Bench (run through the same metrics).

* ``linear``: linear-in-time progress v_t = t / (T-1).  Perfect on Expert-VOC by construction,
  blind to hesitation plateaus and retry drops.
* ``motion``: cumulative frame-difference motion energy, v_t = E_t / E_{T-1} with
  E_t = sum_{s<=t} mean|gray_s - gray_{s-1}| (frames downsampled to <= 64 px).  Rises while
  anything moves, so it also keeps rising through a retry; flat only in a full pause.
"""
from __future__ import annotations

import numpy as np

from ..requires import need
from .metrics import linear_baseline

BASELINES = ("linear", "motion")
NEEDS_FRAMES = {"linear": False, "motion": True}


def linear(T: int, frames=None) -> np.ndarray:
    return linear_baseline(T, frames)


def motion_energy(frames: np.ndarray) -> np.ndarray:
    """Normalised cumulative motion energy of uint8 RGB frames [N,H,W,3] -> [N] in [0, 1]
    (all zeros if nothing ever moves)."""
    frames = np.asarray(frames)
    n = len(frames)
    if n == 0:
        return np.zeros(0)
    need("cv2")
    import cv2  # lazy: opencv is the optional 'video' extra; bench's core path does not need it

    h, w = frames.shape[1:3]
    step = max(1, int(np.ceil(max(h, w) / 64)))
    g = np.stack([cv2.cvtColor(f[::step, ::step], cv2.COLOR_RGB2GRAY) for f in frames]).astype(np.float32)
    e = np.concatenate([[0.0], np.abs(np.diff(g, axis=0)).mean(axis=(1, 2))])
    c = np.cumsum(e)
    return c / c[-1] if c[-1] > 0 else np.zeros(n)
