import math

import numpy as np
import pytest

from curate.value.labels import control_points, gt_curve
from curate.value.metrics import (MissingDataError, expert_voc, hesitation_rmse, linear_baseline,
                                  paired_difference, rankdata, retry_voc, score_trajectory, spearman, summarize)


def test_gt_expert_and_hesitation_plateau():
    np.testing.assert_allclose(gt_curve("expert", None, None, 5), [0, 0.25, 0.5, 0.75, 1])
    g = gt_curve("hesitation", 4, 8, 15)       # x = 4, v_m = v_n = 4 / (14 - 4) = 0.4
    np.testing.assert_allclose(g[:5], [0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(g[4:9], [0.4] * 5)
    np.testing.assert_allclose(g[8:], 0.4 + 0.1 * np.arange(7))
    assert g[-1] == 1.0


def test_gt_retry_v_branch():                    # n <= 2m: symmetric V, |slope| = 1/(T-2x)
    g = gt_curve("retry", 6, 9, 20)               # x = 3, T-2x = 14
    assert g[6] == pytest.approx(6 / 14) and g[9] == pytest.approx(3 / 14)
    np.testing.assert_allclose(g[6:10], [6 / 14, 5 / 14, 4 / 14, 3 / 14])
    np.testing.assert_allclose(g[:7], np.arange(7) / 14)
    np.testing.assert_allclose(g[9:], 3 / 14 + (11 / 14) * np.arange(11) / 10)


def test_gt_retry_clamped_branch():              # n > 2m: v_n = max(0, (m-x)/(T-2x)) = 0
    g = gt_curve("retry", 3, 8, 20)               # x = 5, T-2x = 10, v_m = 0.3, (m-x)/(T-2x) = -0.2
    assert control_points("retry", 3, 8, 20) == [(0, 0), (3, 0.3), (8, 0.0), (19, 1)]
    np.testing.assert_allclose(g[3:9], [0.3, 0.24, 0.18, 0.12, 0.06, 0.0], atol=1e-12)
    np.testing.assert_allclose(g[8:], np.arange(12) / 11)


def test_gt_rejects_bad_annotations():
    for args in [("retry", 0, 4, 10), ("retry", 5, 5, 10), ("hesitation", 3, 9, 10), ("retry", None, 4, 10),
                 ("bogus", 1, 2, 10)]:
        with pytest.raises(ValueError):
            gt_curve(*args)


def test_rankdata_and_spearman_ties():
    np.testing.assert_allclose(rankdata([3, 1, 2, 2]), [4, 1, 2.5, 2.5])
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(4.5 / math.sqrt(22.5))   # 0.948683
    assert spearman([1, 2, 3], [3, 2, 1]) == -1.0
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3])) and math.isnan(spearman([1, 2, 3], [5, 5, 5]))
    assert math.isnan(spearman([1], [1]))


def test_exact_gt_is_perfect():
    assert hesitation_rmse(gt_curve("hesitation", 4, 8, 15), 4, 8, 15) == 0.0
    assert retry_voc(gt_curve("retry", 6, 9, 20), 6, 9, 20) == pytest.approx(1.0)
    assert retry_voc(gt_curve("retry", 3, 8, 20), 3, 8, 20) == pytest.approx(1.0)
    assert expert_voc(gt_curve("expert", None, None, 30), 30) == pytest.approx(1.0)


def test_linear_prediction():
    # retry window: linear rises while GT falls -> -1
    assert retry_voc(linear_baseline(20), 6, 9, 20) == pytest.approx(-1.0)
    assert expert_voc(linear_baseline(30), 30) == pytest.approx(1.0)
    # hesitation: t/14 on t=4..8 vs 0.4 -> sqrt(mean([-.114286,-.042857,.028571,.1,.171429]^2))
    assert hesitation_rmse(linear_baseline(15), 4, 8, 15) == pytest.approx(0.104978, abs=1e-6)


def test_constant_prediction_is_undefined():
    assert math.isnan(retry_voc(np.full(20, 0.5), 6, 9, 20))
    assert math.isnan(expert_voc(np.full(30, 0.2), 30))
    r = score_trajectory("retry", 6, 9, 20, np.full(20, 0.5))
    assert r["metric"] == "retry_voc" and math.isnan(r["value"])
    assert summarize([1.0, math.nan, 0.0]) == {"mean": 0.5, "n": 2, "undefined": 1}
    assert summarize([math.nan]) == {"mean": None, "n": 0, "undefined": 1}
    # a constant prediction still has a well-defined RMSE
    assert hesitation_rmse(np.full(15, 0.4), 4, 8, 15) == 0.0


def test_coarse_frames_and_missing():
    g = gt_curve("retry", 6, 9, 20)
    fr = np.array([0, 6, 8, 9, 19])
    r = score_trajectory("retry", 6, 9, 20, g[fr], frames=fr)
    assert r == {"metric": "retry_voc", "value": pytest.approx(1.0), "frames_used": 3, "frames_annotated": 4}
    with pytest.raises(MissingDataError, match=r"episode 7.*\[6, 9\]"):
        score_trajectory("retry", 6, 9, 20, [0.1, 0.2], frames=[0, 19], what="episode 7")
    with pytest.raises(MissingDataError, match="expected 20 values"):
        retry_voc(np.zeros(10), 6, 9, 20)
    with pytest.raises(ValueError, match="outside"):
        expert_voc([0, 1], 5, frames=[0, 7])


def test_paired_difference_interval_and_wins():
    rng = np.random.default_rng(0)
    b = rng.uniform(0.05, 0.15, 200)
    a = b - 0.02 + rng.normal(0, 0.01, 200)          # a is better (lower) by 0.02 on average
    d = paired_difference(a, b, lower_is_better=True)
    assert d["n"] == 200 and d["lo"] < d["mean"] < d["hi"] < 0
    assert d["mean"] == pytest.approx(float(np.mean(a - b)))
    assert d["hi"] - d["lo"] == pytest.approx(2 * 1.96 * np.std(a - b) / np.sqrt(200), rel=0.15)
    assert d["wins"] == int((a < b).sum()) > 180
    assert paired_difference(a, b)["wins"] == 200 - d["wins"]       # higher is better: the other side
    same = paired_difference(b, b)
    assert same["mean"] == same["lo"] == same["hi"] == 0.0 and same["wins"] == 0
    # undefined pairs (NaN on either side) are left out; none left: no interval
    x = paired_difference([0.1, math.nan, 0.3], [0.2, 0.5, math.nan])
    assert x["n"] == 1 and x["mean"] == pytest.approx(-0.1)
    assert paired_difference([math.nan], [0.1])["mean"] is None
    with pytest.raises(ValueError, match="length"):
        paired_difference([0.1], [0.1, 0.2])
