"""Value windows (paper §3.2, Fig. 2): pure index arithmetic shared by encode, train and score.

A window anchored at frame ``t`` of an episode of ``T`` frames uses the clip

    o[t-h] ‖ o[t-h+1 … t] ‖ o[t+1 … t+h]          (1 prefix, h current, h future frames)

and predicts the value chunk v[t-h+1 … t] given the prefix value v[t-h].

Edges are **clamped**: an index below 0 takes frame 0 and one above T-1 takes frame T-1,
so every frame can anchor a window and short episodes (T < h) still get values. A clamped
prefix frame before the start has value 0 (progress cannot precede the first frame) and
clamped future frames repeat the last one, which is what a finished episode looks like.
"""
from __future__ import annotations

import numpy as np

H = 4  # value chunk length h (paper)


def clip_indices(t: int, T: int, h: int = H) -> np.ndarray:
    """Frame indices of the 2h+1 clip anchored at ``t`` (clamped to [0, T-1]). Shape [2h+1]."""
    if T <= 0:
        raise ValueError("empty episode")
    return np.clip(np.arange(t - h, t + h + 1), 0, T - 1)


def chunk_positions(t: int, h: int = H) -> np.ndarray:
    """Unclamped frame positions t-h+1 … t covered by the window's value chunk. Shape [h]."""
    return np.arange(t - h + 1, t + 1)


def window_values(progress: np.ndarray, t: int, h: int = H) -> np.ndarray:
    """Prefix + chunk targets v[t-h … t], shape [h+1]; positions before 0 have value 0."""
    T = len(progress)
    idx = np.arange(t - h, t + 1)
    out = np.asarray(progress, dtype=np.float32)[np.clip(idx, 0, T - 1)].copy()
    out[idx < 0] = 0.0
    return out


def train_anchors(T: int, stride: int = 1, h: int = H, start: bool = False) -> np.ndarray:
    """Anchors for training windows: every ``stride``-th frame from h-1 (from 0 with ``start``),
    always ending at T-1.

    ``start`` adds the windows whose chunk reaches before the first frame (valued 0 there): only
    they show the model the first frames of an episode as its anchor frame, which is what a
    window sees when an episode starts with a pause (scoring anchors still start at h-1).
    """
    first = 0 if start else min(h - 1, T - 1)
    a = np.arange(first, T, stride)
    if a[-1] != T - 1:
        a = np.append(a, T - 1)
    return a


def score_anchors(T: int, stride: int = 1, h: int = H) -> np.ndarray:
    """Anchors for scoring: chained windows covering every frame (stride must be < h+1).

    With stride s ≤ h consecutive chunks overlap by h-s frames (s < h) or touch (s = h),
    so each frame is covered at least once, and the prefix of every window is a frame
    that earlier windows already estimated.
    """
    if not 1 <= stride <= h:
        raise ValueError(f"score stride must be in [1, {h}], got {stride}")
    return train_anchors(T, stride, h)


class OverlapAverager:
    """Running per-frame average of every window prediction covering a frame."""

    def __init__(self, T: int, h: int = H):
        self.T, self.h = T, h
        self.sum = np.zeros(T, np.float64)
        self.sq = np.zeros(T, np.float64)
        self.count = np.zeros(T, np.int64)
        self.var_sum = np.zeros(T, np.float64)  # mean over windows of the per-window sample variance

    def prefix(self, t: int) -> float:
        """The current estimate of frame t-h (the frame before the window); 0 at the start.

        Chained anchors (:func:`score_anchors`) always cover t-h before t is scored; should a
        caller skip ahead, the latest estimated frame before t-h stands in.
        """
        i = t - self.h
        if i < 0:
            return 0.0
        seen = np.flatnonzero(self.count[: i + 1])
        if len(seen) == 0:
            return 0.0
        j = seen[-1]
        return float(self.sum[j] / self.count[j])

    def add(self, t: int, chunk: np.ndarray, chunk_var: np.ndarray | None = None) -> None:
        """Add one window's predictions for positions t-h+1 … t (clamped positions are dropped
        unless they are the only estimate of frame 0, i.e. the episode is shorter than h)."""
        pos = chunk_positions(t, self.h)
        keep = (pos >= 0) & (pos < self.T)
        if not keep.any():
            keep = pos == pos.max()
        p = np.clip(pos[keep], 0, self.T - 1)
        np.add.at(self.sum, p, chunk[keep])
        np.add.at(self.sq, p, np.square(chunk[keep]))
        np.add.at(self.count, p, 1)
        if chunk_var is not None:
            np.add.at(self.var_sum, p, chunk_var[keep])

    def estimate(self) -> np.ndarray:
        """Per-frame value [T] (NaN where no window covered a frame)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, self.sum / np.maximum(self.count, 1), np.nan)

    def std(self) -> np.ndarray:
        """Per-frame spread [T]: noise-sample std averaged over covering windows."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(np.where(self.count > 0, self.var_sum / np.maximum(self.count, 1), np.nan))
