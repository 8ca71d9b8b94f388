"""``_manifest.json`` and the config hash, one implementation for every command that writes an
output folder: the Stage driver (:func:`curate.stage.run_stage`: ingest, encode, score), ``curate
train`` (both loops), ``curate pretrain`` and ``curate filter`` (docs/architecture.md, "The stage
interface").

A manifest holds ``stage``, ``code_version``, ``config_hash``, ``config``, ``inputs``, ``status``
(``claimed`` → ``running`` → ``done`` / ``partial``), ``started_at`` / ``finished_at``, ``counts``,
``seconds``, ``summary`` and ``files`` (what ``--overwrite`` may delete; :mod:`curate.outputs`).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from . import __version__, atomic

MANIFEST = "_manifest.json"


def config_digest(blob) -> str:
    """The config hash of a JSON-able configuration: sha256 of its sorted JSON, 16 hex digits."""
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def started(stage: str, config_hash: str, config: dict, inputs, *, files: list[str] | None = None,
            **extra) -> dict:
    """The manifest of a run that starts now (``status: running``); ``extra`` keys are added."""
    m = {"stage": stage, "code_version": __version__, "config_hash": config_hash, "config": config,
         "inputs": inputs, "status": "running", "started_at": utc_now()}
    if files is not None:
        m["files"] = files
    m.update(extra)
    return m


def finished(manifest: dict, status: str, *, counts: dict | None = None, seconds: float | None = None,
             summary: dict | None = None, files: list[str] | None = None) -> dict:
    """``manifest`` closed with ``status`` (``done`` / ``partial``), the finish time and what is given."""
    manifest.update(status=status, finished_at=utc_now())
    for k, v in (("counts", counts), ("seconds", seconds), ("summary", summary), ("files", files)):
        if v is not None:
            manifest[k] = v
    return manifest


def write(out: str | os.PathLike, manifest: dict) -> Path:
    """``out/_manifest.json``, atomically."""
    p = Path(out) / MANIFEST
    atomic.write_json(p, manifest)
    return p


def read(out: str | os.PathLike) -> dict:
    """``out/_manifest.json`` as a dict (empty when missing or unreadable)."""
    try:
        m = json.loads((Path(out) / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return m if isinstance(m, dict) else {}
