"""Chunk-level advantages and policy-learning weights (paper Appendix E). Pure functions."""
from __future__ import annotations

import numpy as np


def chunk_delta(values: np.ndarray, H: int) -> np.ndarray:
    """Δ_t = V(min(t+H-1, T-1)) − V(t) for every frame t of one episode. Shape [T]."""
    v = np.asarray(values, np.float64)
    T = len(v)
    tail = np.minimum(np.arange(T) + H - 1, T - 1)
    return v[tail] - v


def top_fraction_threshold(deltas: np.ndarray, keep: float) -> float:
    """κ such that chunks with Δ ≥ κ are the top ``keep`` fraction of all chunks.

    Computed once over the whole training set (all datasets together), as in the paper.
    """
    if not 0 < keep <= 1:
        raise ValueError(f"keep fraction must be in (0, 1], got {keep}")
    d = np.asarray(deltas, np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        raise ValueError("no finite advantages")
    k = int(np.ceil(keep * len(d)))  # keep k chunks
    return float(np.partition(d, len(d) - k)[len(d) - k])


def filter_weights(deltas: np.ndarray, kappa: float) -> np.ndarray:
    """Filtered BC: w = 1[Δ ≥ κ] (binary variant: κ = 0)."""
    return (np.asarray(deltas) >= kappa).astype(np.float32)


def awr_weights(deltas: np.ndarray, tau: float, clip: float = 2.0) -> np.ndarray:
    """AWR: w = min(exp(τ·Δ), δ) (paper: δ = 2; τ = 10 RoboSuite, 2 AgileX)."""
    return np.minimum(np.exp(tau * np.asarray(deltas, np.float64)), clip).astype(np.float32)


def weighted_bc_loss(losses, weights, eps: float = 1e-6, renormalise: bool = False):
    """Σ w·ℓ / (Σ w + ε); with ``renormalise`` the batch weights are first scaled to mean 1
    (the paper's AWR setting, keeping the gradient scale of vanilla BC). Works on numpy
    arrays and torch tensors alike."""
    if renormalise:
        weights = weights / (weights.mean() + eps)
    return (weights * losses).sum() / (weights.sum() + eps)
