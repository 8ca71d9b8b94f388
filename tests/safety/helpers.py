"""Before/after snapshots of folders, live and dead pids, a lock held by another process."""
from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

from curate import output_lock


def snapshot(root) -> dict[str, str]:
    """{relative path: sha256 | 'dir' | 'link -> target'} of everything under ``root`` (symlinks
    not followed); {} when it does not exist."""
    root = Path(root)
    if not os.path.lexists(root):
        return {}
    snap = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            rel = str(p.relative_to(root))
            if p.is_symlink():
                snap[rel] = "link -> " + os.readlink(p)
            elif p.is_dir():
                snap[rel] = "dir"
            else:
                snap[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return snap


def one_error_line(output: str) -> str:
    """The single line of a refused command: 'error: …', no traceback, nothing else."""
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error: ") and "Traceback" not in output, output
    return lines[0]


def live_process() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def write_lock(path: Path, pid: int, host: str | None = None) -> dict:
    info = {"pid": pid, "host": host or socket.gethostname(), "start": output_lock._proc_start(pid),
            "since": "2026-01-01T00:00:00Z", "nonce": "other-run", "command": "curate ingest"}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(info))
    return info
