"""Progress of running stages: the driver's bar / log lines (:class:`_Progress`), the Ray
actor that collects items reported inside running units (:class:`_ProgressCounter`), a
worker's throttled ``report`` (:class:`_Reporter`), and the note printed after Ctrl-C
(:func:`progress_note`). Used by :mod:`curate.stage` and :mod:`curate.actor_pool`.
"""
from __future__ import annotations

import sys
import time


class _Progress:
    """A progress bar on a terminal, plain log lines otherwise."""

    def __init__(self, total: int, done: int, desc: str, quiet: bool):
        self.total, self.done, self.desc, self.quiet = total, done, desc, quiet
        self.t0 = time.monotonic()
        self.start_done = done
        self.last_log = 0.0
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, desc=desc, unit="item", dynamic_ncols=True)

    def update(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            return
        now = time.monotonic()
        if self.quiet or (now - self.last_log < 10 and self.done < self.total):
            return
        self.last_log = now
        rate = (self.done - self.start_done) / max(now - self.t0, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        print(f"[{self.desc}] {self.done}/{self.total} items, {rate:.2f}/s, ETA {eta:.0f} s",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()



# What the stages of this process have finished, for the message after Ctrl-C / SIGTERM.
_PROGRESS: list[dict] = []
_CHECKPOINTS: dict[str, int] = {}  # training run folder -> the step of the last checkpoint this process saved


def reset_progress() -> None:
    _PROGRESS.clear()
    _CHECKPOINTS.clear()


def note_checkpoint(run_dir, step: int) -> None:
    _CHECKPOINTS[str(run_dir)] = int(step)


def progress_note() -> str:
    """``ingest: 3/8 units done (recorded in OUT/_ledger); rerun the same command to resume``, or for a
    training run ``OUT: checkpoint of step 1250 saved; rerun the same command to resume from it``."""
    if not _PROGRESS and not _CHECKPOINTS:
        return "nothing had finished in this run; rerun the same command to go on (from what earlier runs saved)"
    parts = [f"{p['stage']}: {p['done']}/{p['total']} units done (recorded in {p['out'] / '_ledger'})"
             for p in _PROGRESS]
    parts += [f"{d}: checkpoint of step {s} saved" for d, s in _CHECKPOINTS.items()]
    if not _CHECKPOINTS and all(p["done"] == p["total"] for p in _PROGRESS):
        return "; ".join(parts) + "; nothing is left to do (a rerun finds it done)"
    return "; ".join(parts) + "; rerun the same command to resume" + (" from it" if _CHECKPOINTS else "")


class _ProgressCounter:
    """Ray actor: items finished inside running units, per unit id (what workers report)."""

    def __init__(self):
        self.counts: dict[str, int] = {}

    def add(self, unit_id: str, n: int) -> None:
        self.counts[unit_id] = self.counts.get(unit_id, 0) + n

    def snapshot(self) -> dict[str, int]:
        return dict(self.counts)


class _Reporter:
    """A worker's ``report``: sums counts, sends them to the counter at most every ``every`` s."""

    def __init__(self, counter, unit_id: str, every: float = 1.0):
        self.counter, self.unit_id, self.every = counter, unit_id, every
        self.pending, self.last = 0, time.monotonic()

    def __call__(self, n: int = 1) -> None:
        self.pending += n
        if time.monotonic() - self.last >= self.every:
            self.flush()

    def flush(self) -> None:
        if self.pending and self.counter is not None:
            self.counter.add.remote(self.unit_id, self.pending)
        self.pending, self.last = 0, time.monotonic()

