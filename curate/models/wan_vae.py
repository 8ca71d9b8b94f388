"""Wan2.2 video VAE (``Wan2_2_VAE``): causal 3D conv autoencoder, 48-ch latent, stride 4x16x16.

Module/parameter names follow the official ``Wan2.2_VAE.pth`` state dict (``encoder.*``,
``conv1``, ``conv2``, ``decoder.*``; residual blocks as ``residual.{0,2,3,6}`` + ``shortcut``;
resamplers as ``resample.1`` + ``time_conv``), so it loads with ``strict=True``.

``WanVAE.encode(x)``: frames [B, 3, T, H, W] in [-1, 1], T = 1 + 4k, H, W multiples of 16
    -> normalised latent mean [B, 48, 1 + k, H/16, W/16]   ((mu - mean) / std, per channel)
``WanVAE.decode(z)``: normalised latents [B, 48, F, h, w] -> frames [B, 3, 1 + 4(F-1), 16h, 16w],
    clamped to [-1, 1] (as the official wrapper and diffusers do).
Time is processed causally in chunks (first frame alone, then groups of 4 frames; the
decoder one latent at a time), each causal conv carrying its last 2 input frames to the
next chunk. Hence the first 1+4j frames of a clip encode to the first 1+j latents.
"""
from __future__ import annotations

from dataclasses import dataclass, field, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

from .checkpoint import load_state_dict_file

CACHE_T = 2

LATENT_MEAN = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557,
    -0.1382, 0.0542, 0.2813, 0.0891, 0.1570, -0.0098, 0.0375, -0.1825,
    -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230,
    -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748,
    0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
]
LATENT_STD = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013,
    0.8158, 1.0344, 0.5894, 1.0901, 0.6885, 0.6165, 0.8454, 0.4978,
    0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093,
    0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887,
    0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
]


@dataclass
class VAEConfig:
    dim: int = 160
    dec_dim: int = 256
    z_dim: int = 48
    dim_mult: list = field(default_factory=lambda: [1, 2, 4, 4])
    num_res_blocks: int = 2
    temporal_downsample: list = field(default_factory=lambda: [False, True, True])
    patch_size: int = 2

    def to_dict(self):
        return asdict(self)


VAE_PRESETS = {
    "wan2.2-vae": lambda: VAEConfig(),
    "vae-small": lambda: VAEConfig(dim=16, dec_dim=16),
}


class _Cache:
    """Per-call-site slots holding each causal conv's trailing input frames between chunks."""

    def __init__(self):
        self.slots, self.i = [], 0

    def start(self):
        self.i = 0

    def take(self):
        if self.i == len(self.slots):
            self.slots.append(None)
        self.i += 1
        return self.i - 1


def _tail(x, prev):
    """Last CACHE_T frames of x, topped up with prev's last frame when x is shorter."""
    t = x[:, :, -CACHE_T:].clone()
    if t.shape[2] < CACHE_T and isinstance(prev, torch.Tensor):
        t = torch.cat([prev[:, :, -1:].to(t), t], 2)
    return t


class CausalConv3d(nn.Conv3d):
    """Conv3d padded only on the past side in time (2*p_t frames), symmetric in space."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        pt, ph, pw = self.padding
        self._pad = (pw, pw, ph, ph, 2 * pt, 0)
        self.padding = (0, 0, 0)

    def forward(self, x, prev=None):
        pad = list(self._pad)
        if prev is not None and pad[4] > 0:
            x = torch.cat([prev.to(x), x], 2)
            pad[4] = max(0, pad[4] - prev.shape[2])
        return super().forward(F.pad(x, pad))

    def cached(self, x, cache: _Cache | None):
        if cache is None:
            return self(x)
        s = cache.take()
        prev = cache.slots[s]
        new = _tail(x, prev)
        out = self(x, prev)
        cache.slots[s] = new
        return out


class RMS_norm(nn.Module):
    """L2-normalise over channels, times sqrt(C) and a learned ``gamma`` (no bias)."""

    def __init__(self, dim, images=True):
        super().__init__()
        self.scale = dim ** 0.5
        self.gamma = nn.Parameter(torch.ones((dim, 1, 1) if images else (dim, 1, 1, 1)))

    def forward(self, x):
        # = F.normalize(x, dim=1) (eps 1e-12 on the norm), ~1.2x faster VAE encode on CPU:
        # normalize's strided channel norm + division cost more than a sum of squares + rsqrt
        return x * torch.rsqrt(x.square().sum(1, keepdim=True).clamp_min(1e-24)) * (self.scale * self.gamma)


class Upsample(nn.Upsample):
    def forward(self, x):
        return super().forward(x.float()).type_as(x)


class Resample(nn.Module):
    """Spatial x2 up/down (per frame, 2D conv) with an optional causal temporal x2."""

    def __init__(self, dim, mode):
        super().__init__()
        self.mode = mode
        if mode.startswith("upsample"):
            self.resample = nn.Sequential(Upsample(scale_factor=(2.0, 2.0), mode="nearest-exact"),
                                          nn.Conv2d(dim, dim, 3, padding=1))
        else:
            self.resample = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.Conv2d(dim, dim, 3, stride=(2, 2)))
        if mode == "upsample3d":
            self.time_conv = CausalConv3d(dim, dim * 2, (3, 1, 1), padding=(1, 0, 0))
        elif mode == "downsample3d":
            self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1), padding=(0, 0, 0))

    def forward(self, x, cache=None):
        b, c = x.shape[:2]
        if self.mode == "upsample3d" and cache is not None:
            s = cache.take()
            prev = cache.slots[s]
            if prev is None:
                cache.slots[s] = "first"          # the first latent is not doubled in time
            else:
                new = x[:, :, -CACHE_T:].clone()
                if new.shape[2] < CACHE_T:
                    top = prev[:, :, -1:] if isinstance(prev, torch.Tensor) else torch.zeros_like(new)
                    new = torch.cat([top.to(new), new], 2)
                x = self.time_conv(x, prev if isinstance(prev, torch.Tensor) else None)
                cache.slots[s] = new
                # channels [2, c] -> interleave as frames (2t)
                x = x.view(b, 2, c, *x.shape[2:]).permute(0, 2, 3, 1, 4, 5).reshape(b, c, -1, *x.shape[3:])
        t = x.shape[2]
        x = self.resample(x.transpose(1, 2).flatten(0, 1))
        x = x.unflatten(0, (b, t)).transpose(1, 2)
        if self.mode == "downsample3d" and cache is not None:
            s = cache.take()
            prev = cache.slots[s]
            if prev is None:
                cache.slots[s] = x.clone()        # the first frame stays one frame
            else:
                cache.slots[s] = x[:, :, -1:].clone()
                x = self.time_conv(torch.cat([prev[:, :, -1:].to(x), x], 2))
        return x


class ResidualBlock(nn.Module):
    def __init__(self, in_dim, out_dim):
        super().__init__()
        self.residual = nn.Sequential(
            RMS_norm(in_dim, images=False), nn.SiLU(), CausalConv3d(in_dim, out_dim, 3, padding=1),
            RMS_norm(out_dim, images=False), nn.SiLU(), nn.Dropout(0.0), CausalConv3d(out_dim, out_dim, 3, padding=1))
        self.shortcut = CausalConv3d(in_dim, out_dim, 1) if in_dim != out_dim else nn.Identity()

    def forward(self, x, cache=None):
        h = self.shortcut(x)
        for layer in self.residual:
            x = layer.cached(x, cache) if isinstance(layer, CausalConv3d) else layer(x)
        return x + h


class AttentionBlock(nn.Module):
    """Single-head spatial self-attention within each frame."""

    def __init__(self, dim):
        super().__init__()
        self.norm = RMS_norm(dim)
        self.to_qkv = nn.Conv2d(dim, dim * 3, 1)
        self.proj = nn.Conv2d(dim, dim, 1)
        nn.init.zeros_(self.proj.weight)

    def forward(self, x, cache=None):
        b, c, t, h, w = x.shape
        y = self.norm(x.transpose(1, 2).flatten(0, 1))
        q, k, v = self.to_qkv(y).flatten(2).transpose(1, 2).unsqueeze(1).chunk(3, dim=-1)
        y = F.scaled_dot_product_attention(q, k, v).squeeze(1).transpose(1, 2).reshape(b * t, c, h, w)
        y = self.proj(y).unflatten(0, (b, t)).transpose(1, 2)
        return x + y


class AvgDown3D(nn.Module):
    """Parameter-free shortcut: space/time-to-channel then mean over channel groups."""

    def __init__(self, cin, cout, ft, fs):
        super().__init__()
        self.cin, self.cout, self.ft, self.fs = cin, cout, ft, fs
        self.group = cin * ft * fs * fs // cout

    def forward(self, x):
        ft, fs = self.ft, self.fs
        x = F.pad(x, (0, 0, 0, 0, (ft - x.shape[2] % ft) % ft, 0))
        B, C, T, H, W = x.shape
        x = x.view(B, C, T // ft, ft, H // fs, fs, W // fs, fs).permute(0, 1, 3, 5, 7, 2, 4, 6)
        x = x.reshape(B, self.cout, self.group, T // ft, H // fs, W // fs)
        return x.mean(2)


class DupUp3D(nn.Module):
    """Parameter-free shortcut: channel repeat then channel-to-space/time."""

    def __init__(self, cin, cout, ft, fs):
        super().__init__()
        self.cin, self.cout, self.ft, self.fs = cin, cout, ft, fs
        self.repeats = cout * ft * fs * fs // cin

    def forward(self, x, first_chunk=False):
        ft, fs = self.ft, self.fs
        B, C, T, H, W = x.shape
        x = x.repeat_interleave(self.repeats, dim=1)
        x = x.view(B, self.cout, ft, fs, fs, T, H, W).permute(0, 1, 5, 2, 6, 3, 7, 4)
        x = x.reshape(B, self.cout, T * ft, H * fs, W * fs)
        return x[:, :, ft - 1:] if first_chunk else x


class Down_ResidualBlock(nn.Module):
    def __init__(self, in_dim, out_dim, mult, temporal=False, down=False):
        super().__init__()
        self.avg_shortcut = AvgDown3D(in_dim, out_dim, 2 if temporal else 1, 2 if down else 1)
        mods = []
        for _ in range(mult):
            mods.append(ResidualBlock(in_dim, out_dim))
            in_dim = out_dim
        if down:
            mods.append(Resample(out_dim, "downsample3d" if temporal else "downsample2d"))
        self.downsamples = nn.Sequential(*mods)

    def forward(self, x, cache=None):
        s = self.avg_shortcut(x)
        for m in self.downsamples:
            x = m(x, cache)
        return x + s


class Up_ResidualBlock(nn.Module):
    def __init__(self, in_dim, out_dim, mult, temporal=False, up=False):
        super().__init__()
        self.avg_shortcut = DupUp3D(in_dim, out_dim, 2 if temporal else 1, 2) if up else None
        mods = []
        for _ in range(mult):
            mods.append(ResidualBlock(in_dim, out_dim))
            in_dim = out_dim
        if up:
            mods.append(Resample(out_dim, "upsample3d" if temporal else "upsample2d"))
        self.upsamples = nn.Sequential(*mods)

    def forward(self, x, cache=None, first_chunk=False):
        y = x
        for m in self.upsamples:
            y = m(y, cache)
        if self.avg_shortcut is not None:
            y = y + self.avg_shortcut(x, first_chunk)
        return y


class Encoder3d(nn.Module):
    def __init__(self, dim, z_dim, dim_mult, num_res_blocks, temporal_downsample, in_ch=12):
        super().__init__()
        dims = [dim * u for u in [1] + list(dim_mult)]
        self.conv1 = CausalConv3d(in_ch, dims[0], 3, padding=1)
        blocks = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            t = temporal_downsample[i] if i < len(temporal_downsample) else False
            blocks.append(Down_ResidualBlock(a, b, num_res_blocks, t, down=i != len(dim_mult) - 1))
        self.downsamples = nn.Sequential(*blocks)
        d = dims[-1]
        self.middle = nn.Sequential(ResidualBlock(d, d), AttentionBlock(d), ResidualBlock(d, d))
        self.head = nn.Sequential(RMS_norm(d, images=False), nn.SiLU(), CausalConv3d(d, z_dim, 3, padding=1))

    def forward(self, x, cache=None):
        x = self.conv1.cached(x, cache)
        for m in self.downsamples:
            x = m(x, cache)
        for m in self.middle:
            x = m(x, cache)
        for m in self.head:
            x = m.cached(x, cache) if isinstance(m, CausalConv3d) else m(x)
        return x


class Decoder3d(nn.Module):
    def __init__(self, dim, z_dim, dim_mult, num_res_blocks, temporal_upsample, out_ch=12):
        super().__init__()
        dims = [dim * u for u in [dim_mult[-1]] + list(dim_mult)[::-1]]
        self.conv1 = CausalConv3d(z_dim, dims[0], 3, padding=1)
        d = dims[0]
        self.middle = nn.Sequential(ResidualBlock(d, d), AttentionBlock(d), ResidualBlock(d, d))
        blocks = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            t = temporal_upsample[i] if i < len(temporal_upsample) else False
            blocks.append(Up_ResidualBlock(a, b, num_res_blocks + 1, t, up=i != len(dim_mult) - 1))
        self.upsamples = nn.Sequential(*blocks)
        self.head = nn.Sequential(RMS_norm(dims[-1], images=False), nn.SiLU(),
                                  CausalConv3d(dims[-1], out_ch, 3, padding=1))

    def forward(self, x, cache=None, first_chunk=False):
        x = self.conv1.cached(x, cache)
        for m in self.middle:
            x = m(x, cache)
        for m in self.upsamples:
            x = m(x, cache, first_chunk)
        for m in self.head:
            x = m.cached(x, cache) if isinstance(m, CausalConv3d) else m(x)
        return x


def patchify(x, p):
    """[B, C, T, H, W] -> [B, C*p*p, T, H/p, W/p]; channel order (c, pw, ph) as in Wan."""
    B, C, T, H, W = x.shape
    x = x.view(B, C, T, H // p, p, W // p, p).permute(0, 1, 6, 4, 2, 3, 5)
    return x.reshape(B, C * p * p, T, H // p, W // p)


def unpatchify(x, p):
    B, Cp, T, h, w = x.shape
    x = x.view(B, Cp // (p * p), p, p, T, h, w).permute(0, 1, 4, 5, 3, 6, 2)
    return x.reshape(B, Cp // (p * p), T, h * p, w * p)


class WanVAE(nn.Module):
    def __init__(self, cfg: VAEConfig | None = None):
        super().__init__()
        cfg = cfg or VAEConfig()
        self.cfg = cfg
        z, p2 = cfg.z_dim, 3 * cfg.patch_size ** 2
        self.encoder = Encoder3d(cfg.dim, z * 2, cfg.dim_mult, cfg.num_res_blocks, cfg.temporal_downsample, p2)
        self.conv1 = CausalConv3d(z * 2, z * 2, 1)
        self.conv2 = CausalConv3d(z, z, 1)
        self.decoder = Decoder3d(cfg.dec_dim, z, cfg.dim_mult, cfg.num_res_blocks,
                                 list(cfg.temporal_downsample)[::-1], p2)
        self.register_buffer("mean", torch.tensor(LATENT_MEAN[:z]).view(1, z, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(LATENT_STD[:z]).view(1, z, 1, 1, 1), persistent=False)

    @classmethod
    def from_pretrained(cls, path, cfg: VAEConfig | None = None, device="cpu") -> "WanVAE":
        """Load ``Wan2.2_VAE.pth`` (torch.load weights_only=True) or a .safetensors, strictly."""
        m = cls(cfg)
        m.load_state_dict(load_state_dict_file(path), strict=True)
        return m.to(device).eval()

    def encode_raw(self, x):
        """[B,3,T,H,W] in [-1,1] -> (mu, log_var) unnormalised, each [B, z, 1+(T-1)//4, H/16, W/16]."""
        x = patchify(x, self.cfg.patch_size)
        T = x.shape[2]
        if (T - 1) % 4:
            raise ValueError(f"clip length must be 1 + 4k frames, got {T}")
        cache, outs = _Cache(), []
        for i in range(1 + (T - 1) // 4):
            cache.start()
            chunk = x[:, :, :1] if i == 0 else x[:, :, 1 + 4 * (i - 1):1 + 4 * i]
            outs.append(self.encoder(chunk, cache))
        return self.conv1(torch.cat(outs, 2)).chunk(2, dim=1)

    def encode(self, x):
        mu, _ = self.encode_raw(x)
        return (mu - self.mean.to(mu)) / self.std.to(mu)

    def decode(self, z):
        """normalised latents [B, z, F, h, w] -> frames [B, 3, 1+4(F-1), 16h, 16w] in [-1, 1]."""
        z = z * self.std.to(z) + self.mean.to(z)
        x = self.conv2(z)
        cache, outs = _Cache(), []
        for i in range(x.shape[2]):
            cache.start()
            outs.append(self.decoder(x[:, :, i:i + 1], cache, first_chunk=i == 0))
        return unpatchify(torch.cat(outs, 2), self.cfg.patch_size).clamp(-1, 1)
