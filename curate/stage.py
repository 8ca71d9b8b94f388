"""Stage machinery shared by every command (docs/architecture.md, "The stage interface").

A stage is a function from declared inputs to an output directory:

* ``Stage.plan()`` splits the work into deterministic :class:`Unit` s (same inputs and
  config ⇒ same unit ids), and reports what could not even be planned;
* ``Worker.run(unit)`` runs inside a Ray actor (the worker is built once per actor, so a
  model loads once) and writes the unit's outputs atomically under the output folder;
* the driver records each finished unit in the ledger (``_ledger/<unit>.json``) and a
  rerun skips units already done for the same config hash — killing a stage at any
  moment and rerunning it gives the same result as one uninterrupted run;
* ``Stage.finalize()`` assembles the stage's tables from all unit results;
* every unit or item that failed lands in ``errors.parquet`` (unit id, stage, error
  class, message) and the run exits with :data:`EXIT_PARTIAL` and a one-line summary;
* ``_manifest.json`` records stage, code version, config hash, inputs, counts, timings.

Each stage owns its output folder (one manifest, one ledger, one errors table).

This module owns the stage interface and its data types (:class:`Stage`, :class:`Worker`,
:class:`Unit`, :class:`UnitResult`, :class:`Plan`, :class:`ErrorRow`, :class:`RunOptions`,
:class:`StageReport`, exit codes, :class:`StageError`) and the driver :func:`run_stage`.
The Ray actor pool lives in :mod:`curate.actor_pool`, progress display in
:mod:`curate.progress`, the ledger and ``errors.parquet`` in :mod:`curate.ledger`.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from . import manifest as manifests
from . import outputs
from .errors import StageError  # noqa: F401  (defined at the bottom floor; re-exported)
from .manifest import config_digest
from .raycluster import init_ray
from .progress import _PROGRESS, _Progress, progress_note, reset_progress  # noqa: F401
from .storage import is_remote
from .bucket import (fetch_parts, open_remote_output, preflight_remote, publish_changed, publish_files, scratch_for,
                     snapshot)

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_USAGE = 2  # bad recipe / arguments (click's own usage code)
EXIT_PARTIAL = 3  # the stage finished, but some units or items failed


@dataclass
class ErrorRow:
    unit_id: str
    stage: str
    error_class: str
    message: str
    item: str | None = None  # e.g. the episode_key inside a unit of several episodes

    @classmethod
    def from_exception(cls, unit_id: str, stage: str, exc: BaseException, item: str | None = None) -> "ErrorRow":
        return cls(unit_id, stage, type(exc).__name__, str(exc) or repr(exc), item)


@dataclass
class Unit:
    id: str  # deterministic and filesystem-safe
    payload: Any
    weight: int = 1  # items in the unit (episodes), for progress and throughput


@dataclass
class UnitResult:
    unit_id: str
    ok: bool
    items_ok: int = 0
    items_failed: int = 0
    records: list[dict] = field(default_factory=list)  # stage-specific rows (catalog rows, …)
    errors: list[ErrorRow] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)  # paths relative to the output folder
    seconds: float = 0.0

    def to_json(self) -> dict:
        d = asdict(self)
        d["errors"] = [asdict(e) for e in self.errors]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "UnitResult":
        d = dict(d)
        d["errors"] = [ErrorRow(**e) for e in d.get("errors", [])]
        return cls(**d)


@dataclass
class Plan:
    units: list[Unit]
    errors: list[ErrorRow] = field(default_factory=list)
    inputs: dict = field(default_factory=dict)  # recorded in the manifest


class Worker:
    """Runs units inside one Ray actor. Subclasses load models etc. in ``__init__``.

    ``report(n)``: call it as items (episodes) of the running unit finish, so progress moves
    before the unit ends; the actor forwards the counts to the driver (throttled)."""

    def run(self, unit: Unit) -> UnitResult:  # pragma: no cover - interface
        raise NotImplementedError

    def report(self, n: int = 1) -> None:
        """Items of the running unit done (replaced inside a Ray actor; a no-op elsewhere)."""


class Stage:
    """Base class of every stage. Instances travel to Ray actors: keep them config-only."""

    name: ClassVar[str] = "stage"
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    max_workers: int | None = None
    # True: when fewer actors than CPUs run (little work), each actor is given the idle CPUs
    # (its ``actor_cpus``; the worker sizes its thread pool from it)
    elastic_cpus: ClassVar[bool] = False
    # set by run_stage before plan(): how many actors would run at once (CPU/GPU slots, caps);
    # stages size their units from it so no actor idles while another holds all the work
    slots: int = 1
    actor_cpus: float | None = None  # set inside an actor: the CPUs Ray gave it
    # Paths (relative to the output folder) the stage owns; --overwrite clears them.
    owned_outputs: ClassVar[tuple[str, ...]] = ()
    # output in a bucket (curate.storage): the unit outputs under these prefixes that finalize() reads
    finalize_reads: ClassVar[tuple[str, ...]] = ()
    # ... and the files under these prefixes that plan() writes and the workers read
    worker_reads: ClassVar[tuple[str, ...]] = ()
    remote_out: str | None = None

    def __init__(self, out_dir: str | os.PathLike):

        # an object-store output (s3://…): the stage writes under a local scratch folder and
        # curate.storage publishes to ``remote_out``
        self.remote_out = str(out_dir).rstrip("/") if is_remote(out_dir) else None
        self.out_dir = scratch_for(self.remote_out) if self.remote_out else Path(out_dir)

    def config(self) -> dict:
        """Everything that changes the stage's outputs; hashed into the config hash."""
        raise NotImplementedError

    def plan(self) -> Plan:
        raise NotImplementedError

    def make_worker(self) -> Worker:
        raise NotImplementedError

    def finalize(self, results: list[UnitResult], errors: list[ErrorRow]) -> dict:
        """Write the stage's assembled tables; return counts for the manifest."""
        return {}

    def guarded_paths(self) -> list[tuple[str, Any]]:
        """(what, path) of the source roots and input folders the output must stay clear of
        (:func:`curate.outputs.check_location`)."""
        return []

    def config_hash(self) -> str:
        return config_digest({"stage": self.name, **self.config()})


@dataclass
class RunOptions:
    overwrite: bool = False
    strict: bool = False
    quiet: bool = False
    verbose: bool = False
    max_workers: int | None = None


@dataclass
class StageReport:
    stage: str
    out_dir: Path
    units_total: int
    units_ok: int
    units_failed: int
    units_skipped: int  # already done in an earlier run
    items_ok: int
    items_failed: int
    n_errors: int
    seconds: float
    stopped_early: bool = False
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        """0 all done; 2 nothing could be done (every item failed); 3 some items failed."""
        if self.n_errors == 0 and not self.stopped_early:
            return EXIT_OK
        return EXIT_USAGE if self.items_ok == 0 else EXIT_PARTIAL

    def line(self) -> str:
        s = (f"{self.stage}: {self.items_ok:,} items ok in {self.units_ok + self.units_skipped:,}/"
             f"{self.units_total:,} units ({self.units_skipped:,} already done)")
        if self.n_errors:
            s += f", {self.n_errors:,} failed: see {self.out_dir}/errors.parquet"
        if self.stopped_early:
            s += " (stopped at the first failure: --strict)"
        if self.exit_code == EXIT_USAGE:
            s += "; nothing could be done"
        return s + f" [{self.seconds:.1f} s]"



def check_output(stage: Stage, opts: RunOptions, config: bool = True) -> None:
    """The output checks that write nothing (location, ownership, configuration): the CLI calls
    this before it starts Ray; :func:`run_stage` repeats them under the folder's lock."""
    if getattr(stage, "remote_out", None):

        preflight_remote(stage.remote_out, stage.name, stage.guarded_paths(), overwrite=opts.overwrite,
                         config_hash=stage.config_hash() if config else None)
        return
    outputs.preflight(stage.out_dir, stage.name, stage.guarded_paths(), overwrite=opts.overwrite,
                      config_hash=stage.config_hash() if config else None)



def split_evenly(n: int, cap: int, slots: int) -> list[int]:
    """Sizes of consecutive units covering n items: at most ``cap`` each and at least
    ``min(slots, n)`` units (so every actor gets work), sizes differing by at most one."""
    if n <= 0:
        return []
    k = max(-(-n // max(1, int(cap))), min(max(1, int(slots)), n))
    q, r = divmod(n, k)
    return [q + 1] * r + [q] * (k - r)



def run_stage(stage: Stage, opts: RunOptions | None = None) -> StageReport:
    """Plan, run (resuming) and finalize a stage; never raises for per-unit failures.

    The output folder is checked, locked and claimed first (:func:`curate.outputs.open_output`:
    never a source or input, only a folder this stage wrote, --overwrite deletes only listed files)."""
    opts = opts or RunOptions()
    if getattr(stage, "remote_out", None):  # an object store: the same rules over the bucket listing

        with open_remote_output(stage, overwrite=opts.overwrite, config_hash=stage.config_hash(),
                                owned=stage.owned_outputs) as claim:
            return _run_claimed(stage, opts, claim)
    with outputs.open_output(stage.out_dir, stage.name, guarded=stage.guarded_paths(), overwrite=opts.overwrite,
                             config_hash=stage.config_hash(), owned=stage.owned_outputs) as claim:
        return _run_claimed(stage, opts, claim)


def _run_claimed(stage: Stage, opts: RunOptions, claim) -> StageReport:
    # why local: a true cycle — actor_pool and ledger import Stage, ErrorRow, UnitResult from this module
    from .actor_pool import _execute, _resources, _slots
    from .ledger import _load_done, _record, write_errors

    t0 = time.monotonic()
    out = stage.out_dir
    stage.slots = _slots(stage, opts, _resources()[0])
    before = snapshot(stage) if stage.remote_out else {}
    plan = stage.plan()
    if stage.remote_out:  # files plan() wrote (encode: the saved encoders) go up before any worker starts
        publish_changed(stage, before)
    ids = [u.id for u in plan.units]
    if len(set(ids)) != len(ids):
        raise StageError(f"{stage.name}: duplicate unit ids in the plan")
    manifest = manifests.started(stage.name, stage.config_hash(), stage.config(), plan.inputs,
                                 files=claim.prior_files)
    manifests.write(out, manifest)
    publish_files(stage, "_manifest.json")

    done = _load_done(stage)
    wanted = set(ids)
    results = {uid: r for uid, r in done.items() if uid in wanted}
    pending = [u for u in plan.units if u.id not in results]
    failed: list[UnitResult] = []
    errors = list(plan.errors)
    stopped = bool(opts.strict and errors)

    progress = _Progress(sum(u.weight for u in plan.units),
                         sum(u.weight for u in plan.units if u.id in results), stage.name, opts.quiet)
    note = {"stage": stage.name, "out": out, "done": len(results), "total": len(ids)}
    _PROGRESS.append(note)

    kill_after = int(os.environ.get("CURATE_STAGE_KILL_AFTER_UNITS") or 0)  # test hook: a SIGKILL mid-stage

    def on_result(r: UnitResult) -> None:
        _record(stage, r)
        if r.ok:
            note["done"] += 1
            results[r.unit_id] = r
        else:
            failed.append(r)
        if kill_after and note["done"] - len(done) >= kill_after:
            import signal

            os.kill(os.getpid(), signal.SIGKILL)

    if pending and not stopped:
        init_ray()
        stopped = _execute(stage, pending, opts, progress, on_result)
    progress.close()

    ordered = [results[u] for u in ids if u in results]
    for r in ordered + failed:
        errors.extend(r.errors)
    if stage.remote_out:
        fetch_parts(stage, ordered)
    before = snapshot(stage) if stage.remote_out else {}
    summary = stage.finalize(ordered, errors)
    write_errors(out / "errors.parquet", errors)
    if stage.remote_out:
        publish_changed(stage, before)
    report = StageReport(
        stage=stage.name, out_dir=stage.remote_out or out, units_total=len(ids),
        units_ok=len(ordered) - len(set(done) & wanted), units_failed=len(failed),
        units_skipped=len(set(done) & wanted),
        items_ok=sum(r.items_ok for r in ordered), items_failed=sum(r.items_failed for r in ordered + failed),
        n_errors=len(errors), seconds=time.monotonic() - t0, stopped_early=stopped, summary=summary or {})
    manifests.finished(manifest, "done" if report.exit_code == 0 else "partial",
                       counts={k: getattr(report, k) for k in ("units_total", "units_ok", "units_failed",
                                                               "units_skipped", "items_ok", "items_failed",
                                                               "n_errors")},
                       seconds=round(report.seconds, 3), summary=summary or {},
                       files=sorted(set(claim.listing()) | {"_manifest.json"}))
    manifests.write(out, manifest)
    publish_files(stage, "_manifest.json")  # last: the run is done when the manifest says so
    return report
