"""Output folders: where a stage may write, what ``--overwrite`` may delete, one writer at a time.

One policy for every command that writes an output (ingest, encode, score through
:func:`curate.stage.run_stage`; ``curate train``; ``curate filter``):

* **location** (:func:`check_location`) — an output folder is never a source dataset root or an
  input folder of the stage, never inside one and never contains one (real paths, symlinks
  resolved);
* **ownership** (:func:`inspect_output`) — an existing folder is written only when it is empty (curate's
  own temporary files aside) or its ``_manifest.json`` says this stage wrote it; a user's folder,
  another stage's output or a dataset is refused, with or without ``--overwrite``;
* **deletion** (:func:`clear_listed`) — ``--overwrite`` deletes exactly the files the manifest
  lists (``files``: paths relative to the folder), the ledger and curate's temporary files, never
  anything else; the listing holds the files under the stage's declared outputs when the manifest
  is written, minus files that were there before the run and that the run did not write
  (:class:`Claim`);
* **lock** (:class:`OutputLock`) — one writer per output folder: ``_lock.json`` holds the pid,
  host and process start time of the writer; a second run refuses, naming the holder; a lock whose
  process is gone (same host) is taken over.

Every refusal is an :class:`OutputRefused` (a :class:`~curate.errors.StageError`: exit 2, one line
naming the folder and why).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
from pathlib import Path
from typing import Iterable, Iterator

from . import atomic
from .paths import check_relative, is_within
from .errors import OutputRefused
from .output_lock import LOCK, OutputLock
from .storage import is_remote

log = logging.getLogger(__name__)

MANIFEST = "_manifest.json"
LEDGER = "_ledger"
ERRORS = "errors.parquet"


def is_temp(name: str) -> bool:
    """A temporary file of :mod:`curate.atomic` (``.<name>.tmp-<pid>-<hex>``)."""
    return name.startswith(".") and ".tmp-" in name


# ============================================================================ location

def check_location(out: str | os.PathLike, guarded: Iterable[tuple[str, str | os.PathLike | None]]) -> None:
    """Refuse an output folder that is, lies inside or contains a guarded path.

    ``guarded``: (what, path) pairs — what is a phrase such as ``"source dataset root of 'ds'"``."""

    o = os.path.realpath(os.fspath(out))
    for what, p in guarded:
        if p is None or os.fspath(p) == "" or is_remote(p):  # an s3:// input is never a local folder
            continue
        r = os.path.realpath(os.fspath(p))
        if o == r:
            raise OutputRefused(f"{out}: is the {what}; choose another output folder")
        if is_within(o, r):
            raise OutputRefused(f"{out}: is inside the {what} ({p}); curate never writes into its inputs")
        if is_within(r, o):
            raise OutputRefused(f"{out}: contains the {what} ({p}); choose an output folder outside it")


# ============================================================================ ownership

def read_manifest(out: str | os.PathLike) -> dict | None:
    """The folder's manifest; None when there is none. Raises OutputRefused when unreadable."""
    p = Path(out) / MANIFEST
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputRefused(f"{p}: not a curate manifest ({e}); curate replaces only folders it wrote") from e
    if not isinstance(m, dict):
        raise OutputRefused(f"{p}: not a curate manifest (not a JSON object); curate replaces only folders it wrote")
    return m


def _first_foreign_file(out: Path) -> str | None:
    """The first entry (relative) that is neither a curate temporary file nor the lock; None if none."""
    for dirpath, dirnames, filenames in os.walk(out):
        dirnames.sort()
        for f in sorted(filenames):
            if not is_temp(f) and not (f == LOCK and dirpath == os.fspath(out)):
                return os.path.relpath(os.path.join(dirpath, f), out)
        for d in dirnames:
            if os.path.islink(os.path.join(dirpath, d)):
                return os.path.relpath(os.path.join(dirpath, d), out)
    return None


def inspect_output(out: str | os.PathLike, stage: str) -> dict | None:
    """The manifest of ``out`` when ``stage`` wrote it; None when ``out`` is absent or empty
    (nothing but curate temporary files). Raises :class:`OutputRefused` for anything else."""
    out = Path(out)
    if not os.path.lexists(out):
        return None
    if not out.is_dir():
        raise OutputRefused(f"{out}: exists and is not a folder; choose another output folder")
    m = read_manifest(out)
    if m is None:
        first = _first_foreign_file(out)
        if first is None:
            return None
        raise OutputRefused(f"{out}: not empty (holds {first!r}) and has no {MANIFEST}, so curate did not write "
                            f"it; curate writes into or replaces only folders it wrote — choose an empty or new "
                            f"folder")
    if m.get("stage") != stage:
        raise OutputRefused(f"{out}: holds `curate {m.get('stage')}` output, not {stage} output; "
                            f"choose another folder")
    return m


# ============================================================================ listing, deletion

def owned_files(out: Path, owned: Iterable[str]) -> dict[str, tuple[int, int]]:
    """{relative path: (inode, mtime_ns)} of the files (and symlinks) under the ``owned`` paths,
    curate's temporary files left out; directory symlinks are listed, not followed."""
    found: dict[str, tuple[int, int]] = {}

    def add(p: str) -> None:
        st = os.lstat(p)
        found[os.path.relpath(p, out).replace(os.sep, "/")] = (st.st_ino, st.st_mtime_ns)

    for rel in dict.fromkeys(owned):
        p = os.path.join(out, rel)
        if os.path.islink(p) or os.path.isfile(p):
            if not is_temp(os.path.basename(p)):
                add(p)
        elif os.path.isdir(p):
            for dirpath, dirnames, filenames in os.walk(p):
                for d in list(dirnames):
                    if os.path.islink(os.path.join(dirpath, d)):
                        dirnames.remove(d)
                        add(os.path.join(dirpath, d))
                for f in filenames:
                    if not is_temp(f):
                        add(os.path.join(dirpath, f))
    return found


def ledger_files(out: Path) -> set[str]:
    """The ledger entries and the unit outputs they record (relative paths)."""
    got: set[str] = set()
    d = Path(out) / LEDGER
    if not d.is_dir():
        return got
    for f in d.glob("*.json"):
        got.add(f"{LEDGER}/{f.name}")
        try:
            outs = json.loads(f.read_text())["result"].get("outputs") or []
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        got.update(o for o in outs if isinstance(o, str))
    return got


def _listed_path(out: Path, rel: str) -> Path | None:
    """``out/rel`` when ``rel`` is a clean relative path whose folder lies inside ``out``."""
    try:
        norm = check_relative(rel)
    except Exception:
        return None
    p = out / norm
    if not is_within(os.path.realpath(p.parent), os.path.realpath(out)):
        return None
    return p


def clear_listed(out: Path, manifest: dict, fallback_owned: Iterable[str] = ()) -> list[str]:
    """Delete the files ``manifest["files"]`` lists, the ledger (and what it records) and curate's
    temporary files; never anything else. A manifest without a file list (written before curate
    kept one) stands for the files under ``fallback_owned``. Folders left empty are removed.
    Returns the deleted paths (relative)."""
    out = Path(out)
    listed = manifest.get("files")
    rels = set(listed) if isinstance(listed, list) else set(owned_files(out, fallback_owned))
    rels |= ledger_files(out)
    rels.discard(MANIFEST)  # replaced (atomically) by the new run's manifest, not deleted
    removed = []
    for rel in sorted(r for r in rels if isinstance(r, str)):
        p = _listed_path(out, rel)
        if p is None or not (p.is_symlink() or p.is_file()):
            continue
        p.unlink()
        removed.append(rel)
    remove_temps(out)
    for rel in removed:  # prune folders the deletion emptied (never above out)
        d = (out / rel).parent
        while d != out and is_within(os.path.realpath(d), os.path.realpath(out)):
            try:
                d.rmdir()
            except OSError:
                break
            d = d.parent
    return removed


def remove_temps(out: Path) -> None:
    """Temporary files of a killed run (see :mod:`curate.atomic`); only under the folder's lock."""
    import shutil

    for p in list(Path(out).rglob(".*.tmp-*")):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def check_replaceable(out: Path, stage: str, legacy_listing=None) -> dict | None:
    """For a command that replaces its whole output folder on --overwrite (filter, synth): the
    folder must be absent, empty, or this stage's output holding nothing but the files its manifest
    lists (``legacy_listing()``: the list for a manifest written before manifests listed files).
    Returns the manifest (None: absent or empty); raises :class:`OutputRefused` otherwise."""
    m = inspect_output(out, stage)
    if m is None:
        return None
    listed = m.get("files")
    if not isinstance(listed, list):
        listed = legacy_listing() if legacy_listing is not None else [MANIFEST]
    extra = unlisted_files(Path(out), listed)
    if extra:
        raise OutputRefused(f"{out}: holds {len(extra)} files the earlier {stage} run did not write (e.g. "
                            f"{extra[0]!r}); --overwrite replaces only curate's own files: move them away or "
                            f"choose another output folder")
    return m


def write_listing_manifest(out: Path, manifest: dict) -> None:
    """``manifest`` + ``files`` (every file now under ``out``) as ``out/_manifest.json``."""
    files = sorted({*owned_files(Path(out), os.listdir(out)), MANIFEST} - {LOCK})
    atomic.write_json(Path(out) / MANIFEST, {**manifest, "files": files})


def unlisted_files(out: Path, listed: Iterable[str]) -> list[str]:
    """Files (and symlinks) in the tree of ``out`` that ``listed`` does not name (temporaries
    and the lock aside)."""
    keep = set(listed)
    return sorted(rel for rel in owned_files(out, [e for e in os.listdir(out)])
                  if rel not in keep and rel != LOCK)


# ============================================================================ the whole claim

class Claim:
    """An output folder checked, locked and ready for a stage (see :func:`open_output`)."""

    def __init__(self, out: Path, owned: tuple[str, ...], prior_files: list[str],
                 foreign: dict[str, tuple[int, int]]):
        self.out, self.owned = out, owned
        self.prior_files = prior_files  # what the manifest listed when the run started (still on disk)
        self.foreign = foreign  # files under the owned paths that were not the stage's at the start

    def listing(self) -> list[str]:
        """The files the stage owns now: under its outputs, without the untouched foreign ones."""
        now = owned_files(self.out, self.owned)
        return sorted(r for r, st in now.items() if self.foreign.get(r) != st)


def preflight(out: str | os.PathLike, stage: str, guarded: Iterable[tuple[str, str | os.PathLike | None]],
              *, overwrite: bool, config_hash: str | None = None, lock: bool = True) -> dict | None:
    """Every check that needs no write: location, ownership, the lock (``lock``) and (without
    --overwrite) the configuration. Returns the existing manifest (None for a new or empty folder)."""
    check_location(out, guarded)
    m = inspect_output(out, stage)
    if lock:
        OutputLock(out).check()
    check_config(out, stage, m, overwrite=overwrite, config_hash=config_hash)
    return m


def check_config(out, stage: str, m: dict | None, *, overwrite: bool, config_hash: str | None,
                 what: str = "files") -> None:
    """Without --overwrite, an existing output (manifest ``m``) must be of this configuration
    (also used for a bucket: ``what`` = "keys")."""
    if m is not None and not overwrite and config_hash is not None and m.get("config_hash") not in (None, config_hash):
        raise OutputRefused(f"{out}: holds {stage} output of another configuration (config hash "
                            f"{m.get('config_hash')} != {config_hash}); pass --overwrite to replace it "
                            f"(only the {what} its manifest lists are deleted), or choose another output"
                            + (" folder" if what == "files" else ""))


@contextlib.contextmanager
def open_output(out: str | os.PathLike, stage: str, *, guarded: Iterable[tuple[str, str | os.PathLike | None]] = (),
                overwrite: bool = False, config_hash: str | None = None, owned: Iterable[str] = ()
                ) -> Iterator[Claim]:
    """Check ``out`` (:func:`preflight`), lock it, clear it on ``--overwrite`` (listed files only),
    remove stale temporaries and write a first manifest (``status: claimed``) when there is none,
    so a run killed at any later moment leaves a folder curate recognises as its own."""
    out = Path(out)
    guarded = list(guarded)
    owned = tuple(dict.fromkeys([*owned, MANIFEST, LEDGER, ERRORS]))
    preflight(out, stage, guarded, overwrite=overwrite, config_hash=config_hash)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out):
        m = preflight(out, stage, guarded, overwrite=overwrite, config_hash=config_hash, lock=False)  # again, locked
        if m is not None and overwrite:
            removed = clear_listed(out, m, owned)
            log.info("%s: --overwrite removed %d files of the earlier %s run", out, len(removed), stage)
            m = None
        remove_temps(out)
        if m is None:
            before = owned_files(out, owned)
            atomic.write_json(out / MANIFEST, {"stage": stage, "status": "claimed", "config_hash": config_hash,
                                               "files": [MANIFEST]})
            claim = Claim(out, owned, [MANIFEST], before)
        else:
            listed = m.get("files")
            ours = (set(listed) if isinstance(listed, list) else None)
            now = owned_files(out, owned)
            if ours is None:  # a manifest from before file lists: everything under the outputs is the stage's
                ours = set(now)
            ours |= ledger_files(out) | {MANIFEST}
            claim = Claim(out, owned, sorted(r for r in ours if r in now),
                          {r: st for r, st in now.items() if r not in ours})
        yield claim

