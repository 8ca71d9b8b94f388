"""Inference caches of the World Value Model: ``VideoCache`` (per-layer current-video keys/values
and the value stream's text keys/values, what cached value passes read) and ``TextKV`` (the
per-layer text cross-attention keys/values of both streams, computed once per task)."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class VideoCache:
    """Per-layer current-video keys/values (after norm + RoPE) [B, heads, Lc, d] and the value
    stream's per-layer text cross-attention keys/values [B, heads_v, text_len, d_v]; ``pix``: the
    anchor frames' pixel tokens [B, P, D_v] (``value_pixels``) or None."""
    k: list
    v: list
    ctx_k: list
    ctx_v: list
    pix: object = None

    def map(self, fn) -> "VideoCache":
        """The cache with ``fn`` applied to every tensor (rows picked, repeated, ...)."""
        return VideoCache([fn(x) for x in self.k], [fn(x) for x in self.v], [fn(x) for x in self.ctx_k],
                          [fn(x) for x in self.ctx_v], None if self.pix is None else fn(self.pix))

    @staticmethod
    def cat(caches: list) -> "VideoCache":
        """The windows of several caches, in order, as one cache."""
        if len(caches) == 1:
            return caches[0]
        c = lambda xs: [torch.cat(parts, 0) for parts in zip(*xs)]
        pix = None if caches[0].pix is None else torch.cat([x.pix for x in caches], 0)
        return VideoCache(c([x.k for x in caches]), c([x.v for x in caches]), c([x.ctx_k for x in caches]),
                          c([x.ctx_v for x in caches]), pix)

    def repeat(self, n: int) -> "VideoCache":
        if n == 1:
            return self
        # one window (exact scoring): its samples share the same keys/values -> broadcast views
        return self.map(lambda x: x.expand(n, *x.shape[1:]) if x.shape[0] == 1 else x.repeat_interleave(n, dim=0))


@dataclass
class TextKV:
    """Per-layer text cross-attention keys/values of B texts: ``video`` [(k, v)] with
    [B, heads, text_len, d] (the video stream's cross-attention) and ``value`` [(k, v)] with
    [B, heads_v, text_len, d_v] (the value stream's, what :class:`VideoCache` keeps)."""
    video: list
    value: list

    def expand(self, n: int) -> "TextKV":
        """Broadcast a 1-row TextKV to n rows (views: no copy, no compute)."""
        b = self.video[0][0].shape[0]
        if b == n:
            return self
        if b != 1:
            raise ValueError(f"a TextKV of {b} texts cannot cover {n} windows")
        e = lambda kv: [(k.expand(n, -1, -1, -1), v.expand(n, -1, -1, -1)) for k, v in kv]
        return TextKV(e(self.video), e(self.value))

    def nbytes(self) -> int:
        return sum(x.numel() * x.element_size() for kv in (self.video, self.value) for pair in kv for x in pair)
