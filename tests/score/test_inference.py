"""Inference core (no Ray): chaining, overlap averaging, determinism, batching invariance."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from curate.value.inference import (EpisodeInput, InferenceConfig, ScoringEngine, predict_chunks, score_episode,
                                    score_episodes, window_encoder, window_noise)
from curate.value.windows import OverlapAverager, score_anchors
from tests.score.conftest import smooth_episode, tiny_model, tiny_vae


@pytest.fixture(scope="module")
def mv():
    torch.set_num_threads(1)
    return tiny_model(), tiny_vae()


@pytest.fixture(scope="module")
def eps():
    rng = np.random.default_rng(1)
    return [EpisodeInput(f"ep{i}", smooth_episode(rng, T), torch.randn(int(rng.integers(2, 8)), 64, generator=torch.Generator().manual_seed(i)))
            for i, T in enumerate([7, 2, 11, 5, 9, 1])]


def _run(mv, eps, **kw):
    m, vae = mv
    return {r.key: r for r in score_episodes(m, vae, eps, InferenceConfig(**kw))}


def test_reference_loop_equals_engine(mv, eps):
    """The engine is the plain chained loop of the paper: prefix = current estimate of t-h."""
    m, vae = mv
    enc = window_encoder()
    for ep in eps[:3]:
        T = len(ep.frames)
        avg = OverlapAverager(T)
        for t in score_anchors(T):
            cur = enc(vae, ep.frames, np.array([t]), 4)
            from curate.models.text import pad_embeddings
            text, lens = pad_embeddings([ep.text], m.cfg.video.text_len)
            cache = m.build_cache(cur, text, lens)
            y = predict_chunks(m, cache, torch.tensor([avg.prefix(int(t))]), window_noise(0, ep.key, int(t), 1, 4)[None])
            avg.add(int(t), y[0, 0].double().numpy())
        got = _run(mv, [ep], batch_size=1, block=1)[ep.key]
        assert np.array_equal(got.values, avg.estimate())
        assert got.n_windows == len(score_anchors(T)) and np.isfinite(got.values).all()


def test_teacher_forced_prefix(mv, eps):
    """EpisodeInput.prefix (diagnostics) replaces the chained estimate: window t gets prefix[t-h]
    (0 before the first frame), the rest of the computation unchanged."""
    from dataclasses import replace

    from curate.models.text import pad_embeddings

    m, vae = mv
    ep = eps[2]
    T = len(ep.frames)
    forced = np.random.default_rng(3).uniform(0, 1, T)
    avg = OverlapAverager(T)
    for t in score_anchors(T):
        cur = window_encoder()(vae, ep.frames, np.array([t]), 4)
        text, lens = pad_embeddings([ep.text], m.cfg.video.text_len)
        p = forced[t - 4] if t >= 4 else 0.0
        y = predict_chunks(m, m.build_cache(cur, text, lens), torch.tensor([p], dtype=torch.float32),
                           window_noise(0, ep.key, int(t), 1, 4)[None])
        avg.add(int(t), y[0, 0].double().numpy())
    got = _run(mv, [replace(ep, prefix=forced)], batch_size=1, block=1)[ep.key]
    assert np.array_equal(got.values, avg.estimate())
    assert not np.allclose(got.values, _run(mv, [ep], batch_size=1, block=1)[ep.key].values)


def test_deterministic_and_seeded(mv, eps):
    a = _run(mv, eps, samples=3, steps=2)
    b = _run(mv, eps, samples=3, steps=2)
    c = _run(mv, eps, samples=3, steps=2, seed=1)
    for k in a:
        assert np.array_equal(a[k].values, b[k].values) and np.array_equal(a[k].std, b[k].std)
    assert any(not np.array_equal(a[k].values, c[k].values) for k in a)
    assert all((a[k].std > 0).all() for k in a)  # several samples: a spread


def test_batch_size_invariant_bit_identical(mv, eps):
    one = _run(mv, eps, batch_size=1, samples=2)
    four = _run(mv, eps, batch_size=4, samples=2)
    assert set(one) == set(four) == {e.key for e in eps}
    for k in one:
        assert np.array_equal(one[k].values, four[k].values), k
        assert np.array_equal(one[k].std, four[k].std), k
    # the same episode scored alone or among others, in another order
    alone = _run(mv, [eps[2]], batch_size=1, samples=2)
    rev = _run(mv, eps[::-1], batch_size=3, samples=2)
    assert np.array_equal(alone["ep2"].values, one["ep2"].values)
    assert all(np.array_equal(rev[k].values, one[k].values) for k in one)


def test_fast_mode_matches_exact(mv, eps):
    exact = _run(mv, eps, batch_size=4, samples=2)
    fast = _run(mv, eps, batch_size=4, samples=2, exact=False)
    for k in exact:
        np.testing.assert_allclose(fast[k].values, exact[k].values, atol=1e-5)


def test_score_episode_api(mv, eps):
    m, vae = mv
    ep = eps[0]
    v, s = score_episode(m, vae, ep.frames, ep.text, episode_key=ep.key)
    ref = _run(mv, eps, batch_size=4)[ep.key]
    assert v.shape == s.shape == (len(ep.frames),)
    assert np.array_equal(v, ref.values) and (s == 0).all()
    v2, _ = score_episode(m, vae, ep.frames, ep.text, episode_key=ep.key, stride=3)
    assert v2.shape == v.shape and np.isfinite(v2).all()


def test_noise_independent_of_sample_count():
    a = window_noise(0, "k", 5, 4, 4)
    b = window_noise(0, "k", 5, 2, 4)
    assert torch.equal(a[:2], b) and not torch.equal(a[0], a[1])
    assert not torch.equal(window_noise(0, "k", 6, 1, 4), a[:1])


def test_continuous_batching_refills(mv, eps):
    m, vae = mv
    eng = ScoringEngine(m, vae, InferenceConfig(batch_size=2, block=4))
    order = [r.key for r in eng.run(eps)]
    assert sorted(order) == sorted(e.key for e in eps)
    assert order[0] == "ep1"  # the 2-frame episode finishes first and frees its slot
    assert eng.stats.windows == sum(len(score_anchors(len(e.frames))) for e in eps)
    with pytest.raises(ValueError):
        ScoringEngine(m, vae, InferenceConfig(stride=5))


def test_episode_vae_mode_scores_whole_episodes(mv, eps):
    """encode's 'episode' VAE mode: latents depend on the whole episode's phase groups, so the
    engine encodes each episode in one block; still batch-size invariant."""
    a = _run(mv, eps, batch_size=1, block=2, vae_mode="episode")
    b = _run(mv, eps, batch_size=4, block=8, vae_mode="episode")
    w = _run(mv, eps, batch_size=4, vae_mode="window")
    assert all(np.array_equal(a[k].values, b[k].values) for k in a)
    assert any(not np.array_equal(a[k].values, w[k].values) for k in a if len(a[k].values) > 5)


@pytest.mark.parametrize("exact", [True, False])
def test_text_kv_cache_equals_uncached(mv, eps, exact):
    """The per-task text K/V cache (one row, broadcast over windows) gives the values of the
    path that recomputes the text keys/values for every window, and computes them once per task."""
    m, vae = mv
    same = [EpisodeInput(f"dup{i}", e.frames, eps[0].text) for i, e in enumerate(eps[:3])]  # one task, 3 episodes
    kw = dict(batch_size=3, block=3, samples=2, exact=exact)
    cached = _run(mv, eps + same, **kw)
    plain = _run(mv, eps + same, text_cache=False, **kw)
    for k in plain:
        np.testing.assert_allclose(cached[k].values, plain[k].values, rtol=0, atol=1e-6)
        np.testing.assert_allclose(cached[k].std, plain[k].std, rtol=0, atol=1e-6)
    eng = ScoringEngine(m, vae, InferenceConfig(**kw))
    list(eng.run(eps + same))
    assert eng.stats.text_calls == len(eps)  # the three 'dup' episodes reuse eps[0]'s keys/values
    assert eng.stats.video_calls > eng.stats.text_calls


@pytest.mark.parametrize("batch_size,exact", [(1, True), (3, False)])
def test_pixel_model_reads_each_windows_anchor_frame(eps, batch_size, exact):
    """model.arch.value_pixels: the engine gives window t the frame o[t] (what encode stores),
    in exact and in fast mode; the reference is the plain chained loop with pix = frames[t]
    (and with the frame before it, o[t-1], the values differ: the pixels are read)."""
    from curate.models.text import pad_embeddings

    m, vae = tiny_model(value_pixels=True, pixel_grid=2), tiny_vae()
    enc = window_encoder()

    def reference(ep, lag):
        avg = OverlapAverager(len(ep.frames))
        text, lens = pad_embeddings([ep.text], m.cfg.video.text_len)
        for t in score_anchors(len(ep.frames)):
            pix = torch.from_numpy(ep.frames[[max(int(t) - lag, 0)]])
            cache = m.build_cache(enc(vae, ep.frames, np.array([t]), 4), text, lens, pix=pix)
            y = predict_chunks(m, cache, torch.tensor([avg.prefix(int(t))]), window_noise(0, ep.key, int(t), 1, 4)[None])
            avg.add(int(t), y[0, 0].double().numpy())
        return avg.estimate()

    got = {r.key: r for r in score_episodes(m, vae, eps[:3], InferenceConfig(batch_size=batch_size, exact=exact))}
    for ep in eps[:3]:
        np.testing.assert_allclose(got[ep.key].values, reference(ep, 0), atol=1e-5)
    assert not np.allclose(got[eps[2].key].values, reference(eps[2], 1), atol=1e-4)
