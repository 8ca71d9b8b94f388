"""A stage's records in its output folder: the ledger of finished units
(``_ledger/<unit>.json``, keyed by config hash, read on a rerun to skip done units) and the
``errors.parquet`` table. Used by :func:`curate.stage.run_stage`.
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Iterable

from . import atomic
from .stage import ErrorRow, Stage, UnitResult
from .bucket import publish_files

ERRORS_SCHEMA_FIELDS = ("unit_id", "stage", "error_class", "message", "item")


def write_errors(path: Path, errors: Iterable[ErrorRow]) -> None:
    import pyarrow as pa

    rows = [asdict(e) for e in errors]
    table = pa.table({k: pa.array([r[k] for r in rows], pa.string()) for k in ERRORS_SCHEMA_FIELDS})
    atomic.write_parquet(path, table)


def _ledger_dir(out_dir: Path, stage: Stage) -> Path:
    return out_dir / "_ledger"



def _load_done(stage: Stage) -> dict[str, UnitResult]:
    done = {}
    d = _ledger_dir(stage.out_dir, stage)
    if not d.is_dir():
        return done
    want = stage.config_hash()
    for f in d.glob("*.json"):
        try:
            entry = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # a torn entry cannot exist (atomic writes) but never trust one
        if entry.get("config_hash") == want:
            r = UnitResult.from_json(entry["result"])
            if r.ok:
                done[r.unit_id] = r
    return done


def _record(stage: Stage, result: UnitResult) -> None:
    if not result.ok:
        return  # failed units are retried on the next run; their errors go to errors.parquet
    atomic.write_json(_ledger_dir(stage.out_dir, stage) / f"{result.unit_id}.json",
                      {"config_hash": stage.config_hash(), "result": result.to_json()})

    publish_files(stage, f"_ledger/{result.unit_id}.json")  # in the bucket, the ledger decides what is done

