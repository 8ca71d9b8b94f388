"""Chunk-safe run selection and the full-chunk metric (pure functions) against a plain-Python reference."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from curate.lerobot.runs import chunk_safe_runs, chunk_summary, full_chunk_fraction, full_chunk_frames


def _reference(lengths, keep, min_run, merge_gap, extend):
    """[(episode, a, b)] in episode-relative frames: one episode at a time, in plain Python."""
    out, row = [], 0
    for e, n in enumerate(lengths):
        k = keep[row:row + n]
        runs, f = [], 0
        for v, g in itertools.groupby(k):
            m = len(list(g))
            if v:
                runs.append([f, f + m])
            f += m
        bridged = []
        for r in runs:
            if bridged and r[0] - bridged[-1][1] < merge_gap:
                bridged[-1][1] = r[1]
            else:
                bridged.append(list(r))
        kept = [r for r in bridged if r[1] - r[0] >= min_run]
        ext = []
        for a, b in kept:
            b = min(b + extend, n)
            if ext and a <= ext[-1][1]:
                ext[-1][1] = max(ext[-1][1], b)
            else:
                ext.append([a, b])
        out += [(e, a, b) for a, b in ext]
        row += n
    return out


def _run(lengths, keep, **kw):
    lengths = np.asarray(lengths)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    ep_end = np.cumsum(lengths)
    r = chunk_safe_runs(episode, np.asarray(keep, bool), ep_end, **kw)
    row0 = np.concatenate([[0], ep_end[:-1]])
    return r, [(int(e), int(a - row0[e]), int(b - row0[e])) for e, a, b in zip(r.episode, r.start, r.end)]


def test_min_run_drops_short_runs_and_gaps_bridge():
    #        ep0: 0..11                          ep1: 0..5
    keep = [1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 1, 1] + [1, 1, 1, 0, 1, 1]
    r, got = _run([12, 6], keep, min_run=4)
    assert got == []  # every run shorter than 4
    assert r.n_short == 5 and r.short_frames == sum(keep)
    r, got = _run([12, 6], keep, min_run=4, merge_gap=2)  # the 1-frame gaps bridge, the 3-frame gap does not
    assert got == [(0, 0, 6), (1, 0, 6)]
    assert r.bridged_frames == 2 and r.n_bridged == 2 and r.short_frames == 3  # ep0's last run (3 kept) dropped
    r, got = _run([12, 6], keep, min_run=4, merge_gap=4)
    assert got == [(0, 0, 12), (1, 0, 6)] and r.bridged_frames == 5
    # never across an episode boundary, extension stops at the episode's end
    r, got = _run([12, 6], keep, min_run=3, extend=5)
    assert got == [(0, 3, 12), (1, 0, 6)] and r.extended_frames == 3 + 3


@pytest.mark.parametrize("seed", range(40))
def test_matches_reference(seed):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 40, rng.integers(1, 8))
    keep = rng.random(int(lengths.sum())) < rng.uniform(0.2, 0.95)
    kw = dict(min_run=int(rng.integers(1, 12)), merge_gap=int(rng.integers(0, 5)), extend=int(rng.integers(0, 4)))
    r, got = _run(lengths, keep, **kw)
    assert got == _reference(lengths.tolist(), keep.tolist(), **kw)
    assert all(b - a >= kw["min_run"] for _, a, b in got)
    r0, got0 = _run(lengths, keep, **{**kw, "extend": 0})  # before extension every output row is accounted for
    assert sum(b - a for _, a, b in got0) == int(keep.sum()) - r0.short_frames + r0.bridged_frames
    assert r.extended_frames == sum(b - a for _, a, b in got) - sum(b - a for _, a, b in got0)


def test_full_chunk_fraction():
    # a frame t of an L-frame episode has a full chunk of H actions iff t + H <= L
    assert full_chunk_frames([10, 3, 25], 10) == 1 + 0 + 16
    assert full_chunk_fraction([10, 3, 25], 10) == pytest.approx(17 / 38)
    assert full_chunk_fraction([5], 1) == 1.0 and full_chunk_fraction([], 10) is None
    # the measure: 48 episodes of ~54 frames keep ~84 % at H = 10
    assert full_chunk_fraction(np.full(48, 55), 10) == pytest.approx(46 / 55)
    s = chunk_summary([55, 55], [12, 30, 4], 10)
    assert s["full_chunk_fraction_source"] == pytest.approx(92 / 110)
    assert s["full_chunk_fraction_out"] == pytest.approx((3 + 21) / 46)
    assert s["episode_length_out"] == {"min": 4, "median": 12.0}
