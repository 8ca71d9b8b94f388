"""curate.models: Wan2.2 VAE + DiT, the umT5 text encoder, and the World Value Model.

Main entry points: ``WVM``/``WVMConfig`` (wvm.py), presets (configs.py), ``WanVAE`` (wan_vae.py),
``TextEncoder`` (text.py), ``save_wvm``/``load_wvm``/``build_wvm``/``load_wan_video``
(checkpoint.py). Heavy imports (transformers) happen lazily inside text.py.
"""
from .configs import get_text_config, get_vae_config, get_wvm_config
from .wan_dit import DiTConfig, WanDiT
from .wan_vae import VAEConfig, WanVAE
from .wvm import WVM, VideoCache, WVMConfig
from .checkpoint import build_wvm, load_wan_video, load_wvm, save_wvm

__all__ = ["WVM", "WVMConfig", "VideoCache", "WanDiT", "DiTConfig", "WanVAE", "VAEConfig",
           "get_wvm_config", "get_vae_config", "get_text_config",
           "save_wvm", "load_wvm", "build_wvm", "load_wan_video"]
