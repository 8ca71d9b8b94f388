import numpy as np
import pytest

from curate.value.augment import choose_pattern, rewound_clip
from curate.value.windows import (OverlapAverager, clip_indices, score_anchors, train_anchors,
                                  window_values)


def test_clip_indices_clamp_edges():
    assert clip_indices(5, 20).tolist() == list(range(1, 10))
    assert clip_indices(0, 20).tolist() == [0, 0, 0, 0, 0, 1, 2, 3, 4]
    assert clip_indices(19, 20).tolist() == [15, 16, 17, 18, 19, 19, 19, 19, 19]
    assert clip_indices(1, 2).tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 1]


def test_window_values_prefix_before_start_is_zero():
    prog = np.linspace(0.1, 1.0, 10)
    v = window_values(prog, 2)
    assert v[0] == 0 and v[1] == 0 and v[2:].tolist() == pytest.approx(prog[:3].tolist())
    assert window_values(prog, 9).tolist() == pytest.approx(prog[5:10].tolist())


@pytest.mark.parametrize("T", [1, 3, 4, 5, 17])
@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_score_anchors_cover_every_frame_and_chain(T, stride):
    a = score_anchors(T, stride)
    covered = set()
    for t in a:
        covered |= {p for p in range(t - 3, t + 1) if 0 <= p < T}
        # the prefix frame of each window was covered by an earlier window (or is before 0)
    assert covered == set(range(T))
    for prev, t in zip(a, a[1:]):
        assert t - 4 < 0 or t - 4 <= prev
    assert a[-1] == T - 1
    with pytest.raises(ValueError):
        score_anchors(T, 5)


def test_train_anchors_from_the_start():
    assert train_anchors(9, 2).tolist() == [3, 5, 7, 8]
    assert train_anchors(9, 2, start=True).tolist() == [0, 2, 4, 6, 8]
    assert train_anchors(3, 1, start=True).tolist() == [0, 1, 2]
    # a start window's chunk reaches before frame 0: valued 0 there, its anchor frame is frame t
    prog = np.linspace(0.0, 1.0, 9)
    assert window_values(prog, 0).tolist() == [0.0] * 5
    assert clip_indices(1, 9)[4] == 1


def test_overlap_averager_averages_and_chains():
    avg = OverlapAverager(6)
    assert avg.prefix(3) == 0.0
    avg.add(3, np.array([0.0, 0.1, 0.2, 0.3]))
    avg.add(4, np.array([0.2, 0.3, 0.4, 0.5]))
    est = avg.estimate()
    assert est[:5].tolist() == pytest.approx([0.0, 0.15, 0.25, 0.35, 0.5])
    assert avg.prefix(4) == pytest.approx(0.0)  # frame 0
    assert avg.prefix(5) == pytest.approx(0.15)  # frame 1
    assert np.isnan(est[5])


def test_short_episode_gets_values():
    avg = OverlapAverager(2)
    for t in score_anchors(2):
        avg.add(t, np.array([0.9, 0.9, 0.1, 0.7]))
    assert avg.estimate().tolist() == pytest.approx([0.1, 0.7])


def test_rewind_patterns():
    T = 12
    prog = np.arange(T) / (T - 1)
    idx, v = rewound_clip(6, T, prog, "rising")
    assert idx.tolist() == list(range(2, 11)) and v.tolist() == pytest.approx(prog[2:7].tolist())
    idx, v = rewound_clip(6, T, prog, "descending")
    assert idx.tolist() == list(range(10, 1, -1))
    assert v.tolist() == pytest.approx(prog[[10, 9, 8, 7, 6]].tolist())
    assert np.all(np.diff(v) < 0)
    idx, v = rewound_clip(6, T, prog, "plateau")
    assert set(idx.tolist()) == {6} and np.ptp(v) == 0 and v[0] == pytest.approx(prog[6])


def test_pattern_ratios():
    rng = np.random.default_rng(0)
    pats = [choose_pattern(rng, 0.5, 0.1) for _ in range(20000)]
    frac = {p: pats.count(p) / len(pats) for p in set(pats)}
    assert frac["rising"] == pytest.approx(0.5, abs=0.02)
    assert frac["descending"] == pytest.approx(0.45, abs=0.02)
    assert frac["plateau"] == pytest.approx(0.05, abs=0.01)
    assert all(choose_pattern(rng, 0.0, 0.1) == "rising" for _ in range(100))


def test_shift_frames_translates_with_edge_replication():
    from curate.value.augment import shift_frames

    f = np.arange(2 * 5 * 6 * 1, dtype=np.uint8).reshape(2, 5, 6, 1)
    assert shift_frames(f, 0, 0) is f
    s = shift_frames(f, 2, -1)  # 2 px right, 1 px up
    assert s.shape == f.shape
    assert np.array_equal(s[:, :4, 2:], f[:, 1:, :4])   # content moved
    assert np.array_equal(s[:, :4, 0], f[:, 1:, 0]) and np.array_equal(s[:, :4, 1], f[:, 1:, 0])  # left edge copied
    assert np.array_equal(s[:, 4], s[:, 3])              # bottom edge copied
