"""The filter rule classes (curate/stages/filter_rules.py) and the dropped-run grouping, as pure
functions over small arrays: keep / weight / reason per row, κ over the selected rows only."""
from __future__ import annotations

import numpy as np
import pytest

from curate.stages.filter import FilterConfig
from curate.stages.filter_dropped import SHORT, dropped_runs
from curate.stages.filter_rules import (AWR, BELOW, KEPT, NOT_FINITE, REGISTRY, RULES, Binary, EpisodeQuality,
                                        TopFraction, make_rule)

NAN = float("nan")


def test_registry_holds_every_rule_by_its_recipe_name():
    assert RULES == ("top", "binary", "awr", "episodes")
    assert REGISTRY == {"top": TopFraction, "binary": Binary, "awr": AWR, "episodes": EpisodeQuality}
    assert isinstance(make_rule(FilterConfig(rule="episodes")), EpisodeQuality)
    assert FilterConfig(rule="awr").resolved_mode() == "weights"  # weights-only from the class


def test_top_fraction_one_kappa_over_the_selected_rows_nan_never_kept():
    delta = np.array([0.5, 0.1, NAN, 0.3, -0.2, 0.9, 5.0])
    sel = np.array([True, True, True, True, True, True, False])  # the last row's dataset is not selected
    d = TopFraction(FilterConfig(top=0.5)).decide(delta, sel)
    # finite selected Δ: 0.5 0.1 0.3 -0.2 0.9 → top half (ceil 2.5 = 3 values) ≥ 0.3
    assert d.kappa == pytest.approx(0.3) and d.threshold == d.kappa and d.kappa_episodes is None
    assert d.keep.tolist() == [True, False, False, True, False, True, True]
    assert d.weight.dtype == np.float32 and d.weight.tolist() == [1, 0, 0, 1, 0, 1, 1]
    assert d.code.tolist() == [KEPT, BELOW, NOT_FINITE, KEPT, BELOW, KEPT, KEPT]
    np.testing.assert_array_equal(d.value, delta)
    rule = TopFraction(FilterConfig(top=0.5))
    assert rule.reason(BELOW) == "delta_below_kappa" and rule.reason(NOT_FINITE) == "delta_not_finite"
    assert rule.report_params() == {"top": 0.5, "tau": None, "clip": None}


def test_binary_keeps_nonnegative_delta():
    delta = np.array([0.0, -1e-9, 0.2, NAN])
    d = Binary(FilterConfig(rule="binary")).decide(delta, np.ones(4, bool))
    assert d.kappa == 0.0
    assert d.keep.tolist() == [True, False, True, False]
    assert d.code.tolist() == [KEPT, BELOW, KEPT, NOT_FINITE]
    assert Binary(FilterConfig(rule="binary")).report_params() == {"top": None, "tau": None, "clip": None}


def test_awr_weights_only_nan_weighs_one_nothing_dropped():
    delta = np.array([0.0, 0.05, -0.1, 1.0, NAN])
    rule = AWR(FilterConfig(rule="awr", tau=10.0, clip=2.0))
    d = rule.decide(delta, np.ones(5, bool))
    np.testing.assert_allclose(d.weight, [1.0, np.exp(0.5), np.exp(-1.0), 2.0, 1.0], rtol=1e-6)
    assert d.keep.all() and (d.code == KEPT).all() and d.kappa is None and d.threshold is None
    assert rule.weights_only and rule.continuous
    assert rule.report_params() == {"top": None, "tau": 10.0, "clip": 2.0}


def test_episode_quality_top_fraction_and_min_quality():
    quality = np.array([0.9, 0.2, NAN, 0.6])  # 4 episodes
    row_ep = np.array([0, 0, 1, 1, 1, 2, 3, 3])
    delta = np.zeros(8)
    sel = np.ones(8, bool)
    ep_sel = np.array([True, True, True, True])
    d = EpisodeQuality(FilterConfig(rule="episodes", top=0.5)).decide(delta, sel, row_ep, quality, ep_sel)
    assert d.kappa_episodes == pytest.approx(0.6) and d.kappa is None and d.threshold == d.kappa_episodes
    assert d.keep.tolist() == [True, True, False, False, False, False, True, True]
    assert d.code.tolist() == [KEPT, KEPT, BELOW, BELOW, BELOW, NOT_FINITE, KEPT, KEPT]
    np.testing.assert_array_equal(d.value, quality[row_ep])
    d2 = EpisodeQuality(FilterConfig(rule="episodes", min_quality=0.1)).decide(delta, sel, row_ep, quality, ep_sel)
    assert d2.kappa_episodes == 0.1 and d2.keep.tolist() == [True] * 5 + [False] + [True] * 2
    r = EpisodeQuality(FilterConfig(rule="episodes", min_quality=0.1))
    assert r.reason(BELOW) == "quality_below_kappa" and r.report_params()["top"] is None
    # κ only over the selected episodes: top=1 keeps every selected one, so κ = the lowest selected quality
    r1 = EpisodeQuality(FilterConfig(rule="episodes", top=1.0))
    assert r1.decide(delta, sel, row_ep, quality, ep_sel).kappa_episodes == pytest.approx(0.2)
    d3 = r1.decide(delta, sel, row_ep, quality, np.array([True, False, True, True]))
    assert d3.kappa_episodes == pytest.approx(0.6)


def test_dropped_runs_split_by_episode_and_reason():
    row_e = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
    code = np.array([BELOW, BELOW, KEPT, SHORT, SHORT, NOT_FINITE, BELOW, KEPT, KEPT])
    a, b = dropped_runs(row_e, code)
    assert list(zip(a.tolist(), b.tolist())) == [(0, 2), (3, 4), (4, 5), (5, 6), (6, 7)]
    a, b = dropped_runs(np.zeros(0, np.int64), np.zeros(0, np.int8))
    assert len(a) == len(b) == 0
