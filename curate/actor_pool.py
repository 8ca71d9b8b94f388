"""The Ray actor pool that runs a stage's units: :class:`_UnitActor` (builds the worker once,
runs units guarded), pool sizing from cluster resources (:func:`_resources`, :func:`_slots`,
:func:`_pool_size`, :func:`_actor_cpus`), and :func:`_execute` (keeps units in flight, re-runs
the units of a dead actor to find the culprit, records Ray errors via :func:`actor_error_row`).
Used by :func:`curate.stage.run_stage`.
"""
from __future__ import annotations

import logging
import os
import sys
import time
import traceback
from typing import Any

from .errors import CurateError
from .progress import _Progress, _ProgressCounter, _Reporter
from .raycluster import cluster_resources
from .stage import ErrorRow, RunOptions, Stage, StageError, Unit, UnitResult, Worker
from .bucket import publish_unit, worker_scratch

log = logging.getLogger(__name__)


def _run_unit_guarded(worker: Worker, unit: Unit, stage_name: str) -> UnitResult:
    t0 = time.monotonic()
    try:
        r = worker.run(unit)
    except Exception as exc:  # a unit's failure must never stop the others
        log.debug("unit %s failed:\n%s", unit.id, traceback.format_exc())
        r = UnitResult(unit.id, ok=False, items_failed=unit.weight,
                       errors=[ErrorRow.from_exception(unit.id, stage_name, exc)])
    r.seconds = time.monotonic() - t0
    return r



class _UnitActor:
    def __init__(self, stage: Stage, cpus: float | None = None, counter=None):
        stage.actor_cpus = cpus
        if getattr(stage, "remote_out", None):  # an object-store output: this actor's own scratch folder

            worker_scratch(stage)
        self.stage = stage
        self.counter = counter
        self.worker = None
        self.init_error: BaseException | None = None
        try:  # kept, not raised: a failed actor __init__ reaches the driver as a 2k-char ActorDiedError
            self.worker = stage.make_worker()
        except Exception as exc:
            log.debug("worker init failed:\n%s", traceback.format_exc())
            self.init_error = exc

    def ready(self) -> tuple[str, str, BaseException | None] | None:
        """None, or (class, message, the exception when it pickles) of a failed worker start."""
        e = self.init_error
        if e is None:
            return None
        try:
            import pickle

            pickle.loads(pickle.dumps(e))
            keep: BaseException | None = e
        except Exception:
            keep = None
        return type(e).__name__, str(e) or repr(e), keep

    def run(self, unit: Unit) -> UnitResult:
        if self.init_error is not None:
            return UnitResult(unit.id, ok=False, items_failed=unit.weight,
                              errors=[ErrorRow.from_exception(unit.id, self.stage.name, self.init_error)])
        rep = _Reporter(self.counter, unit.id)
        self.worker.report = rep
        try:
            r = _run_unit_guarded(self.worker, unit, self.stage.name)
            if getattr(self.stage, "remote_out", None):  # an object store: the unit's files go up now

                try:
                    publish_unit(self.stage, r)
                except Exception as exc:
                    r.ok = False
                    r.errors.append(ErrorRow.from_exception(unit.id, self.stage.name, exc))
            return r
        finally:
            rep.flush()


def actor_error_row(unit: Unit, stage_name: str, exc: BaseException) -> ErrorRow:
    """A Ray error of a unit as its original exception (class and message) where Ray kept it;
    an actor that died (OOM, segfault) as one short line, not Ray's whole dump."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException) and not type(cause).__module__.startswith("ray."):
        return ErrorRow.from_exception(unit.id, stage_name, cause)
    first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
    return ErrorRow(unit.id, stage_name, type(exc).__name__,
                    f"the worker process running this unit died: {first[:300]}")


def _raise_init_error(stage: Stage, err: tuple[str, str, BaseException | None]) -> None:
    """Every worker would fail the same way (the model is the same for every unit): stop once."""
    cls, msg, exc = err
    if isinstance(exc, (CurateError, StageError, OSError)):
        raise exc
    raise StageError(f"{stage.name}: the workers could not start — {cls}: {msg}")



def _resources() -> tuple[dict[str, float], float]:
    """(cluster resources, the most CPUs of one node); without Ray: this machine's CPUs
    (what a local start gets)."""
    ray = sys.modules.get("ray")  # not imported: certainly not started (a rerun with nothing to do)
    if ray is None or not ray.is_initialized():
        n = float(os.cpu_count() or 1)
        return {"CPU": n}, n

    res = cluster_resources()
    per_node = [float(nd.get("Resources", {}).get("CPU", 0)) for nd in ray.nodes() if nd.get("Alive")]
    return res, max(per_node or [res.get("CPU", 1.0)])


def _slots(stage: Stage, opts: RunOptions, res: dict[str, float]) -> int:
    """Actors that can run at once: CPU and GPU slots, the stage's and the user's caps."""
    n = 1 << 30
    if stage.cpus_per_worker > 0:
        n = min(n, max(1, int(res.get("CPU", 1) // stage.cpus_per_worker)))
    if stage.gpus_per_worker > 0:
        n = min(n, max(1, int(res.get("GPU", 0) // stage.gpus_per_worker)))
    for cap in (stage.max_workers, opts.max_workers):
        if cap:
            n = min(n, cap)
    return max(1, min(n, 1 << 20))


def _pool_size(stage: Stage, n_pending: int, opts: RunOptions) -> int:
    return max(1, min(n_pending, _slots(stage, opts, _resources()[0])))


def _actor_cpus(stage: Stage, n_actors: int) -> float:
    """CPUs per actor: the stage's, or (``elastic_cpus``, CPU actors) an equal share of the
    cluster's CPUs when fewer actors than CPU slots run — never more than one node has."""
    c = float(stage.cpus_per_worker)
    if not stage.elastic_cpus or c <= 0 or stage.gpus_per_worker > 0:
        return c
    res, node_max = _resources()
    share = float(int(res.get("CPU", c) // n_actors))
    return max(c, min(share, float(int(node_max))))



def _execute(stage: Stage, pending: list[Unit], opts: RunOptions, progress: _Progress,
             on_result) -> bool:
    """Run units on a pool of Ray actors; return True if stopped early (--strict)."""
    import ray

    n_actors = _pool_size(stage, len(pending), opts)
    cpus = _actor_cpus(stage, n_actors)
    actor_cls = ray.remote(_UnitActor).options(num_cpus=cpus, num_gpus=stage.gpus_per_worker)
    counter = ray.remote(_ProgressCounter).options(num_cpus=0).remote()
    actors = [actor_cls.remote(stage, cpus, counter) for _ in range(n_actors)]
    try:
        try:
            starts = ray.get([a.ready.remote() for a in actors])
        except ray.exceptions.RayError as exc:  # a worker process died while starting (OOM, segfault)
            first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
            raise StageError(f"{stage.name}: the workers could not start — {type(exc).__name__}: {first[:300]}") \
                from exc
        for err in starts:
            if err is not None:
                _raise_init_error(stage, err)
    except BaseException:
        for a in actors:
            ray.kill(a, no_restart=True)
        ray.kill(counter, no_restart=True)
        raise
    queue = list(reversed(pending))
    in_flight: dict[Any, tuple[Any, Unit]] = {}
    credited: dict[str, int] = {}  # items of running units already shown (from the workers' reports)
    finished: set[str] = set()
    # Units that were in flight on an actor that died. The dead process may also lose the reply of
    # a unit it had finished, so which unit killed it is not known: each is run again once, alone
    # on its actor, and a unit that then kills its worker again is the one recorded.
    suspects: set[str] = set()

    def fill(actor) -> None:
        """Keep two units in flight on ``actor`` (one while the driver records the other)."""
        while queue:
            mine = [u for a, u in in_flight.values() if a is actor]
            if len(mine) >= 2 or any(u.id in suspects for u in mine) or (mine and queue[-1].id in suspects):
                return
            unit = queue.pop()
            in_flight[actor.run.remote(unit)] = (actor, unit)

    # one unit per actor first, then a second each (keeps an actor busy while the driver
    # records a result) — never two on one actor while another has none
    for a in actors:
        if queue:
            unit = queue.pop()
            in_flight[a.run.remote(unit)] = (a, unit)
    for a in actors:
        fill(a)
    weights = {u.id: u.weight for u in pending}
    last_poll = 0.0
    stopped = False
    try:
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            if not ready:
                if time.monotonic() - last_poll >= 2.0:
                    last_poll = time.monotonic()
                    for uid, n in ray.get(counter.snapshot.remote()).items():
                        if uid in finished or uid not in weights:
                            continue
                        n = min(n, weights[uid])
                        if n > credited.get(uid, 0):
                            progress.update(n - credited.get(uid, 0))
                            credited[uid] = n
                continue
            ref = ready[0]
            actor, unit = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the actor died (OOM, segfault, …)
                same = [r for r, (a, _) in in_flight.items() if a is actor]
                lost = [unit] + [in_flight.pop(r)[1] for r in same]
                ray.kill(actor, no_restart=True)
                actor = actor_cls.remote(stage, cpus, counter)
                actors.append(actor)  # killed with the others at the end
                culprit = next((u for u in lost if u.id in suspects), None)  # it ran alone
                queue.extend(reversed([u for u in lost if u is not culprit]))  # popped from the end: next
                suspects.update(u.id for u in lost)
                if culprit is None:
                    fill(actor)
                    continue
                unit = culprit
                result = UnitResult(unit.id, ok=False, items_failed=unit.weight,
                                    errors=[actor_error_row(unit, stage.name, exc)])
            on_result(result)
            finished.add(unit.id)
            progress.update(unit.weight - credited.pop(unit.id, 0))
            if opts.strict and (not result.ok or result.errors):
                stopped = True
                break
            fill(actor)
    finally:
        for a in actors:
            ray.kill(a, no_restart=True)
        ray.kill(counter, no_restart=True)
    return stopped
