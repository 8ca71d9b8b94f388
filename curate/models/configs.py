"""Named presets for the WVM, the Wan2.2 VAE and the text encoder.

``get_wvm_config(name, **overrides)``, ``get_vae_config(name)``, ``get_text_config(name)``.
WVM presets: 'wvm-5b' (paper size; loads Wan2.2-TI2V-5B), 'wvm-small' (CPU demo, 128x128
frames -> latents [48,1,8,8]), 'wvm-tiny' (unit tests). Text presets: 'umt5-xxl' (a local
download), 'text-tiny' (random, built in code, d_model 64 = text_dim of the small WVMs).
VAE presets: 'wan2.2-vae' (official), 'vae-small' (dim 16, random).
"""
from __future__ import annotations

from dataclasses import replace

from .text import TEXT_PRESETS
from .wan_dit import DiTConfig
from .wan_vae import VAE_PRESETS
from .wvm import WVMConfig

WVM_PRESETS = {
    "wvm-5b": lambda: WVMConfig(video=DiTConfig(), value_dim=512, value_ffn_dim=14336,
                                value_heads=8, value_freq_dim=256),
    "wvm-small": lambda: WVMConfig(
        video=DiTConfig(dim=128, ffn_dim=384, num_heads=4, num_layers=3, text_dim=64, freq_dim=64, text_len=32),
        value_dim=64, value_ffn_dim=192, value_heads=2, value_freq_dim=64),
    "wvm-tiny": lambda: WVMConfig(
        video=DiTConfig(dim=48, ffn_dim=64, num_heads=2, num_layers=2, text_dim=64, freq_dim=32, text_len=16),
        value_dim=32, value_ffn_dim=64, value_heads=2, value_freq_dim=32),
}


def get_wvm_config(name: str, arch: dict | None = None, **overrides) -> WVMConfig:
    """The preset, with ``arch`` (WVMConfig size fields, and ``video``: DiTConfig fields)
    and then ``overrides`` replacing its fields."""
    if name not in WVM_PRESETS:
        raise KeyError(f"unknown WVM preset {name!r}; known: {sorted(WVM_PRESETS)}")
    cfg = WVM_PRESETS[name]()
    arch = dict(arch or {})
    video = dict(arch.pop("video", None) or {})
    for obj, kw in ((cfg, arch), (cfg.video, video)):
        bad = sorted(set(kw) - set(obj.__dataclass_fields__))
        if bad:
            raise KeyError(f"model.arch: unknown {type(obj).__name__} field(s) {bad}")
    return replace(cfg, video=replace(cfg.video, **video), **arch, **overrides)


def get_vae_config(name: str):
    return VAE_PRESETS[name]()


def get_text_config(name: str):
    return TEXT_PRESETS[name]()
