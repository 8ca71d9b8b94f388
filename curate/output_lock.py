"""One writer per output folder: ``_lock.json`` holds the writer's pid, host, process start time
and a nonce; a lock whose process is gone (pid reused included) is taken over with a warning."""
from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
import time
import uuid
from pathlib import Path

from .errors import OutputRefused

log = logging.getLogger("curate.outputs")

LOCK = "_lock.json"


def _proc_start(pid: int) -> str | None:
    """Start time of a process (clock ticks since boot, /proc/<pid>/stat field 22); None when unknown."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        if fields[0] == b"Z":  # a zombie has exited
            return "zombie"
        return fields[19].decode()
    except (OSError, IndexError):
        return None


def _alive(info: dict) -> bool:
    """Whether the lock holder may still run (unknown hosts count as alive)."""
    if info.get("host") != socket.gethostname():
        return True
    pid = info.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    start = _proc_start(pid)
    if start == "zombie":
        return False
    return not (start and info.get("start") and start != info["start"])  # a reused pid is another process


def _read_lock(p: Path) -> dict | None:
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


class OutputLock:
    """``with OutputLock(folder):`` — exclusive writer of ``folder`` (lock file ``folder/_lock.json``,
    or ``lock_file``). Raises :class:`OutputRefused` when another live process holds it."""

    def __init__(self, folder: str | os.PathLike, lock_file: str | os.PathLike | None = None):
        self.folder = Path(folder)
        self.path = Path(lock_file) if lock_file else self.folder / LOCK
        self.info: dict | None = None

    def _held(self, info: dict | None) -> OutputRefused:
        if info is None:
            who = "a process that is writing it right now"
        else:
            who = (f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')}"
                   + (f" ({info['command']})" if info.get("command") else ""))
        return OutputRefused(f"{self.folder}: being written by another curate run ({who}; lock {self.path}); "
                             "wait for it to finish, or delete the lock file if that run is gone")

    def check(self) -> None:
        """Refuse now (writing nothing) when a live process holds the lock."""
        if self.path.exists():
            info = _read_lock(self.path)
            if info is not None and _alive(info):
                raise self._held(info)

    def acquire(self) -> "OutputLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "start": _proc_start(os.getpid()),
              "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "nonce": uuid.uuid4().hex,
              "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv[:4]))}
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                info = _read_lock(self.path)
                if info is None:  # torn by a crash between create and write, or being written now
                    try:
                        age = time.time() - self.path.stat().st_mtime
                    except FileNotFoundError:
                        continue
                    if age < 10:
                        raise self._held(None) from None
                elif _alive(info):
                    raise self._held(info) from None
                self._take_over(info)
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
                f.flush()
                os.fsync(f.fileno())
            self.info = me
            return self
        raise self._held(_read_lock(self.path))

    def _take_over(self, info: dict | None) -> None:
        """Move a stale lock aside; if another process replaced it meanwhile, put that one back."""
        aside = self.path.with_name(f"{self.path.name}.stale-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        if _read_lock(aside) != info:
            with contextlib.suppress(OSError):
                os.link(aside, self.path)  # fails if yet another run holds it now: that one stays
        else:
            log.warning("%s: took over the lock of pid %s on %s (that process is gone)", self.folder,
                        (info or {}).get("pid"), (info or {}).get("host"))
        aside.unlink(missing_ok=True)

    def release(self) -> None:
        if self.info is not None:
            cur = _read_lock(self.path)
            if cur is not None and cur.get("nonce") == self.info["nonce"]:
                self.path.unlink(missing_ok=True)
            self.info = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
