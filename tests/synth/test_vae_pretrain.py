"""The small VAE pretraining (curate.synth.vae_pretrain) and how its weights enter a run."""
from __future__ import annotations

import json

import torch
from safetensors.torch import load_file

from curate.models.configs import get_vae_config
from curate.models.wan_vae import WanVAE
from curate.synth.vae_pretrain import motion_weights, pretrain_vae
from curate.textstore import load_vae, save_vae


def test_pretrain_writes_loadable_trained_weights_and_provenance(tmp_path):
    out = pretrain_vae(tmp_path / "vae.safetensors", episodes=3, seed=2, resolution=32, steps=6, batch=2, crop=16,
                       warmup=2, threads=1, log=lambda s: None)
    sd = load_file(out)
    assert all(v.dtype == torch.bfloat16 for v in sd.values())
    vae = WanVAE.from_pretrained(out, get_vae_config("vae-small"))  # strict: every key of vae-small
    torch.manual_seed(2)
    init = WanVAE(get_vae_config("vae-small")).state_dict()  # what the run started from
    assert any(not torch.equal(init[k].to(torch.bfloat16), v) for k, v in sd.items())
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["steps"] == 6 and len(info["curve"]) == 6 and info["episodes"] == 3
    x = torch.rand(1, 3, 5, 32, 32) * 2 - 1
    assert vae.encode(x).shape == (1, 48, 2, 2, 2)


def test_pretrain_is_deterministic_for_seed(tmp_path):
    kw = dict(episodes=2, seed=4, resolution=32, steps=2, batch=2, crop=16, warmup=1, threads=1, log=lambda s: None)
    a = load_file(pretrain_vae(tmp_path / "a.safetensors", **kw))
    b = load_file(pretrain_vae(tmp_path / "b.safetensors", **kw))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_small_vae_weights_are_copied_into_the_encode_folder(tmp_path):
    src = pretrain_vae(tmp_path / "w.safetensors", episodes=2, seed=1, resolution=32, steps=1, batch=1, crop=16,
                       warmup=1, threads=1, log=lambda s: None)
    info = save_vae(tmp_path / "enc" / "vae", {"vae": "vae-small", "vae_path": str(src)}, 0, "window")
    assert info["weights"] == "model.safetensors" and info["weights_path"] == str(src.resolve())
    src.unlink()  # the folder no longer depends on where the weights came from
    vae, cfg = load_vae(tmp_path / "enc" / "vae")
    assert cfg["weights_sha256"] == info["weights_sha256"]
    assert torch.equal(vae.state_dict()["conv1.weight"], load_file(tmp_path / "enc" / "vae" / "model.safetensors")["conv1.weight"].float())


def test_motion_weights_up_weight_moving_pixels_only():
    x = torch.zeros(1, 3, 5, 8, 8)
    x[0, :, 2, 3, 4] = 1.0  # one pixel lights up in one frame
    w = motion_weights(x, 10.0)
    assert w.shape == (1, 1, 5, 8, 8)
    assert torch.all(w[0, 0, :, 0, 0] == 1.0)          # static pixel: weight 1
    assert w[0, 0, 2, 3, 4] > w[0, 0, 0, 3, 4] > 1.0   # the moving pixel, most where it changed
