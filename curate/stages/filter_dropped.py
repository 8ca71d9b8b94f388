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
import pyarrow.compute as pc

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
                 ep_index: np.ndarray, q_eps: np.ndarray, frame: np.ndarray) -> pa.Table:
    """The ``dropped.parquet`` rows of one output dataset (vectorised: one pass over its rows).

    ``rows`` (n,): its quality rows in output order, ``row_e`` (n,): their local episode (into
    ``q_eps``, the quality episode ids), ``out_mask`` (n,) bool: the rows the output trains on
    (cut: in the output dataset; weights: weight > 0); ``ep_index`` (len(q_eps),): source episode
    index per local episode; ``ep_dataset`` / ``ep_key``: per quality episode; ``frame``: per quality
    row its frame index."""
    code = np.where(out_mask, KEPT, np.where(decision.keep[rows], SHORT, decision.code[rows])).astype(np.int8)
    if mode != "cut":  # weights mode: only what the rule weighs 0 (nothing is ever "short")
        code[code == SHORT] = KEPT
    a, b = dropped_runs(row_e, code)
    c = code[a]
    value = np.where(c == SHORT, (b - a).astype(np.float64), _run_max(decision.value[rows], a, b))
    thr = np.full(len(a), np.nan)
    thr[c == BELOW] = np.nan if decision.threshold is None else decision.threshold
    if min_run is not None:
        thr[c == SHORT] = float(min_run)
    qe = q_eps[row_e[a]]
    n = len(a)
    f = np.asarray(frame, np.int64)
    reasons = ["", rule.reason(BELOW), rule.reason(NOT_FINITE), "run_shorter_than_min_run"]
    effect = "removed" if mode == "cut" else "weight_zero"
    u_ep, inv = np.unique(qe, return_inverse=True)  # string columns built from codes (no Python loop per run)
    cols = {"dataset": _strings(np.zeros(n, np.int64), [dataset]),
            "source": _strings(inv, np.asarray(ep_dataset)[u_ep].astype(str).tolist()),
            "episode_key": _strings(inv, np.asarray(ep_key)[u_ep].astype(str).tolist()),
            "episode_index": pa.array(np.asarray(ep_index, np.int64)[row_e[a]], pa.int64()),
            "from_frame": pa.array(f[rows[a]], pa.int64()), "to_frame": pa.array(f[rows[b - 1]] + 1, pa.int64()),
            "frames": pa.array(b - a, pa.int64()), "effect": _strings(np.zeros(n, np.int64), [effect]),
            "rule": _strings(c.astype(np.int64), ["", rule.name, rule.name, "min_run"]),
            "reason": _strings(c.astype(np.int64), reasons),
            "value": pa.array(value, pa.float64(), mask=~np.isfinite(value)),
            "threshold": pa.array(thr, pa.float64(), mask=np.isnan(thr))}
    return pa.table({k: cols[k] for k in COLUMNS})


def _strings(codes: np.ndarray, names: list[str]) -> pa.Array:
    """A plain string column ``names[codes]``."""
    return pa.DictionaryArray.from_arrays(pa.array(codes, pa.int64()), pa.array(names, pa.string())).cast(pa.string())


def write_dropped(path: Path, parts: list[pa.Table]) -> dict:
    """Write the table (every part in order; written even when empty); returns the report block."""
    empty = pa.schema([pa.field(k, ty) for k, ty in COLUMNS.items()])
    t = pa.concat_tables(parts) if parts else empty.empty_table()
    atomic.write_parquet(path, t, metadata={"curate.schema": "dropped"})
    by: dict[str, int] = {}
    if t.num_rows:
        g = t.group_by("reason").aggregate([("frames", "sum")])
        by = dict(zip(g.column("reason").to_pylist(), g.column("frames_sum").to_pylist()))
    return {"file": path.name, "runs": t.num_rows, "frames": int(pc.sum(t.column("frames")).as_py() or 0),
            "frames_by_reason": dict(sorted(by.items()))}
