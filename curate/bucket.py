"""A stage's output in an object store: the bucket twin of :mod:`curate.outputs` (ownership of
a prefix by its manifest, the lock, ``--overwrite`` deleting only the keys curate wrote), the stage
hooks that publish each unit's files from a local scratch folder (the ledger lives in the bucket and
the manifest is published last), and ``curate filter`` onto a bucket (copies, never hard links).
The URI layer itself is :mod:`curate.storage`."""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import tempfile
import time
import uuid
import logging
from pathlib import Path
from typing import Any, Iterable, Iterator

from .errors import CurateError, OutputRefused, StageError
from .output_lock import _alive, _proc_start
from .outputs import check_config, ledger_files
from .storage import (LEDGER, LOCK, MANIFEST, _fs, _key, is_remote, is_temp_key, listing, local_copy, publish, publish_tree, read_json, remove)

log = logging.getLogger(__name__)


def scratch_for(uri: str) -> Path:
    """The driver's local scratch folder of the output ``uri`` (wiped when a run claims it)."""
    base = Path(os.environ.get("CURATE_SCRATCH") or Path(tempfile.gettempdir()) / "curate-scratch")
    return base / _key(uri)


def rank_scratch(uri: str, rank: int) -> Path:
    """A training rank's own folder for the output ``uri`` (``$CURATE_WORKER_SCRATCH`` or the temp dir):
    ranks on one node do not share it, and nodes share nothing."""
    base = Path(os.environ.get("CURATE_WORKER_SCRATCH") or tempfile.gettempdir())
    return base / f"curate-train-{_key(uri)}-rank{rank}"


class RemoteClaim:
    """An output prefix checked, locked and ready for a stage (the bucket twin of outputs.Claim)."""

    def __init__(self, uri: str, owned: tuple[str, ...], prior_files: list[str], foreign: dict[str, str]):
        self.uri, self.owned = uri, owned
        self.prior_files = prior_files
        self.foreign = foreign  # rel -> etag of objects under the owned paths that were not the stage's

    def listing(self) -> list[str]:
        now = owned_objects(self.uri, self.owned)
        return sorted(r for r, et in now.items() if self.foreign.get(r) != et)


def owned_objects(uri: str, owned: Iterable[str]) -> dict[str, str]:
    """{rel: etag} of the objects under the ``owned`` paths (curate's temporary keys left out)."""
    owned = tuple(dict.fromkeys(owned))
    return {r: v["etag"] for r, v in listing(uri).items()
            if not is_temp_key(r) and any(r == o or r.startswith(o.rstrip("/") + "/") for o in owned)}


def check_remote_location(uri: str, guarded: Iterable[tuple[str, Any]]) -> None:
    u = uri.rstrip("/") + "/"
    for what, g in guarded:
        if g is None or not is_remote(g):
            continue
        gg = str(g).rstrip("/") + "/"
        if u.startswith(gg) or gg.startswith(u):
            raise OutputRefused(f"{uri}: is, lies inside or contains the {what} {g}; choose another output")


def inspect_remote(uri: str, stage: str) -> dict | None:
    """The prefix's manifest (None: nothing there); refuses a prefix curate did not write or another
    stage's (:func:`curate.outputs.inspect_output` on the bucket listing)."""
    m = read_json(f"{uri}/{MANIFEST}")
    if m is None:
        foreign = [r for r in listing(uri) if not is_temp_key(r) and r != LOCK]
        if foreign:
            raise OutputRefused(f"{uri}: not empty (holds {foreign[0]!r}) and has no {MANIFEST}, so curate did "
                                "not write it; curate writes only prefixes it wrote — choose an empty or new one")
        return None
    if m.get("stage") != stage:
        raise OutputRefused(f"{uri}: holds `curate {m.get('stage')}` output, not {stage} output; choose another")
    return m


class RemoteLock:
    """``_lock.json`` in the bucket: pid, host, start of the writer. It is created with a conditional
    write (``If-None-Match: *``), so of two runs started in the same instant one wins and the other is
    refused; a lock of a gone process on this host is taken over (checked, deleted, created again
    conditionally). A filesystem without conditional writes gets check-then-write, and a read-back
    of the lock catches a server that ignores the condition."""

    def __init__(self, uri: str):
        self.uri = f"{uri}/{LOCK}"
        self.me: dict | None = None

    def check(self, info: dict | None = None) -> None:
        info = read_json(self.uri) if info is None else info
        if info is not None and _alive(info):
            raise OutputRefused(f"{self.uri.rsplit('/', 1)[0]}: being written by another curate run (pid "
                                f"{info.get('pid')} on {info.get('host')} since {info.get('since')}); wait for it, "
                                f"or delete {self.uri} if that run is gone")

    def __enter__(self) -> "RemoteLock":
        self.me = {"pid": os.getpid(), "host": socket.gethostname(), "start": _proc_start(os.getpid()),
                   "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "nonce": uuid.uuid4().hex}
        fs, p = _fs(self.uri)
        body = json.dumps(self.me).encode()
        for _ in range(3):
            try:
                fs.pipe_file(p, body, mode="create")
            except FileExistsError:
                held = read_json(self.uri)
                self.check(held)  # raises while its holder runs
                if held is not None:  # a gone holder's lock: delete it; the next conditional create decides
                    remove(self.uri.rsplit("/", 1)[0], [LOCK])
                continue
            except TypeError:  # no conditional writes on this filesystem
                self.check()
                fs.pipe_file(p, body)
            if (read_json(self.uri) or {}).get("nonce") != self.me["nonce"]:
                self.me = None
                self.check()
                raise OutputRefused(f"{self.uri.rsplit('/', 1)[0]}: another curate run took the lock at the same "
                                    "moment; rerun when it is done")
            return self
        raise OutputRefused(f"{self.uri}: could not take the lock (another run keeps taking it); rerun")

    def __exit__(self, *exc) -> None:
        cur = read_json(self.uri)
        if cur and self.me and cur.get("nonce") == self.me["nonce"]:
            remove(self.uri.rsplit("/", 1)[0], [LOCK])


def preflight_remote(uri: str, stage: str, guarded, *, overwrite: bool, config_hash: str | None,
                     lock: bool = True) -> dict | None:
    """:func:`curate.outputs.preflight` on the bucket (nothing written); a bucket that cannot be
    reached (credentials, endpoint) is one line, before Ray starts."""
    try:
        return _preflight_remote(uri, stage, guarded, overwrite=overwrite, config_hash=config_hash, lock=lock)
    except (OutputRefused, CurateError):
        raise
    except Exception as exc:
        raise StageError(f"{uri}: the output cannot be checked ({type(exc).__name__}: "
                         f"{(str(exc).splitlines() or [''])[0]}); check AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / "
                         "AWS_ENDPOINT_URL and the bucket") from exc


def _preflight_remote(uri: str, stage: str, guarded, *, overwrite: bool, config_hash: str | None,
                      lock: bool = True) -> dict | None:
    check_remote_location(uri, guarded)
    m = inspect_remote(uri, stage)
    if lock:
        RemoteLock(uri).check()
    check_config(uri, stage, m, overwrite=overwrite, config_hash=config_hash, what="keys")
    return m


@contextlib.contextmanager
def open_remote_output(stage, *, overwrite: bool, config_hash: str, owned: Iterable[str]) -> Iterator[RemoteClaim]:
    """:func:`curate.outputs.open_output` for an output in a bucket: check, lock, clear the listed
    keys on --overwrite, drop curate's stale temporary keys, wipe the local scratch folder and fill
    it with the bucket's ledger (what is done), publish a first manifest when there is none."""
    uri = stage.remote_out
    owned = tuple(dict.fromkeys([*owned, MANIFEST, LEDGER, "errors.parquet"]))
    guarded = list(stage.guarded_paths())
    preflight_remote(uri, stage.name, guarded, overwrite=overwrite, config_hash=config_hash)
    with RemoteLock(uri):
        m = preflight_remote(uri, stage.name, guarded, overwrite=overwrite, config_hash=config_hash, lock=False)
        objs = listing(uri)
        scratch = Path(stage.out_dir)
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        fs, p = _fs(uri)
        for r in objs:  # the ledger decides what is done: read from the local copy
            if r.startswith(LEDGER + "/") and r.endswith(".json"):
                (scratch / LEDGER).mkdir(exist_ok=True)
                fs.get_file(f"{p}/{r}", str(scratch / r))
        led = ledger_files(scratch)
        if m is not None and overwrite:
            listed = m.get("files") if isinstance(m.get("files"), list) else list(owned_objects(uri, owned))
            gone = remove(uri, (set(listed) | led) - {MANIFEST})
            log.info("%s: --overwrite removed %d objects of the earlier %s run", uri, len(gone), stage.name)
            shutil.rmtree(scratch / LEDGER, ignore_errors=True)
            m, objs = None, listing(uri)
        remove(uri, [r for r in objs if is_temp_key(r)])
        if m is None:
            before = owned_objects(uri, owned)
            (scratch / MANIFEST).write_text(json.dumps({"stage": stage.name, "status": "claimed",
                                                        "config_hash": config_hash, "files": [MANIFEST]}))
            publish(scratch / MANIFEST, f"{uri}/{MANIFEST}")
            claim = RemoteClaim(uri, owned, [MANIFEST], {k: v for k, v in before.items() if k != MANIFEST})
        else:
            listed = m.get("files")
            now = owned_objects(uri, owned)
            ours = set(listed) if isinstance(listed, list) else set(now)
            ours |= led | {MANIFEST}
            claim = RemoteClaim(uri, owned, sorted(r for r in ours if r in now),
                                {r: et for r, et in now.items() if r not in ours})
        try:
            yield claim
        finally:
            shutil.rmtree(scratch, ignore_errors=True)


def publish_files(stage, *rels: str) -> None:
    """Files a driver wrote under its scratch folder (the manifest, a ledger entry) to the bucket."""
    if getattr(stage, "remote_out", None):
        for r in rels:
            publish(Path(stage.out_dir) / r, f"{stage.remote_out}/{r}")


def snapshot(stage) -> dict[str, tuple[int, int]]:
    root = Path(stage.out_dir)
    return {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()} if root.is_dir() else {}


def publish_changed(stage, before: dict[str, tuple[int, int]]) -> list[str]:
    """The files the driver wrote or changed since ``before`` (not the manifest: it goes last; nor a lock)."""
    now = snapshot(stage)
    rels = [r for r, st in sorted(now.items()) if before.get(r) != st and r not in (MANIFEST, LOCK)
            and not is_temp_key(r)]
    publish_files(stage, *rels)
    return rels


def fetch_parts(stage, results) -> None:
    """The unit outputs a stage's finalize reads (``stage.finalize_reads``: path prefixes) from the
    bucket into the driver's scratch folder."""
    pre = tuple(getattr(stage, "finalize_reads", ()) or ())
    if not pre:
        return
    fs, p = _fs(stage.remote_out)
    for r in results:
        for rel in r.outputs:
            if rel.startswith(pre):
                dest = Path(stage.out_dir) / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                fs.get_file(f"{p}/{rel}", str(dest))


def worker_scratch(stage) -> None:
    """Inside an actor: the stage writes its units under this actor's own temporary folder
    (``$CURATE_WORKER_SCRATCH`` or the temp dir; no output folder shared with the driver or the
    other nodes). Folders of actors that are gone (same host) are removed first."""
    base = Path(os.environ.get("CURATE_WORKER_SCRATCH") or tempfile.gettempdir())
    base.mkdir(parents=True, exist_ok=True)
    host = re.sub(r"[^A-Za-z0-9.-]", "_", socket.gethostname())
    for d in base.glob(f"curate-unit-{host}-*"):
        with contextlib.suppress(ValueError, IndexError):
            pid = int(d.name[len(f"curate-unit-{host}-"):].split("-")[0])
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                shutil.rmtree(d, ignore_errors=True)
            except PermissionError:
                pass
    stage.out_dir = Path(tempfile.mkdtemp(prefix=f"curate-unit-{host}-{os.getpid()}-", dir=base))
    reads = tuple(getattr(stage, "worker_reads", ()) or ())
    if reads:  # what the driver's plan() wrote and the workers load (encode: the saved encoders)
        fs, p = _fs(stage.remote_out)
        for rel in listing(stage.remote_out):
            if rel.startswith(reads) and not is_temp_key(rel):
                dest = stage.out_dir / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                fs.get_file(f"{p}/{rel}", str(dest))


def publish_unit(stage, result) -> None:
    """Inside an actor, after a unit: its outputs to the bucket (:func:`publish`), the local copies
    removed. Raises when an upload fails (the actor then fails the unit: the ledger does not record
    it, so it reruns next time)."""
    if not result.ok:
        return
    for rel in result.outputs:
        local = Path(stage.out_dir) / rel
        if local.is_file():
            publish(local, f"{stage.remote_out}/{rel}")
            local.unlink()


# ============================================================================ curate filter

QUALITY_FILES = ("values.parquet", "chunks.parquet", "episodes.parquet", "segments.parquet", MANIFEST)
COPY_LINE = ("filter: the output is in an object store: video and data files are copied (uploaded), not "
             "hard-linked{compact}")


def filter_anywhere(run_filter, quality_dir, out, cfg, *, catalog=None, sources=None, recipe=None,
                    overwrite: bool = False, echo=None) -> dict:
    """``run_filter`` where the quality folder, the catalog, a source or the output is a URI.

    Inputs in a bucket are read from local read-only copies (a source whole: its files are copied
    into the output anyway); an output in a bucket is written under a local scratch folder with
    copies (or ``--compact``), then published key by key (temporary key, then copy), the manifest
    last; keys the earlier filter run listed and this one did not write are deleted, no others."""
    import dataclasses

    srcs = dict(sources or {})
    rec_srcs = [s for s in (recipe or {}).get("sources") or []]
    remote_in = [p for p in [quality_dir, catalog, *srcs.values(), *(s.get("path") for s in rec_srcs)] if is_remote(p)]
    if not remote_in and not is_remote(out):
        return run_filter(quality_dir, out, cfg, catalog=catalog, sources=sources, recipe=recipe, overwrite=overwrite)
    qlocal, ing = quality_dir, None
    where: dict[str, str] = {}  # {local copy: URI}: what the report and the configuration name

    def copied(uri, **kw) -> str:
        c = local_copy(uri, **kw)
        where.update({str(c): str(uri).rstrip("/"), str(Path(c).resolve()): str(uri).rstrip("/")})
        return str(c)

    if is_remote(quality_dir):
        qlocal = copied(quality_dir, include=QUALITY_FILES)
        ing = ((read_json(f"{str(quality_dir).rstrip('/')}/{MANIFEST}") or {}).get("inputs") or {}).get("ingest")
    if catalog is None and is_remote(ing):
        catalog = ing
    ing_inputs: dict = {}
    if is_remote(catalog):
        cat = str(catalog).rstrip("/")
        if not cat.endswith(".parquet"):
            ing_inputs = (read_json(f"{cat}/{MANIFEST}") or {}).get("inputs") or {}
            cat = f"{cat}/episodes.parquet"
        catalog = copied(cat)
    # every source root that is a URI (recipe, ingest manifest, --source) -> its local copy
    named = {s["name"]: s.get("path") for s in rec_srcs}
    named.update({n: s.get("path") for n, s in ing_inputs.items() if isinstance(s, dict)})
    named.update(srcs)
    for name, p in named.items():
        if is_remote(p):
            srcs[name] = copied(p)
    if not is_remote(out):
        return run_filter(qlocal, out, cfg, catalog=catalog, sources=srcs, recipe=recipe, overwrite=overwrite,
                          where=where)

    uri = str(out).rstrip("/")
    check_remote_location(uri, [("input quality folder", quality_dir), ("catalog", catalog)]
                          + [(f"source dataset root of {n!r}", p) for n, p in named.items()])
    if echo is not None:
        echo(COPY_LINE.format(compact=" (--compact: only the kept packets)" if cfg.compact else ""))
    old = inspect_remote(uri, "filter")
    if old is not None and overwrite:  # the whole output is replaced: only when it holds nothing but its own keys
        listed = set(old.get("files") or [MANIFEST])
        extra = sorted(r for r in listing(uri) if r not in listed and r != LOCK and not is_temp_key(r))
        if extra:
            raise OutputRefused(f"{uri}: holds {len(extra)} objects the earlier filter run did not write (e.g. "
                                f"{extra[0]!r}); --overwrite replaces only curate's own keys: move them away or "
                                "choose another output")
    with RemoteLock(uri):
        scratch = scratch_for(uri)
        shutil.rmtree(scratch, ignore_errors=True)
        local_out = scratch / "out"
        if old is not None:  # run_filter decides "already done" / "--overwrite needed" from these two
            local_out.mkdir(parents=True)
            fs, p = _fs(uri)
            for r in (MANIFEST, "filter_report.json"):
                with contextlib.suppress(FileNotFoundError):
                    fs.get_file(f"{p}/{r}", str(local_out / r))
            with contextlib.suppress(OSError, ValueError):  # only what was fetched is there to replace
                m = json.loads((local_out / MANIFEST).read_text())
                m["files"] = sorted(x.name for x in local_out.iterdir())
                (local_out / MANIFEST).write_text(json.dumps(m))
        try:
            rep = run_filter(qlocal, local_out, dataclasses.replace(cfg, hardlink=False), catalog=catalog,
                             sources=srcs, recipe=recipe, overwrite=overwrite, where=where)
            if rep.get("already_done"):
                return rep
            old_files = set((old or {}).get("files") or [])
            if old is not None:  # still ours while the new files go up
                claimed = scratch / "claimed.json"
                claimed.write_text(json.dumps({**old, "status": "claimed"}))
                publish(claimed, f"{uri}/{MANIFEST}")
            new = publish_tree(local_out, uri)
            remove(uri, old_files - set(new))
            return rep
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
