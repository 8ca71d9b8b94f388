import json

import pytest
import torch

from curate.models.checkpoint import (build_wvm, load_state_dict_file, load_wan_video, load_wvm,
                                      save_sharded, save_wvm)
from curate.models.configs import get_wvm_config
from curate.models.wan_dit import WanDiT
from curate.models.wvm import WVM


def test_save_load_roundtrip_bit_exact(tmp_path):
    torch.manual_seed(0)
    m = WVM(get_wvm_config("wvm-tiny", head="hlgauss", prefix_p=0.25))
    save_wvm(m, tmp_path / "ck")
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == ["config.json", "model.safetensors"]
    m2 = load_wvm(tmp_path / "ck")
    assert m2.cfg == m.cfg
    a, b = m.state_dict(), m2.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    cur = torch.randn(1, 48, 1, 4, 4)
    text = torch.randn(1, 3, 64)
    p = torch.tensor([0.3])
    assert torch.equal(m.predict_values(cur, text, None, p), m2.predict_values(cur, text, None, p))


def test_sharded_wan_layout_loads_strictly(tmp_path):
    cfg = get_wvm_config("wvm-tiny", video_init="wan")
    torch.manual_seed(1)
    wan = WanDiT(cfg.video)         # stands in for the official checkpoint, same key names
    sd = wan.state_dict()
    assert "blocks.0.self_attn.norm_q.weight" in sd and "head.modulation" in sd
    assert "text_embedding.2.weight" in sd and "time_projection.1.weight" in sd
    save_sharded(sd, tmp_path / "wan", max_shard_bytes=100_000)
    files = sorted(p.name for p in (tmp_path / "wan").iterdir())
    n = len(files) - 1
    assert n >= 2 and f"diffusion_pytorch_model-00001-of-{n:05d}.safetensors" in files
    index = json.loads((tmp_path / "wan" / "diffusion_pytorch_model.safetensors.index.json").read_text())
    assert set(index["weight_map"]) == set(sd)
    m = build_wvm(cfg, tmp_path / "wan")
    got = m.video.state_dict()
    assert all(torch.equal(got[k], sd[k]) for k in sd)
    # strictness: an extra or a missing key fails
    bad = dict(sd)
    bad["blocks.0.extra"] = torch.zeros(1)
    save_sharded(bad, tmp_path / "bad")
    with pytest.raises(RuntimeError):
        load_wan_video(WVM(cfg), tmp_path / "bad")


def test_pth_is_weights_only(tmp_path):
    sd = {"a": torch.arange(3.0)}
    torch.save(sd, tmp_path / "x.pth")
    assert torch.equal(load_state_dict_file(tmp_path / "x.pth")["a"], sd["a"])

    class Evil:
        def __reduce__(self):
            return (print, ("pickle ran",))
    torch.save({"a": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(Exception):
        load_state_dict_file(tmp_path / "evil.pth")


def test_loaded_params_are_trainable_and_frozen_flag_survives(tmp_path):
    m = WVM(get_wvm_config("wvm-tiny"))
    m.freeze_video(True)
    save_wvm(m, tmp_path / "f")
    m2 = load_wvm(tmp_path / "f")
    assert all(not p.requires_grad for p in m2.video.parameters())
    assert all(p.requires_grad for p in m2.value.parameters())
