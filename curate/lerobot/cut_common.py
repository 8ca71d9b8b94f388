"""What the cut modules share: the LeRobot v3.0 layout names (one definition, from :mod:`.layout`),
the stats / quantile constants, :class:`CutError` and :func:`expand_segments`. Split out of :mod:`.cut`,
which re-exports it."""
from __future__ import annotations

import numpy as np

# one definition of the v3.0 layout, shared with the encoding writer
from .layout import (CODEBASE_VERSION, DATA_PATH, DEFAULT_FEATURES, EPISODES_PATH, QUANTILES, STAT_KEYS,  # noqa: F401
                     VIDEO_PATH)
from .stats import QKEYS  # noqa: F401

DEFAULT_COLUMNS = tuple(DEFAULT_FEATURES)
QUANTILE_ROWS = 256  # per-episode quantiles from at most this many evenly spaced frames
EPISODE_QUANTILE_BUDGET = 20_000_000  # per-episode quantiles only while sampled rows x dims stay below
GLOBAL_QUANTILE_ROWS = 1_000_000  # stats.json quantiles: exact up to this many kept frames, else strided
VIDEO_STAT_FRAMES = 8  # frames decoded per segment where the source carries no video stats
NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
           "uint64", "bool")


class CutError(ValueError):
    """A source or quality table that cannot be cut; the message says exactly what is wrong."""


# ============================================================================ segments

def expand_segments(seg_from: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For segments starting at ``seg_from`` with ``lengths``: (positions, segment id per
    row, offset inside the segment per row), all of total length sum(lengths)."""
    lengths = np.asarray(lengths, np.int64)
    total = int(lengths.sum())
    seg = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    row0 = np.zeros(len(lengths), np.int64)
    if len(lengths):
        row0[1:] = np.cumsum(lengths)[:-1]
    off = np.arange(total, dtype=np.int64) - row0[seg]
    return np.asarray(seg_from, np.int64)[seg] + off, seg, off
