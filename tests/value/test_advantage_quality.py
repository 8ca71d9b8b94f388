import numpy as np
import pytest

from curate.value.advantage import (awr_weights, chunk_delta, filter_weights, top_fraction_threshold,
                                    weighted_bc_loss)
from curate.value.quality import detect_segments, episode_quality, spearman


def test_chunk_delta_clamps_at_the_end():
    v = np.array([0.0, 0.1, 0.3, 0.2, 0.5])
    assert chunk_delta(v, 3).tolist() == pytest.approx([0.3, 0.1, 0.2, 0.3, 0.0])
    assert chunk_delta(v, 1).tolist() == [0, 0, 0, 0, 0]


def test_top_fraction_keeps_that_fraction():
    d = np.random.default_rng(0).normal(size=10001)
    k = top_fraction_threshold(d, 0.7)
    assert (d >= k).mean() == pytest.approx(0.7, abs=1e-4)
    assert top_fraction_threshold(np.array([1.0, 2.0, 3.0]), 1.0) == 1.0


def test_weights():
    d = np.array([-0.1, 0.0, 0.05, 0.2])
    assert filter_weights(d, 0.0).tolist() == [0, 1, 1, 1]
    w = awr_weights(d, tau=10, clip=2.0)
    assert w.tolist() == pytest.approx([np.exp(-1), 1.0, np.exp(0.5), 2.0], rel=1e-6)
    assert weighted_bc_loss(np.array([1.0, 3.0]), np.array([1.0, 0.0])) == pytest.approx(1.0, rel=1e-5)
    assert weighted_bc_loss(np.array([1.0, 3.0]), np.array([2.0, 2.0]), renormalise=True) == pytest.approx(2.0, rel=1e-5)


def test_spearman_undefined_for_constant():
    assert np.isnan(spearman(np.ones(5), np.arange(5)))
    assert spearman(np.arange(5), np.arange(5)) == pytest.approx(1.0)
    assert spearman(-np.arange(5.0), np.arange(5)) == pytest.approx(-1.0)
    assert spearman(np.array([1, 2, 2, 3.0]), np.arange(4)) == pytest.approx(0.9486832980505138)


def _curve(T, flat=None, drop=None):
    v = np.linspace(0, 1, T)
    if flat:
        s, e = flat
        v = np.concatenate([v[: s + 1], np.full(e - s, v[s]), np.linspace(v[s], 1, T - e)[1:]])[:T]
    if drop:
        s, e = drop
        v[s: e + 1] = np.linspace(v[s], v[s] - 0.3, e - s + 1)
        v[e + 1:] = np.linspace(v[e], 1, T - e)[1:]
    return v


def test_detects_hesitation_and_retry():
    segs = detect_segments(_curve(40, flat=(10, 20)))
    hes = [g for g in segs if g.type == "hesitation"]
    assert len(hes) == 1 and abs(hes[0].start - 10) <= 2 and abs(hes[0].end - 20) <= 2
    assert not [g for g in segs if g.type == "retry"]
    segs = detect_segments(_curve(40, drop=(15, 22)))
    ret = [g for g in segs if g.type == "retry"]
    assert len(ret) == 1 and abs(ret[0].start - 15) <= 2 and abs(ret[0].end - 22) <= 2
    assert ret[0].confidence == pytest.approx(1.0)
    assert detect_segments(np.linspace(0, 1, 30)) == []


def test_episode_quality_orders_good_above_bad():
    good = episode_quality(np.linspace(0, 1, 40))
    bad = episode_quality(_curve(40, drop=(10, 25)))
    assert good["quality"] > bad["quality"]
    assert good["monotonicity"] == pytest.approx(1.0) and good["n_regressions"] == 0
    assert bad["n_regressions"] == 1 and bad["regression_frames"] > 10
    assert good["success_estimate"] and not episode_quality(np.linspace(0, 0.4, 20))["success_estimate"]
