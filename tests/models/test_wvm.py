import dataclasses

import pytest
import torch

from curate.models.configs import get_wvm_config
from curate.models.heads import hlgauss_targets
from curate.models.wvm import WVM, mot_mask


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    m = WVM(get_wvm_config("wvm-tiny", **kw))
    # the value head and the Wan head are zero-initialised; give them weights so that the
    # outputs actually depend on the inputs in the equality tests below
    with torch.no_grad():
        for p in (m.value.head.head.weight, m.video.head.head.weight):
            p.normal_(0, 0.5)
    return m.eval()


def _inputs(B=2, hw=4, seed=1, dim=64, h=4):
    g = torch.Generator().manual_seed(seed)
    cur = torch.randn(B, 48, 1, hw, hw, generator=g)
    fut = torch.randn(B, 48, 1, hw, hw, generator=g)
    text = torch.randn(B, 6, dim, generator=g)
    lens = torch.tensor([6, 3][:B])
    value_in = torch.randn(B, h + 1, generator=g)
    t_value = torch.cat([torch.zeros(B, 1), torch.rand(B, h, generator=g) * 1000], 1)
    t_fut = torch.rand(B, generator=g) * 1000
    return cur, fut, text, lens, value_in, t_value, t_fut


def test_mask_layout():
    m = mot_mask(2, 3, 2)
    assert m[:2, :2].all() and not m[:2, 2:].any()              # cur -> cur only
    assert m[2:5, :5].all() and not m[2:5, 5:].any()            # fut -> cur + fut
    assert m[5:, :2].all() and not m[5:, 2:5].any() and m[5:, 5:].all()  # value -> cur + value


@pytest.mark.parametrize("impl", ["split", "joint"])
def test_video_stream_ignores_value_tokens(impl):
    m = _model(attn_impl=impl)
    cur, fut, text, lens, vin, tv, tf = _inputs()
    with torch.no_grad():
        a = m(cur, text, lens, vin, tv, fut, tf)
        b = m(cur, text, lens, None, None, fut, tf)
    if impl == "split":   # bit-identical
        assert torch.equal(a["video"], b["video"]) and torch.equal(a["cur_tokens"], b["cur_tokens"])
    else:                 # one masked SDPA: equal up to summation order
        torch.testing.assert_close(a["video"], b["video"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("impl", ["split", "joint"])
def test_value_ignores_future(impl):
    m = _model(attn_impl=impl)
    cur, fut, text, lens, vin, tv, tf = _inputs()
    with torch.no_grad():
        a = m(cur, text, lens, vin, tv, fut, tf)["value"]
        b = m(cur, text, lens, vin, tv, fut * 3 + 1, tf * 0.1)["value"]
        c = m(cur, text, lens, vin, tv, None, None)["value"]
        d = m(cur * 1.1, text, lens, vin, tv, fut, tf)["value"]
    if impl == "split":
        assert torch.equal(a, b)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)
    assert (a - d).abs().max() > 1e-4          # but it does read the current latent


def test_split_equals_joint():
    m = _model()
    cur, fut, text, lens, vin, tv, tf = _inputs()
    with torch.no_grad():
        a = m(cur, text, lens, vin, tv, fut, tf)
        m.cfg = dataclasses.replace(m.cfg, attn_impl="joint")
        b = m(cur, text, lens, vin, tv, fut, tf)
    torch.testing.assert_close(a["value"], b["value"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a["video"], b["video"], atol=1e-5, rtol=1e-5)


def test_cache_matches_full_forward():
    m = _model()
    cur, fut, text, lens, vin, tv, tf = _inputs()
    with torch.no_grad():
        full = m(cur, text, lens, vin, tv, fut, tf)["value"]
        cache = m.build_cache(cur, text, lens)
        cached = m.value_forward(cache, vin, tv)
        cached2 = m.value_forward(cache.repeat(3), vin.repeat_interleave(3, 0), tv.repeat_interleave(3, 0))
    torch.testing.assert_close(cached, full, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached2[::3], full, atol=1e-5, rtol=1e-5)


def test_text_padding_is_ignored():
    m = _model()
    cur, fut, text, lens, vin, tv, tf = _inputs()
    junk = text.clone()
    junk[1, 3:] = 100.0                       # beyond text_lens[1] = 3
    with torch.no_grad():
        a = m(cur, text, lens, vin, tv)["value"]
        b = m(cur, junk, lens, vin, tv)["value"]
    assert torch.equal(a, b)


@pytest.mark.parametrize("head", ["flow", "hlgauss"])
def test_predict_values_shapes_and_determinism(head):
    m = _model(head=head)
    cur, fut, text, lens, vin, tv, tf = _inputs()
    prefix = torch.tensor([0.1, 0.5])
    y1 = m.predict_values(cur, text, lens, prefix, steps=3, samples=2, generator=torch.Generator().manual_seed(0))
    y2 = m.predict_values(cur, text, lens, prefix, steps=3, samples=2, generator=torch.Generator().manual_seed(0))
    assert y1.shape == (2, 2, 4) and torch.equal(y1, y2)
    yc = m.predict_values(cur, text, lens, prefix, samples=2, clamp=True)
    assert yc.min() >= 0 and yc.max() <= 1
    if head == "hlgauss":
        assert y1.min() >= 0 and y1.max() <= 1


def test_training_loss_backward_and_switches():
    m = _model()
    m.train()
    cur, fut, text, lens, *_ = _inputs(B=3 if False else 2)
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5), text=text, text_lens=lens)
    out = m.training_loss(batch, generator=torch.Generator().manual_seed(0))
    assert set(out) == {"loss", "value_loss", "video_loss"} and out["video_loss"] > 0
    out["loss"].backward()
    assert m.video.blocks[0].self_attn.q.weight.grad is not None
    assert m.value.blocks[-1].ffn[2].weight.grad is not None
    # lambda = 0: no video loss
    out0 = m.training_loss(batch, lam=0.0)
    assert out0["video_loss"] == 0 and torch.equal(out0["loss"], out0["value_loss"])
    # frozen video stream: no grads reach it, future tokens skipped
    m.zero_grad(set_to_none=True)
    m.freeze_video(True)
    m.training_loss(batch)["loss"].backward()
    assert all(p.grad is None for p in m.video.parameters())
    assert m.value.blocks[0].self_attn.q.weight.grad is not None


def test_prefix_keep_start_never_randomizes_exact_prefixes():
    """With p = 1 every prefix is replaced by U[0,1] — except, under prefix_keep_start, those
    marked exact (the prefix frame precedes the episode): their loss is the p = 0 loss."""
    cur, fut, text, lens, *_ = _inputs()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5, generator=torch.Generator().manual_seed(3)), text=text,
                 text_lens=lens, prefix_exact=torch.tensor([True, True]))
    loss = lambda m, p: m.training_loss(batch, generator=torch.Generator().manual_seed(0), prefix_p=p)["loss"]
    m, plain = _model(prefix_keep_start=True).eval(), _model(prefix_keep_start=False).eval()
    clean = loss(plain, 1e-12)  # p > 0 draws the same random numbers, but swaps nothing
    assert torch.allclose(loss(m, 1.0), clean)
    assert not torch.allclose(loss(plain, 1.0), clean)


def test_grad_checkpointing_same_grads():
    cur, fut, text, lens, *_ = _inputs()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5, generator=torch.Generator().manual_seed(3)), text=text, text_lens=lens)
    grads = []
    for gc in (False, True):
        m = _model(grad_checkpointing=gc).train()
        m.training_loss(batch, generator=torch.Generator().manual_seed(0))["loss"].backward()
        grads.append(torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1], atol=1e-6, rtol=1e-5)


def _eval_value_loss(m, batch, head, n=8):
    tot = 0.0
    with torch.no_grad():
        for i in range(n):
            v = m.training_loss(batch, generator=torch.Generator().manual_seed(1000 + i), lam=0.0, prefix_p=0.0)["value_loss"]
            if head == "hlgauss":   # cross-entropy minus the targets' entropy = KL (can reach 0)
                p = hlgauss_targets(batch["values"][:, 1:], m.cfg.n_bins)
                v = v + (p * p.clamp_min(1e-12).log()).sum(-1).mean()
            tot += float(v)
    return tot / n


@pytest.mark.parametrize("head", ["flow", "hlgauss"])
def test_overfits_handful_of_windows(head):
    torch.manual_seed(0)
    # logit-normal tau keeps the (noisy) flow objective in its well-conditioned mid range, so
    # a few hundred steps suffice; the default 'uniform' needs more steps to show the 10x.
    m = WVM(get_wvm_config("wvm-tiny", head=head, tau_sampling="logit_normal"))
    g = torch.Generator().manual_seed(5)
    B = 4
    batch = dict(cur=torch.randn(B, 48, 1, 4, 4, generator=g), fut=torch.randn(B, 48, 1, 4, 4, generator=g),
                 values=torch.sort(torch.rand(B, 5, generator=g), 1).values,
                 text=torch.randn(B, 4, 64, generator=g), text_lens=torch.full((B,), 4))
    before = _eval_value_loss(m, batch, head)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    m.train()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)           # tiny matmuls: threads only add contention
    for step in range(150 if head == "flow" else 80):
        out = m.training_loss(batch, generator=torch.Generator().manual_seed(step), lam=0.0, prefix_p=0.0)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    torch.set_num_threads(threads)
    m.eval()
    after = _eval_value_loss(m, batch, head)
    assert after * 10 <= before, (before, after)


def test_5b_param_counts_on_meta():
    with torch.device("meta"):
        m = WVM(get_wvm_config("wvm-5b"))
    n = m.num_params()
    assert n["video"] == 4_999_787_712        # Wan2.2-TI2V-5B DiT
    assert 0.6e9 <= n["value"] <= 0.7e9       # 666,075,137


def test_bf16_weights_and_autocast_run():
    m = WVM(get_wvm_config("wvm-tiny", bf16=True)).to(torch.bfloat16).train()
    cur, fut, text, lens, *_ = _inputs()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5), text=text, text_lens=lens)
    out = m.training_loss(batch)
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and m.value.blocks[0].ffn[0].weight.grad.dtype == torch.bfloat16
    y = m.predict_values(cur, text, lens, torch.rand(2), samples=2)
    assert y.shape == (2, 2, 4) and torch.isfinite(y).all()


def test_current_stream_equals_plain_wan_dit_on_current_latent():
    """With no future tokens the WVM video stream is exactly the Wan DiT run on the current
    latent at t = 0 (the DiT itself is checked against diffusers in test_dit.py)."""
    m = _model()
    cur, fut, text, lens, *_ = _inputs()
    with torch.no_grad():
        tok = m(cur, text, lens)["cur_tokens"]
        e, _ = m.video.embed_time(torch.zeros(tok.shape[:2]))
        ours = m.video.unpatchify(m.video.head(tok, e).float(), (1, 2, 2))
        ref = m.video(cur, torch.zeros(2), m._mask_text(text, lens))
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=1e-6)


def test_small_presets_share_text_dim():
    from curate.models.configs import get_text_config
    d = get_text_config("text-tiny").d_model
    assert get_wvm_config("wvm-tiny").video.text_dim == d == get_wvm_config("wvm-small").video.text_dim
    assert get_wvm_config("wvm-5b").video.text_dim == get_text_config("umt5-xxl").d_model == 4096


def test_arch_overrides_resize_the_preset(tmp_path):
    from curate.models.checkpoint import load_wvm, save_wvm

    cfg = get_wvm_config("wvm-tiny", {"value_dim": 48, "video": {"patch_size": [1, 1, 1], "dim": 64}}, lam=0.0)
    base = get_wvm_config("wvm-tiny")
    assert (cfg.value_dim, cfg.video.dim, cfg.video.patch_size, cfg.lam) == (48, 64, (1, 1, 1), 0.0)
    assert cfg.video.ffn_dim == base.video.ffn_dim and cfg.value_ffn_dim == base.value_ffn_dim
    torch.manual_seed(0)
    m = WVM(cfg).eval()
    assert m.video.patch_embedding.weight.shape == (64, 48, 1, 1, 1)
    cur, fut, text, lens, value_in, t_value, t_fut = _inputs()
    out = m(cur, text, lens, value_in, t_value, fut, t_fut)
    assert out["cur_tokens"].shape == (2, 16, 64)            # 4x4 latent, one token per position
    assert out["value"].shape == (2, 5, 1) and out["video"].shape == fut.shape
    save_wvm(m, tmp_path / "ck")
    m2 = load_wvm(tmp_path / "ck").eval()
    assert m2.cfg == cfg
    torch.testing.assert_close(m2(cur, text, lens, value_in, t_value)["value"], m(cur, text, lens, value_in, t_value)["value"])
    with pytest.raises(KeyError, match="DiTConfig.*'depth'"):
        get_wvm_config("wvm-tiny", {"video": {"depth": 3}})
    with pytest.raises(KeyError, match="WVMConfig.*'width'"):
        get_wvm_config("wvm-tiny", {"width": 3})


def test_prefix_noise_perturbs_only_kept_prefixes():
    """prefix_noise adds N(0, s²) to the prefixes left as they are: not to the randomized ones
    (p = 1) nor, under prefix_keep_start, to the exact ones at the episode start."""
    cur, fut, text, lens, *_ = _inputs()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5, generator=torch.Generator().manual_seed(3)), text=text,
                 text_lens=lens, prefix_exact=torch.tensor([False, False]))
    loss = lambda m, p: m.training_loss(batch, generator=torch.Generator().manual_seed(0), prefix_p=p)["loss"]
    noisy, plain = _model(prefix_noise=0.2, prefix_keep_start=True).eval(), _model(prefix_keep_start=True).eval()
    assert not torch.allclose(loss(noisy, 0.0), loss(plain, 0.0))
    assert torch.allclose(loss(noisy, 1.0), loss(plain, 1.0))
    batch["prefix_exact"] = torch.tensor([True, True])
    assert torch.allclose(loss(noisy, 0.0), loss(plain, 0.0))


def _pix(B=2, R=32, seed=3):
    return torch.randint(0, 256, (B, R, R, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_value_pixels_are_read_cached_and_trained():
    """model.arch.value_pixels: the anchor frame's pixel tokens change the values, the cached
    scoring path equals the full forward, gradients reach the stem, and a missing frame is an error."""
    m = _model(value_pixels=True, pixel_grid=2)
    cur, fut, text, lens, vin, tv, tf = _inputs()
    pix = _pix()
    with torch.no_grad():
        full = m(cur, text, lens, vin, tv, fut, tf, pix=pix)["value"]
        other = m(cur, text, lens, vin, tv, fut, tf, pix=pix.flip(1))["value"]
        video_a = m(cur, text, lens, vin, tv, fut, tf, pix=pix)["video"]
        video_b = m(cur, text, lens, None, None, fut, tf)["video"]
        cache = m.build_cache(cur, text, lens, pix=pix)
        cached = m.value_forward(cache, vin, tv)
        cached3 = m.value_forward(cache.repeat(3), vin.repeat_interleave(3, 0), tv.repeat_interleave(3, 0))
    assert full.shape == (2, 5, 1) and cache.pix.shape == (2, 4, m.cfg.value_dim)
    assert not torch.allclose(full, other)                       # the pixels are read
    assert torch.equal(video_a, video_b)                          # the video stream never sees them
    torch.testing.assert_close(cached, full, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached3[::3], full, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="value_pixels"):
        m.build_cache(cur, text, lens)
    m.train()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5), text=text, text_lens=lens, pix=pix)
    m.training_loss(batch, generator=torch.Generator().manual_seed(0))["loss"].backward()
    assert m.value.pixel_stem.cnn[0].weight.grad.abs().sum() > 0
    # without the switch there is no stem and the state dict is the paper's
    assert _model().value.pixel_stem is None and not any("pixel_stem" in k for k in _model().state_dict())


def test_random_shift_translates_with_replicated_edges():
    from curate.models.wvm import random_shift
    from curate.value.augment import shift_frames

    x = _pix(B=4, R=9)
    g = torch.Generator().manual_seed(5)
    d = torch.randint(-2, 3, (4, 2), generator=torch.Generator().manual_seed(5))  # the draws random_shift makes
    y = random_shift(x, 2, g)
    assert y.dtype == torch.uint8 and y.shape == x.shape
    for i in range(4):  # the same translation as the encode-time augmentation of a copy
        want = shift_frames(x[i:i + 1].numpy(), int(d[i, 0]), int(d[i, 1]))[0]
        assert (y[i].numpy() == want).all()
    assert not torch.equal(y, x)


def test_value_video_dropout_hides_the_video_tokens_from_dropped_windows():
    m = _model(value_pixels=True, pixel_grid=2)
    cur, fut, text, lens, vin, tv, tf = _inputs()
    pix = _pix()
    drop = torch.tensor([True, False])
    with torch.no_grad():
        a = m(cur, text, lens, vin, tv, fut, tf, pix=pix, drop_video=drop)
        b = m(cur * 2 + 1, text, lens, vin, tv, fut, tf, pix=pix, drop_video=drop)
        c = m(cur, text, lens, vin, tv, fut, tf, pix=pix)
    torch.testing.assert_close(a["value"][0], b["value"][0])          # the dropped window ignores the video
    assert not torch.allclose(a["value"][1], b["value"][1])            # the other one reads it
    torch.testing.assert_close(a["value"][1], c["value"][1], atol=1e-5, rtol=1e-5)
    assert torch.equal(a["video"], c["video"])                         # the video stream is untouched
    m.cfg = dataclasses.replace(m.cfg, value_video_dropout=0.5)
    m.train()
    batch = dict(cur=cur, fut=fut, values=torch.rand(2, 5), text=text, text_lens=lens, pix=pix)
    out = m.training_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out["loss"])
