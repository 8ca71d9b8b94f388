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


def shift_crops(x, origins, max_shift: int):
    """Batched translation (torch): x [B, ..., R, W, C], row b cut from its frames edge-padded by
    ``max_shift`` px at ``origins[b]`` = (oy, ox) in [0, 2·max_shift] (max_shift, max_shift: no
    shift) — the same pixels :func:`shift_frames` gives for (dx, dy) = (max_shift - ox, max_shift - oy)."""
    import torch  # why local: this module stays numpy-only for the encode and benchmark paths

    B, R, W = x.shape[0], x.shape[-3], x.shape[-2]
    o = origins.to(x.device).long() - int(max_shift)
    ys = (o[:, 0:1] + torch.arange(R, device=x.device)).clamp(0, R - 1)   # [B, R]: edge rows repeat
    xs = (o[:, 1:2] + torch.arange(W, device=x.device)).clamp(0, W - 1)   # [B, W]
    flat = x.reshape(B, -1, R, W, x.shape[-1])
    b = torch.arange(B, device=x.device)[:, None, None, None]
    m = torch.arange(flat.shape[1], device=x.device)[None, :, None, None]
    return flat[b, m, ys[:, None, :, None], xs[:, None, None, :]].reshape(x.shape)


def random_shifts(x, max_shift: int, generator=None):
    """x [B, ..., R, W, C] (torch), each row translated by its own random offset of up to
    ±``max_shift`` px, edges replicated (the cnn-baseline's training augmentation)."""
    import torch  # why local: as above

    if max_shift <= 0:
        return x
    origins = torch.randint(0, 2 * int(max_shift) + 1, (x.shape[0], 2), generator=generator)
    return shift_crops(x, origins, max_shift)
