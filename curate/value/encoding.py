"""Window encoding with the frozen Wan2.2 VAE, shared by ``curate ingest`` (pre-encoding) and
``curate score`` (on-the-fly encoding): both MUST call :func:`encode_windows` so a model sees
the same latents at training and at scoring time.

A value window anchored at frame ``t`` (pattern ``rising`` / ``plateau`` / ``descending``,
see :mod:`curate.value.augment`) is the 2h+1 = 9 frame clip ``o[t-h] ‖ o[t-h+1..t] ‖ o[t+1..t+h]``
(edges clamped). The causal VAE (first frame alone, then groups of 4) turns it into three
latent frames: prefix (discarded), **current** and **future**.

Two modes, selected by ``mode`` (recipe ``encode.vae_mode``):

* ``"window"`` (paper-exact, the default) — every window is its own clip: 9 frames of VAE
  work per window (5 when the future latent is not needed, i.e. scoring: the first 1+4j
  frames of a clip encode to its first 1+j latents, so prefix+current alone give the same
  current latent).
* ``"episode"`` — one causal pass per (direction, phase) over the episode: windows whose
  anchors are congruent mod 4 share a pass over ``o[clamp(t0-h .. t_last+h)]`` (forward for
  rising windows, the reversed episode for descending ones); latent ``1+j`` is the current
  latent of anchor ``t0+4j`` and ``2+j`` its future. Its first window is bit-identical to
  window mode; later windows see the whole causal history instead of a single prefix frame,
  so their latents differ (the VAE's causal convs carry 2 frames per layer between chunks).
  Plateau windows (one frame repeated) and singleton phases fall back to window mode.
  Cost: ~T frames per phase instead of 9 per window (see ``benchmarks/encode_vae_cost.py``).

Both modes are deterministic; scoring must use the mode recorded with the encoder
(``<encode>/vae/config.json`` → ``vae_mode``).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .augment import rewound_clip
from .windows import H

MODES = ("window", "episode")


def to_vae_input(frames: np.ndarray, idx: np.ndarray) -> torch.Tensor:
    """uint8 frames [T,H,W,3] and clip indices [..., n] -> float [..., 3, n, H, W] in [-1, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(frames[idx]))  # [..., n, H, W, 3]
    x = x.to(torch.float32).div_(127.5).sub_(1.0)
    nd = x.ndim
    perm = list(range(nd - 4)) + [nd - 1, nd - 4, nd - 3, nd - 2]
    return x.permute(*perm).contiguous()


def window_clips(T: int, progress: np.ndarray, anchors: Sequence[int], patterns: Sequence[str] | None = None,
                 h: int = H) -> tuple[np.ndarray, np.ndarray]:
    """(clip frame indices [N, 2h+1], targets [N, h+1]) for every window."""
    patterns = ["rising"] * len(anchors) if patterns is None else list(patterns)
    idx, vals = [], []
    for t, p in zip(anchors, patterns):
        i, v = rewound_clip(int(t), T, progress, p, h)
        idx.append(i)
        vals.append(v)
    if not idx:
        return np.zeros((0, 2 * h + 1), np.int64), np.zeros((0, h + 1), np.float32)
    return np.stack(idx).astype(np.int64), np.stack(vals).astype(np.float32)


@torch.no_grad()
def _encode_clips(vae, frames: np.ndarray, clips: np.ndarray, batch_size: int, device) -> torch.Tensor:
    out = []
    for s in range(0, len(clips), batch_size):
        x = to_vae_input(frames, clips[s:s + batch_size]).to(device)
        out.append(vae.encode(x).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


def encode_windows(vae, frames: np.ndarray, anchors: Sequence[int], patterns: Sequence[str] | None = None,
                   mode: str = "window", with_future: bool = True, batch_size: int = 8, h: int = H,
                   device=None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Encode the windows anchored at ``anchors`` of one episode.

    frames: uint8 [T, H, W, 3] (H, W multiples of 16). Returns ``cur`` [N, C, 1, h', w'] and
    ``fut`` [N, C, 1, h', w'] (None when ``with_future`` is False), fp32 on CPU, in the
    order of ``anchors``.
    """
    if mode not in MODES:
        raise ValueError(f"unknown VAE mode {mode!r}; expected one of {MODES}")
    if h != 4:
        raise ValueError("the Wan VAE packs 4 frames per latent: h must be 4")
    T = len(frames)
    anchors = [int(a) for a in anchors]
    patterns = ["rising"] * len(anchors) if patterns is None else list(patterns)
    if len(patterns) != len(anchors):
        raise ValueError("patterns and anchors differ in length")
    device = device or next(vae.parameters()).device
    N = len(anchors)
    if N == 0:
        return torch.zeros(0), (torch.zeros(0) if with_future else None)
    dummy = np.zeros(T, np.float32)
    clips, _ = window_clips(T, dummy, anchors, patterns, h)
    n_keep = 2 * h + 1 if with_future else h + 1
    cur: list = [None] * N
    fut: list = [None] * N
    single: list[int] = []
    if mode == "window":
        single = list(range(N))
    else:
        groups: dict[tuple[str, int], list[int]] = {}
        for i, (t, p) in enumerate(zip(anchors, patterns)):
            if p == "plateau":
                single.append(i)
                continue
            td = t if p == "rising" else T - 1 - t  # descending = rising on the reversed episode
            groups.setdefault((p, td % h), []).append(i)
        for (p, _), members in sorted(groups.items()):
            if len(members) == 1:
                single.extend(members)
                continue
            tds = sorted({(anchors[i] if p == "rising" else T - 1 - anchors[i]) for i in members})
            t0, t1 = tds[0], tds[-1]
            pos = np.arange(t0 - h, t1 + (h if with_future else 0) + 1)
            idx = np.clip(pos, 0, T - 1)
            if p == "descending":
                idx = T - 1 - idx
            with torch.no_grad():
                lat = vae.encode(to_vae_input(frames, idx[None]).to(device)).float().cpu()[0]  # [C, F, h, w]
            for i in members:
                td = anchors[i] if p == "rising" else T - 1 - anchors[i]
                j = (td - t0) // h
                cur[i] = lat[:, 1 + j:2 + j]
                if with_future:
                    fut[i] = lat[:, 2 + j:3 + j]
    single = sorted(single)
    if single:
        lat = _encode_clips(vae, frames, clips[single][:, :n_keep], batch_size, device)
        for k, i in enumerate(single):
            cur[i] = lat[k, :, 1:2]
            if with_future:
                fut[i] = lat[k, :, 2:3]
    cur_t = torch.stack(cur)
    return cur_t, (torch.stack(fut) if with_future else None)


def vae_frames_cost(T: int, anchors: Sequence[int], patterns: Sequence[str] | None, mode: str,
                    with_future: bool = True, h: int = H) -> int:
    """Frames pushed through the VAE encoder (its cost is linear in frames): for FLOP ratios."""
    anchors = [int(a) for a in anchors]
    patterns = ["rising"] * len(anchors) if patterns is None else list(patterns)
    per_window = 2 * h + 1 if with_future else h + 1
    if mode == "window":
        return per_window * len(anchors)
    groups: dict = {}
    n = 0
    for t, p in zip(anchors, patterns):
        if p == "plateau":
            n += per_window
            continue
        td = t if p == "rising" else T - 1 - t
        groups.setdefault((p, td % h), []).append(td)
    for tds in groups.values():
        if len(tds) == 1:
            n += per_window
        else:
            n += (max(tds) - min(tds)) + per_window
    return n


def encode_current_windows(vae, frames: np.ndarray, anchors: Sequence[int], h: int = H, device=None, dtype=None,
                           mode: str = "window") -> torch.Tensor:
    """Current latents only (scoring: prefix + current frames, no future) -> [n, C, 1, h', w'].

    The hook ``curate.value.inference.window_encoder`` picks up. ``mode`` must be the
    ``vae_mode`` the shards were encoded with (``<encoders>/vae/config.json``); in 'window'
    mode (the default) a window's latent does not depend on which other windows are encoded
    with it, so any block size gives the same numbers as training. ('episode' mode latents
    depend on the first anchor of each phase group: score whole episodes in one call.)
    """
    cur, _ = encode_windows(vae, frames, [int(a) for a in anchors], None, mode, with_future=False, h=h,
                            device=device, batch_size=max(len(anchors), 1))
    return cur if dtype is None else cur.to(dtype)
