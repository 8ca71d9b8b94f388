import pytest
import torch

from curate.models.configs import get_vae_config
from curate.models.wan_vae import LATENT_MEAN, LATENT_STD, WanVAE


def _vae(seed=0):
    torch.manual_seed(seed)
    m = WanVAE(get_vae_config("vae-small")).eval()
    with torch.no_grad():   # the attention proj is zero-initialised; make every path matter
        for n, p in m.named_parameters():
            if n.endswith("proj.weight"):
                p.normal_(0, 0.1)
    return m


def _clip(T=9, hw=32, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, T, hw, hw, generator=g) * 2 - 1


def test_shapes_and_causality():
    m = _vae()
    x = _clip(9)
    with torch.no_grad():
        z = m.encode(x)
        z5 = m.encode(x[:, :, :5])
        z1 = m.encode(x[:, :, :1])
        y = m.decode(z)
    assert z.shape == (1, 48, 3, 2, 2) and z5.shape == (1, 48, 2, 2, 2)
    torch.testing.assert_close(z5, z[:, :, :2], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z1, z[:, :, :1], atol=1e-5, rtol=1e-5)
    assert y.shape == (1, 3, 9, 32, 32) and y.abs().max() <= 1


def test_official_key_names():
    keys = set(WanVAE(get_vae_config("vae-small")).state_dict())
    for k in ["encoder.conv1.weight", "conv1.weight", "conv2.weight",
              "encoder.downsamples.0.downsamples.0.residual.0.gamma",
              "encoder.downsamples.1.downsamples.2.time_conv.weight",
              "encoder.downsamples.0.downsamples.2.resample.1.weight",
              "encoder.middle.1.to_qkv.weight", "encoder.head.2.weight",
              "decoder.upsamples.0.upsamples.3.time_conv.weight",
              "decoder.upsamples.2.upsamples.0.shortcut.weight", "decoder.head.0.gamma"]:
        assert k in keys, k


def test_matches_diffusers():
    diffusers = pytest.importorskip("diffusers")
    from ._oracle import wan_vae_to_diffusers
    m = _vae()
    ref = diffusers.AutoencoderKLWan(
        base_dim=16, decoder_base_dim=16, z_dim=48, is_residual=True, in_channels=12, out_channels=12,
        patch_size=2, scale_factor_temporal=4, scale_factor_spatial=16, dim_mult=[1, 2, 4, 4],
        num_res_blocks=2, temperal_downsample=[False, True, True],
        latents_mean=LATENT_MEAN, latents_std=LATENT_STD).eval()
    ref.load_state_dict(wan_vae_to_diffusers(m.state_dict()), strict=True)
    x = _clip(9)
    mean = torch.tensor(LATENT_MEAN).view(1, 48, 1, 1, 1)
    std = torch.tensor(LATENT_STD).view(1, 48, 1, 1, 1)
    with torch.no_grad():
        z = m.encode(x)
        mu_ref = ref.encode(x).latent_dist.mean          # diffusers: not normalised
        torch.testing.assert_close(z, (mu_ref - mean) / std, atol=1e-4, rtol=1e-4)
        y = m.decode(z)
        y_ref = ref.decode(z * std + mean).sample
    torch.testing.assert_close(y, y_ref, atol=1e-4, rtol=1e-4)


def test_pth_roundtrip_strict(tmp_path):
    m = _vae()
    torch.save(m.state_dict(), tmp_path / "Wan2.2_VAE.pth")
    m2 = WanVAE.from_pretrained(tmp_path / "Wan2.2_VAE.pth", get_vae_config("vae-small"))
    x = _clip(5, 32)
    with torch.no_grad():
        assert torch.equal(m.encode(x), m2.encode(x))


def test_rms_norm_is_channel_l2_normalise():
    """The VAE's RMS_norm (sum of squares + rsqrt, for speed) equals Wan's F.normalize form,
    including an all-zero position (eps), for image and video tensors."""
    import torch.nn.functional as F

    from curate.models.wan_vae import RMS_norm

    for images, shape in ((True, (2, 8, 5, 6)), (False, (2, 8, 3, 5, 6))):
        n = RMS_norm(8, images=images)
        with torch.no_grad():
            n.gamma.normal_()
        x = torch.randn(shape)
        x[0, :, 0] = 0
        y = n(x)
        torch.testing.assert_close(y, F.normalize(x, dim=1) * n.scale * n.gamma, atol=1e-6, rtol=1e-5)
        assert y[0, :, 0].abs().max() == 0
