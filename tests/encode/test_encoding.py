"""Pure window-encoding tests (no Ray): the two VAE modes and the cost model."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from curate.models.configs import get_vae_config
from curate.models.wan_vae import WanVAE
from curate.value.encoding import encode_windows, to_vae_input, vae_frames_cost, window_clips
from tests.encode._data import smooth_episode


@pytest.fixture(scope="module")
def vae():
    torch.manual_seed(0)
    return WanVAE(get_vae_config("vae-small")).eval()


def test_to_vae_input_layout():
    fr = np.zeros((5, 16, 16, 3), np.uint8)
    fr[2, :, :, 1] = 255
    x = to_vae_input(fr, np.array([[0, 2, 4]]))
    assert x.shape == (1, 3, 3, 16, 16)
    assert x[0, 1, 1].min() == 1.0 and x[0, 0, 1].max() == -1.0 and x[0, :, 0].max() == -1.0


def test_window_mode_matches_explicit_clip(vae):
    fr = smooth_episode(12, 0)
    anchors, pats = [3, 7, 11], ["rising", "descending", "plateau"]
    cur, fut = encode_windows(vae, fr, anchors, pats, "window")
    clips, vals = window_clips(12, np.linspace(0, 1, 12), anchors, pats)
    with torch.no_grad():
        lat = vae.encode(to_vae_input(fr, clips[1:2]))
    assert torch.allclose(cur[1], lat[0, :, 1:2], atol=1e-5) and torch.allclose(fut[1], lat[0, :, 2:3], atol=1e-5)
    assert cur.shape == (3, 48, 1, 2, 2)
    # the plateau clip is one frame repeated; the descending clip is the rising one reversed
    assert (clips[2] == 11).all() and (clips[1] == np.clip(np.arange(3, 12), 0, 11)[::-1]).all()
    # scoring encodes only prefix + current (5 frames): same current latent (causality)
    cur5, none = encode_windows(vae, fr, anchors, pats, "window", with_future=False)
    assert none is None and torch.allclose(cur5, cur, atol=1e-5)


def test_episode_mode_first_window_of_each_phase_is_exact(vae):
    fr = smooth_episode(17, 1)
    anchors = list(range(3, 17))
    pats = ["rising"] * 7 + ["descending"] * 6 + ["plateau"]
    cw, fw = encode_windows(vae, fr, anchors, pats, "window")
    ce, fe = encode_windows(vae, fr, anchors, pats, "episode")
    assert ce.shape == cw.shape and fe.shape == fw.shape
    # rising phase groups: anchors ≡ r (mod 4), the smallest anchor of each group is exact
    for first in (3, 4, 5, 6):
        assert torch.allclose(ce[first - 3], cw[first - 3], atol=1e-5)
        assert torch.allclose(fe[first - 3], fw[first - 3], atol=1e-5)
    assert torch.allclose(ce[-1], cw[-1], atol=1e-5)  # plateau falls back to window mode
    # later windows of a pass see the causal history: different (but finite) latents
    assert not torch.allclose(ce[7 - 3], cw[7 - 3], atol=1e-4)
    assert torch.isfinite(ce).all()
    with pytest.raises(ValueError):
        encode_windows(vae, fr, anchors, pats, "bogus")


def test_cost_model():
    T = 41
    a = list(range(3, T))
    assert vae_frames_cost(T, a, None, "window") == 9 * len(a)
    ep = vae_frames_cost(T, a, None, "episode")
    assert ep == 4 * 9 + sum(max(g) - min(g) for g in [a[i::4] for i in range(4)])
    assert 9 * len(a) / ep > 1.9  # → 9/4 for long episodes
    assert vae_frames_cost(T, a, None, "window", with_future=False) == 5 * len(a)
