"""``DIR/dropped.parquet`` of ``curate filter``: one row per dropped run of frames, with why
(the exclusion record of a filter run, after DataTrove's exclusion writer).

A *dropped run* is a maximal stretch of one source episode's scored frames with one reason that the
output does not train on: in cut mode the frames not in the output dataset (``effect =
"removed"``), in weights mode the frames the rule weighs 0 (``effect = "weight_zero"``; AWR drops
nothing). Reasons (``reason``, with ``value`` compared against ``threshold``):

* ``delta_below_kappa`` — ``top`` / ``binary``: the run's largest Δ (``value``) < κ (``threshold``);
* ``delta_not_finite`` — Δ is NaN / inf (never kept; ``threshold`` null);
* ``quality_below_kappa`` / ``quality_not_finite`` — ``episodes``: the episode's quality vs κ_episodes
  (one row per dropped episode);
* ``run_shorter_than_min_run`` — cut mode: kept by the rule, but in a run of ``value`` frames <
  ``min_run`` (``threshold``); ``rule`` is then ``min_run``.

Columns (:data:`COLUMNS`; ``curate/schemas/dropped.schema.json``): ``dataset`` (the output dataset),
``source`` (the source dataset), ``episode_key``, ``episode_index`` (the source's, -1: none),
``from_frame`` / ``to_frame`` (source frame indices, ``[from, to)``), ``frames``, ``effect``,
``rule``, ``reason``, ``value``, ``threshold``. Rows in output-dataset, source-episode, frame order.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import atomic
from .filter_rules import BELOW, KEPT, NOT_FINITE, Decision, Rule

DROPPED = "dropped.parquet"
SHORT = 3  # reason code: kept by the rule, dropped with a run shorter than min_run (cut mode)

COLUMNS = {"dataset": pa.string(), "source": pa.string(), "episode_key": pa.string(), "episode_index": pa.int64(),
           "from_frame": pa.int64(), "to_frame": pa.int64(), "frames": pa.int64(), "effect": pa.string(),
           "rule": pa.string(), "reason": pa.string(), "value": pa.float64(), "threshold": pa.float64()}


def dropped_runs(row_e: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximal runs of rows with the same episode and the same nonzero ``code``: (starts, ends).

    ``row_e`` (n,) episode per row (rows of an episode contiguous), ``code`` (n,) int: 0 for rows that
    are not dropped. Pure."""
    row_e, code = np.asarray(row_e), np.asarray(code)
    n = len(code)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    new = np.ones(n, bool)
    new[1:] = (row_e[1:] != row_e[:-1]) | (code[1:] != code[:-1])
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], n)
    on = code[starts] != KEPT
    return starts[on].astype(np.int64), ends[on].astype(np.int64)


def _run_max(v: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    if len(starts) == 0:
        return np.zeros(0, np.float64)
    idx = np.ravel(np.column_stack([starts, ends]))
    return np.maximum.reduceat(np.append(np.asarray(v, np.float64), 0.0), idx)[::2]


def dataset_rows(dataset: str, rows: np.ndarray, row_e: np.ndarray, out_mask: np.ndarray, decision: Decision,
                 rule: Rule, mode: str, min_run: int | None, ep_dataset: np.ndarray, ep_key: np.ndarray,
                 ep_index: np.ndarray, q_eps: np.ndarray, frame: np.ndarray) -> dict[str, list]:
    """The ``dropped.parquet`` columns of one output dataset.

    ``rows`` (n,): its quality rows in output order, ``row_e`` (n,): their local episode (into
    ``q_eps``, the quality episode ids), ``out_mask`` (n,) bool: the rows the output trains on
    (cut: in the output dataset; weights: weight > 0); ``ep_index`` (len(q_eps),): source episode
    index per local episode; ``ep_dataset`` / ``ep_key``: per quality episode; ``frame``: per quality
    row its frame index."""
    rule_code = decision.code[rows]
    code = np.where(out_mask, KEPT, np.where(decision.keep[rows], SHORT, rule_code)).astype(np.int8)
    if mode != "cut":  # weights mode: only what the rule weighs 0 (nothing is ever "short")
        code[code == SHORT] = KEPT
    a, b = dropped_runs(row_e, code)
    c = code[a]
    vmax = _run_max(decision.value[rows], a, b)
    value = np.where(c == SHORT, (b - a).astype(np.float64), vmax)
    thr = np.full(len(a), np.nan)
    thr[c == BELOW] = np.nan if decision.threshold is None else decision.threshold
    if min_run is not None:
        thr[c == SHORT] = float(min_run)
    qe = q_eps[row_e[a]]
    reasons = {BELOW: rule.reason(BELOW), NOT_FINITE: rule.reason(NOT_FINITE), SHORT: "run_shorter_than_min_run"}
    return {"dataset": [dataset] * len(a), "source": np.asarray(ep_dataset)[qe].astype(str).tolist(),
            "episode_key": np.asarray(ep_key)[qe].astype(str).tolist(),
            "episode_index": np.asarray(ep_index, np.int64)[row_e[a]].tolist(),
            "from_frame": np.asarray(frame)[rows[a]].astype(np.int64).tolist(),
            "to_frame": (np.asarray(frame)[rows[b - 1]] + 1).astype(np.int64).tolist(),
            "frames": (b - a).tolist(), "effect": ["removed" if mode == "cut" else "weight_zero"] * len(a),
            "rule": ["min_run" if x == SHORT else rule.name for x in c], "reason": [reasons[int(x)] for x in c],
            "value": [None if not np.isfinite(x) else float(x) for x in value],
            "threshold": [None if np.isnan(x) else float(x) for x in thr]}


def write_dropped(path: Path, parts: list[dict[str, list]]) -> dict:
    """Write the table (every part in order; written even when empty); returns the report block."""
    cols = {k: [v for p in parts for v in p[k]] for k in COLUMNS}
    t = pa.table({k: pa.array(cols[k], ty) for k, ty in COLUMNS.items()},
                 metadata={"curate.schema": "dropped"})
    atomic.write_parquet(path, t)
    by: dict[str, int] = {}
    for r, n in zip(cols["reason"], cols["frames"]):
        by[r] = by.get(r, 0) + n
    return {"file": path.name, "runs": t.num_rows, "frames": int(sum(cols["frames"])), "frames_by_reason": by}
