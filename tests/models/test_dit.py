import torch
import pytest

from curate.models.wan_dit import DiTConfig, WanDiT, rope_split

TINY = DiTConfig(dim=48, ffn_dim=64, num_heads=2, num_layers=2, in_dim=48, out_dim=48,
                 text_dim=32, freq_dim=32, text_len=16)


def _randomize(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return model


def test_rope_split():
    assert rope_split(128) == (22, 21, 21)
    assert sum(rope_split(24)) == 12 and sum(rope_split(64)) == 32


def test_dit_matches_diffusers_per_token_timesteps():
    diffusers = pytest.importorskip("diffusers")
    from ._oracle import wan_dit_to_diffusers
    torch.manual_seed(0)
    ours = _randomize(WanDiT(TINY)).eval()
    ref = diffusers.WanTransformer3DModel(
        patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=24, in_channels=48,
        out_channels=48, text_dim=32, freq_dim=32, ffn_dim=64, num_layers=2, cross_attn_norm=True,
        qk_norm="rms_norm_across_heads", eps=1e-6).eval()
    missing, unexpected = ref.load_state_dict(wan_dit_to_diffusers(ours.state_dict()), strict=True)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 48, 2, 4, 6, generator=g)
    L = 2 * 2 * 3
    t = torch.cat([torch.zeros(2, L // 2), torch.full((2, L // 2), 700.0)], 1)
    t[1, L // 2:] = 250.0
    ctx = torch.randn(2, 5, 32, generator=g)
    ctx_pad = torch.cat([ctx, torch.zeros(2, TINY.text_len - 5, 32)], 1)
    with torch.no_grad():
        a = ours(x, t, ctx)
        b = ref(x, t, ctx_pad, return_dict=False)[0]
    assert a.shape == b.shape == (2, 48, 2, 4, 6)
    assert (a - b).abs().max().item() <= 1e-4, (a - b).abs().max().item()
    # [B] timesteps broadcast
    with torch.no_grad():
        a1 = ours(x, torch.tensor([300.0, 800.0]), ctx)
        b1 = ref(x, torch.tensor([300.0, 800.0]), ctx_pad, return_dict=False)[0]
    assert (a1 - b1).abs().max().item() <= 1e-4
