"""Wan2.2 diffusion transformer (the TI2V-5B video stream), written from the paper/config.

Parameter names follow the official checkpoint exactly (``patch_embedding``,
``text_embedding.0/2``, ``time_embedding.0/2``, ``time_projection.1``,
``blocks.N.{modulation,self_attn.*,norm3,cross_attn.*,ffn.0,ffn.2}``, ``head.*``) so
``diffusion_pytorch_model-*.safetensors`` load with ``strict=True``.

Shapes (B batch, C latent channels, F/H/W latent grid, L tokens, D model dim):
  latents   [B, C, F, H, W]      -> tokens [B, L, D], L = F * H/2 * W/2 (patch 1x2x2)
  timestep  [B] or [B, L]        Wan units: t = sigma * 1000 (0 = clean)
  context   [B, L_text, text_dim] zero padded to ``text_len``; no cross-attention mask

Building blocks are exposed (``WanBlock.self_qkv`` / ``WanBlock.finish``) because the
WVM couples a second stream into the self-attention of every block (see ``wvm.py``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DiTConfig:
    dim: int = 3072
    ffn_dim: int = 14336
    num_heads: int = 24
    num_layers: int = 30
    in_dim: int = 48
    out_dim: int = 48
    text_dim: int = 4096
    freq_dim: int = 256
    text_len: int = 512
    patch_size: tuple = (1, 2, 2)
    eps: float = 1e-6
    theta: float = 10000.0

    def __post_init__(self):
        self.patch_size = tuple(self.patch_size)   # from JSON / YAML it arrives as a list

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    def to_dict(self) -> dict:
        d = asdict(self)
        d["patch_size"] = list(self.patch_size)
        return d


# ----------------------------------------------------------------------------- helpers

def sinusoidal_embedding(dim: int, t: torch.Tensor) -> torch.Tensor:
    """[N] timesteps -> [N, dim] (cos half first, then sin; float64 as in Wan, returned fp32)."""
    half = dim // 2
    t = t.to(torch.float64)
    freqs = torch.pow(10000.0, -torch.arange(half, dtype=torch.float64, device=t.device) / half)
    ang = t[:, None] * freqs[None]
    return torch.cat([torch.cos(ang), torch.sin(ang)], dim=1).float()


def rope_split(head_dim: int) -> tuple[int, int, int]:
    """Complex pairs per axis (t, h, w): h = w = head_dim // 6, t gets the rest (22/21/21 at 128)."""
    hw = head_dim // 6
    return (head_dim // 2 - 2 * hw, hw, hw)


def rope_cos_sin(head_dim: int, f_idx, h: int, w: int, theta: float = 1e4, device=None):
    """cos/sin tables [L, head_dim/2] for a grid with latent-frame indices ``f_idx`` (list),
    token order (f, h, w) row-major, as Wan flattens the patch grid."""
    pt, ph, pw = rope_split(head_dim)
    parts = []
    for pos, pairs in ((torch.as_tensor(f_idx, dtype=torch.float64), pt),
                       (torch.arange(h, dtype=torch.float64), ph),
                       (torch.arange(w, dtype=torch.float64), pw)):
        inv = 1.0 / torch.pow(theta, torch.arange(0, 2 * pairs, 2, dtype=torch.float64) / (2 * pairs))
        parts.append(torch.outer(pos, inv))
    nf = parts[0].shape[0]
    ang = torch.cat([
        parts[0][:, None, None, :].expand(nf, h, w, -1),
        parts[1][None, :, None, :].expand(nf, h, w, -1),
        parts[2][None, None, :, :].expand(nf, h, w, -1)], dim=-1).reshape(nf * h * w, -1)
    return torch.cos(ang).float().to(device), torch.sin(ang).float().to(device)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [B, heads, L, d] with consecutive (even, odd) channels as complex pairs; cos/sin [L, d/2]."""
    xf = x.float().unflatten(-1, (-1, 2))
    a, b = xf[..., 0], xf[..., 1]
    out = torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1).flatten(-2)
    return out.type_as(x)


class RMSNorm(nn.Module):
    """RMSNorm over the last dim with a learned ``weight`` (computed in fp32)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * self.weight.float()).type_as(x)


class LayerNorm(nn.LayerNorm):
    """LayerNorm computed in fp32 (Wan's norms are fp32 islands)."""

    def forward(self, x):
        w = self.weight.float() if self.weight is not None else None
        b = self.bias.float() if self.bias is not None else None
        return F.layer_norm(x.float(), self.normalized_shape, w, b, self.eps).type_as(x)


def cast(x: torch.Tensor, lin: nn.Module) -> torch.Tensor:
    """Cast an fp32 activation to a layer's parameter dtype (autocast, if on, recasts anyway)."""
    return x.to(lin.weight.dtype)


def heads(x: torch.Tensor, n: int) -> torch.Tensor:
    """[B, L, n*d] -> [B, n, L, d]"""
    return x.unflatten(-1, (n, -1)).transpose(1, 2)


def unheads(x: torch.Tensor) -> torch.Tensor:
    """[B, n, L, d] -> [B, L, n*d]"""
    return x.transpose(1, 2).flatten(2)


# ----------------------------------------------------------------------------- modules

class Attention(nn.Module):
    """q/k/v/o projections with qk RMSNorm across all heads (before the head split)."""

    def __init__(self, dim: int, num_heads: int, eps: float = 1e-6, qkv_dim: int | None = None,
                 kv_in: int | None = None):
        super().__init__()
        inner = qkv_dim or dim
        self.num_heads = num_heads
        self.q = nn.Linear(dim, inner)
        self.k = nn.Linear(kv_in or dim, inner)
        self.v = nn.Linear(kv_in or dim, inner)
        self.o = nn.Linear(inner, dim)
        self.norm_q = RMSNorm(inner, eps)
        self.norm_k = RMSNorm(inner, eps)

    def qkv(self, x, kv=None):
        """-> q, k, v each [B, heads, L, d] (no RoPE)."""
        kv = x if kv is None else kv
        q = heads(self.norm_q(self.q(x)), self.num_heads)
        k = heads(self.norm_k(self.k(kv)), self.num_heads)
        v = heads(self.v(kv), self.num_heads)
        return q, k, v

    def kv_only(self, kv):
        return heads(self.norm_k(self.k(kv)), self.num_heads), heads(self.v(kv), self.num_heads)

    def q_only(self, x):
        return heads(self.norm_q(self.q(x)), self.num_heads)


class WanBlock(nn.Module):
    """One Wan block; the self-attention core is left to the caller (plain or MoT)."""

    def __init__(self, dim: int, ffn_dim: int, num_heads: int, eps: float = 1e-6,
                 attn_heads: int | None = None, attn_dim: int | None = None, kv_text_dim: int | None = None):
        super().__init__()
        self.dim = dim
        self.norm1 = LayerNorm(dim, eps, elementwise_affine=False)
        # attn_dim/attn_heads: the self-attention head space (the value stream projects into
        # the video's 24x128 space); cross-attention keeps this stream's own heads.
        self.self_attn = Attention(dim, attn_heads or num_heads, eps, qkv_dim=attn_dim)
        self.norm3 = LayerNorm(dim, eps, elementwise_affine=True)
        self.cross_attn = Attention(dim, num_heads, eps, kv_in=kv_text_dim)
        self.norm2 = LayerNorm(dim, eps, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(ffn_dim, dim))
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)

    def mod(self, e0: torch.Tensor):
        """e0 [B, L, 6, D] fp32 -> six [B, L, D] fp32 tensors (shift/scale/gate msa, ffn)."""
        return (self.modulation.float().unsqueeze(0) + e0.float()).unbind(2)

    def self_qkv(self, x, m, cos=None, sin=None):
        """Pre-norm + adaLN + q/k/v (+RoPE). x [B, L, D] -> q, k, v [B, h, L, d]."""
        with torch.autocast(x.device.type, enabled=False):
            y = self.norm1(x).float() * (1 + m[1]) + m[0]
        q, k, v = self.self_attn.qkv(cast(y, self.self_attn.q))
        if cos is not None:
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        return q, k, v

    def cross_kv(self, ctx):
        """ctx [B, L_text, D_ctx] (already text-embedded) -> k, v [B, h, L_text, d]."""
        return self.cross_attn.kv_only(ctx)

    def finish(self, x, attn_out, m, ctx_kv):
        """Residuals after the self-attention core. attn_out [B, L, attn_dim] (pre-``o``)."""
        x = x + self.self_attn.o(cast(attn_out, self.self_attn.o)).float() * m[2]
        q = self.cross_attn.q_only(cast(self.norm3(x), self.cross_attn.q))
        c = F.scaled_dot_product_attention(q, ctx_kv[0], ctx_kv[1])
        x = x + self.cross_attn.o(cast(unheads(c), self.cross_attn.o)).float()
        with torch.autocast(x.device.type, enabled=False):
            y = self.norm2(x).float() * (1 + m[4]) + m[3]
        x = x + self.ffn(cast(y, self.ffn[0])).float() * m[5]
        return x


class Head(nn.Module):
    def __init__(self, dim: int, out: int, eps: float = 1e-6):
        super().__init__()
        self.norm = LayerNorm(dim, eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim ** 0.5)

    def forward(self, x, e):
        """x [B, L, D], e [B, L, D] (time embedding, fp32) -> [B, L, out]"""
        with torch.autocast(x.device.type, enabled=False):
            shift, scale = (self.modulation.float().unsqueeze(0) + e.float().unsqueeze(2)).unbind(2)
            y = self.norm(x).float() * (1 + scale) + shift
        return self.head(cast(y, self.head))


def _time(freq_dim: int, dim: int):
    te = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
    tp = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
    return te, tp


def xavier_linears(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every nn.Linear below ``module`` (Wan's init)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)


class WanDiT(nn.Module):
    """The Wan2.2 DiT. ``forward`` is the plain text/image-to-video model (per-token timesteps);
    ``embed_*``/``blocks`` are used by the WVM to run the stream token-group by token-group."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        D = cfg.dim
        self.patch_embedding = nn.Conv3d(cfg.in_dim, D, kernel_size=tuple(cfg.patch_size), stride=tuple(cfg.patch_size))
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, D), nn.GELU(approximate="tanh"), nn.Linear(D, D))
        self.time_embedding, self.time_projection = _time(cfg.freq_dim, D)
        self.blocks = nn.ModuleList([WanBlock(D, cfg.ffn_dim, cfg.num_heads, cfg.eps) for _ in range(cfg.num_layers)])
        self.head = Head(D, cfg.out_dim * math.prod(cfg.patch_size), cfg.eps)
        self.init_weights()

    def init_weights(self):
        """Wan's init: xavier-uniform linears, zero biases, N(0, .02) text/time MLPs, zero head."""
        xavier_linears(self)
        nn.init.xavier_uniform_(self.patch_embedding.weight.flatten(1))
        nn.init.zeros_(self.patch_embedding.bias)
        for m in list(self.text_embedding.modules()) + list(self.time_embedding.modules()):
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        nn.init.zeros_(self.head.head.weight)
        nn.init.zeros_(self.head.head.bias)

    # -- pieces ------------------------------------------------------------------------
    def embed_latents(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, F, H, W] -> tokens [B, F*H/2*W/2, D] (fp32 residual stream)."""
        return self.patch_embedding(x.to(self.patch_embedding.weight.dtype)).flatten(2).transpose(1, 2).float()

    def embed_time(self, t: torch.Tensor):
        """t [B, L] (Wan units) -> e [B, L, D] and e0 [B, L, 6, D], both fp32."""
        B, L = t.shape
        with torch.autocast(t.device.type, enabled=False):
            s = sinusoidal_embedding(self.cfg.freq_dim, t.flatten()).to(self.time_embedding[0].weight.dtype)
            e = self.time_embedding(s).float().unflatten(0, (B, L))
            e0 = self.time_projection(e.to(s.dtype)).float().unflatten(2, (6, self.cfg.dim))
        return e, e0

    def embed_text(self, context: torch.Tensor) -> torch.Tensor:
        """[B, L<=text_len, text_dim] -> zero pad to text_len -> [B, text_len, D]."""
        return self.text_embedding(pad_text(context, self.cfg.text_len).to(self.text_embedding[0].weight.dtype))

    def rope(self, f_idx, h: int, w: int, device):
        return rope_cos_sin(self.cfg.head_dim, f_idx, h, w, self.cfg.theta, device)

    def unpatchify(self, y: torch.Tensor, grid) -> torch.Tensor:
        """[B, L, p_t*p_h*p_w*C] -> [B, C, F*p_t, H*p_h, W*p_w] (channel is the fastest index)."""
        f, h, w = grid
        pt, ph, pw = self.cfg.patch_size
        B = y.shape[0]
        y = y.reshape(B, f, h, w, pt, ph, pw, -1).permute(0, 7, 1, 4, 2, 5, 3, 6)
        return y.reshape(B, -1, f * pt, h * ph, w * pw)

    # -- plain forward -------------------------------------------------------------------
    def forward(self, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """x [B, C, F, H, W] latents, t [B] or [B, L] (sigma*1000), context [B, L_text, text_dim]
        -> the Wan prediction (flow velocity ``noise - x0``) [B, C_out, F, H, W]."""
        pt, ph, pw = self.cfg.patch_size
        grid = (x.shape[2] // pt, x.shape[3] // ph, x.shape[4] // pw)
        tok = self.embed_latents(x)
        L = tok.shape[1]
        if t.dim() == 1:
            t = t[:, None].expand(-1, L)
        e, e0 = self.embed_time(t)
        ctx = self.embed_text(context)
        cos, sin = self.rope(list(range(grid[0])), grid[1], grid[2], x.device)
        for blk in self.blocks:
            m = blk.mod(e0)
            q, k, v = blk.self_qkv(tok, m, cos, sin)
            a = unheads(F.scaled_dot_product_attention(q, k, v))
            tok = blk.finish(tok, a, m, blk.cross_kv(ctx))
        return self.unpatchify(self.head(tok, e).float(), grid)


def pad_text(context: torch.Tensor, text_len: int) -> torch.Tensor:
    """Zero-pad (or trim) [B, L, D] text embeddings to exactly ``text_len`` tokens."""
    L = context.shape[1]
    if L >= text_len:
        return context[:, :text_len]
    return F.pad(context, (0, 0, 0, text_len - L))
