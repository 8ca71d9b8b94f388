"""The value stream of the World Value Model: ``ValueDiT`` (a narrow Wan-style DiT over the value
tokens [prefix, v_1..v_H], same depth as the video DiT) and its Wan-style initialisation, and
``PixelStem`` (``value_pixels``: the anchor frame's pixels as extra value tokens)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from .wan_dit import Head, WanBlock, _time, pad_text, sinusoidal_embedding, xavier_linears

if TYPE_CHECKING:  # why: annotations only; wvm imports this module (a true cycle)
    from .wvm import WVMConfig


class PixelStem(nn.Module):
    """The anchor frame's pixels as value tokens (``WVMConfig.value_pixels``; not in the paper).

    uint8 [B, R, R', 3] → four stride-2 3×3 convs (16/32/64/64, GroupNorm, GELU) → average pool
    to a ``grid`` × ``grid`` map → Linear → [B, grid², D] + a learned position embedding. Why: at
    CPU resolutions the VAE latents lose the small objects and a still arm's place in the task
    that a per-frame CNN reads from the pixels (docs/results.md, stops 21–23)."""

    def __init__(self, dim: int, grid: int = 4, channels=(16, 32, 64, 64)):
        super().__init__()
        convs, c_in = [], 3
        for c in channels:
            convs += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.GELU()]
            c_in = c
        self.cnn = nn.Sequential(*convs)
        self.grid = int(grid)
        self.proj = nn.Linear(c_in, dim)
        self.pos = nn.Parameter(torch.randn(1, self.grid ** 2, dim) * 0.02)

    def forward(self, pix: torch.Tensor) -> torch.Tensor:
        """uint8 (or float 0–255) [B, R, R', 3] → [B, grid², D] fp32."""
        w = self.proj.weight
        x = pix.permute(0, 3, 1, 2).to(w.dtype).div(127.5).sub(1.0)
        x = nn.functional.adaptive_avg_pool2d(self.cnn(x), self.grid).flatten(2).transpose(1, 2)
        return (self.proj(x) + self.pos.to(w.dtype)).float()


class ValueDiT(nn.Module):
    """The value stream: same depth as the video DiT, width ``value_dim``; self-attention
    q/k/v project into the video head space (num_heads x head_dim of the video stream)."""

    def __init__(self, cfg: WVMConfig):
        super().__init__()
        vc, D = cfg.video, cfg.value_dim
        self.value_embedding = nn.Linear(1, D)
        self.pos_embedding = nn.Parameter(torch.zeros(1, cfg.h + 1, D))
        self.text_embedding = nn.Sequential(nn.Linear(vc.text_dim, D), nn.GELU(approximate="tanh"), nn.Linear(D, D))
        self.time_embedding, self.time_projection = _time(cfg.value_freq_dim, D)
        self.blocks = nn.ModuleList([
            WanBlock(D, cfg.value_ffn_dim, cfg.value_heads, vc.eps, attn_heads=vc.num_heads, attn_dim=vc.dim)
            for _ in range(vc.num_layers)])
        self.head = Head(D, 1 if cfg.head == "flow" else cfg.n_bins, vc.eps)
        self.freq_dim, self.dim, self.text_len = cfg.value_freq_dim, D, vc.text_len
        self.init_weights()
        # built after init_weights: the stem keeps PyTorch's conv init (xavier is for the DiT linears)
        self.pixel_stem = PixelStem(D, cfg.pixel_grid) if cfg.value_pixels else None

    def init_weights(self):
        xavier_linears(self)
        for m in list(self.text_embedding.modules()) + list(self.time_embedding.modules()):
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        nn.init.normal_(self.value_embedding.weight, std=0.02)
        nn.init.normal_(self.pos_embedding, std=0.02)
        nn.init.zeros_(self.head.head.weight)
        nn.init.zeros_(self.head.head.bias)

    def embed_tokens(self, value_in: torch.Tensor) -> torch.Tensor:
        """[B, H+1] scalars -> [B, H+1, D] fp32."""
        w = self.value_embedding.weight
        return (self.value_embedding(value_in[..., None].to(w.dtype)) + self.pos_embedding.to(w.dtype)).float()

    def embed_time(self, t: torch.Tensor):
        B, L = t.shape
        with torch.autocast(t.device.type, enabled=False):
            s = sinusoidal_embedding(self.freq_dim, t.flatten()).to(self.time_embedding[0].weight.dtype)
            e = self.time_embedding(s).float().unflatten(0, (B, L))
            e0 = self.time_projection(e.to(s.dtype)).float().unflatten(2, (6, self.dim))
        return e, e0

    def embed_text(self, context: torch.Tensor) -> torch.Tensor:
        return self.text_embedding(pad_text(context, self.text_len).to(self.text_embedding[0].weight.dtype))
