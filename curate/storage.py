"""Object-store URIs beside local paths: the one helper layer (``s3://bucket/prefix`` or any fsspec URL).

A local path keeps exactly the code paths it had; a URI goes through fsspec (``url_to_fs``; ``s3://``
needs the ``s3`` extra: s3fs). Credentials and endpoint come from the standard environment variables
(``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL`` / ``AWS_ENDPOINT_URL_S3``).

* reading — :func:`open_ranged` (a file object that reads byte ranges on demand: PyAV seeks into a
  long video without downloading it; :class:`RangedFile` counts the bytes it fetched),
  :func:`local_copy` (a file or folder downloaded once into a read-only cache keyed by URI + ETags:
  checkpoints, VAE / Wan folders, a source's metadata, a frame-store shard);
* writing a stage's output — a stage writes under a local scratch folder; :func:`publish` uploads a
  finished file to a temporary key beside its final key and copies it there (a reader sees the old
  object or the whole new one); the ledger lives in the bucket and decides what is done; the manifest
  is published last (:func:`open_remote_output`, :func:`publish_unit`, :func:`publish_changed`);
* ownership — the rules of :mod:`curate.outputs` over the bucket listing: a prefix is written only
  when empty or holding this stage's manifest; ``--overwrite`` deletes only the keys the manifest
  lists (and the ledger's); never a key curate did not write.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import shutil
import stat
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Iterable, Iterator

from .errors import InputError

log = logging.getLogger(__name__)

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://")
MANIFEST, LEDGER, LOCK = "_manifest.json", "_ledger", "_lock.json"
_TEMP = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]{8}$")


# ============================================================================ URIs

def is_remote(p: Any) -> bool:
    """Whether ``p`` is a URL fsspec opens (``s3://…``, ``gs://…``, ``memory://…``); ``file://`` and
    every ``Path`` are local."""
    if p is None or isinstance(p, os.PathLike):
        return False
    m = _SCHEME.match(str(p))
    return bool(m) and m.group(1).lower() not in ("file", "local")


def join(base: str | os.PathLike, *parts: str) -> str | Path:
    """``base/part/…``: a ``str`` URI for a URI (``Path`` would fold ``s3://`` to ``s3:/``), else a Path."""
    if not is_remote(base):
        return Path(base).joinpath(*parts)
    return "/".join([str(base).rstrip("/"), *(p.strip("/") for p in parts if p)])


def _fs(uri: str):
    """(filesystem, path without the scheme). One line when the extra is missing."""
    try:
        import fsspec.core

        return fsspec.core.url_to_fs(str(uri))
    except ImportError as exc:
        raise InputError(f"cannot open {uri}: {exc} — install the object-store extra: pip install 'curate[s3]'") \
            from exc


def _fresh(fs, path: str):
    with contextlib.suppress(Exception):
        fs.invalidate_cache(path)
    return fs


def exists(uri: str | os.PathLike) -> bool:
    if not is_remote(uri):
        return os.path.exists(uri)
    fs, p = _fs(uri)
    return _fresh(fs, p).exists(p)


def isfile(uri: str | os.PathLike) -> bool:
    if not is_remote(uri):
        return os.path.isfile(uri)
    fs, p = _fs(uri)
    return _fresh(fs, p).isfile(p)


def subfolders(uri: str) -> list[str]:
    """The names of the folders (common prefixes) one level under the prefix ``uri``."""
    fs, p = _fs(uri)
    try:
        found = _fresh(fs, p).ls(p.rstrip("/"), detail=True)
    except FileNotFoundError:
        return []
    return sorted(str(x["name"]).rstrip("/").rsplit("/", 1)[-1] for x in found if x.get("type") == "directory")


def readable(uri: str) -> str | None:
    """Why ``uri`` cannot be read (None: something is there): the driver's check before Ray starts."""
    try:
        fs, p = _fs(uri)
        _fresh(fs, p)
        if fs.isfile(p) or fs.ls(p, detail=False):
            return None
        return f"{uri}: no such object or prefix"
    except FileNotFoundError:
        return f"{uri}: no such object or prefix"
    except PermissionError as exc:
        return f"{uri}: access denied ({exc})"
    except Exception as exc:  # no credentials, no endpoint, no bucket, …: one line
        return f"{uri}: cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"


def listing(uri: str) -> dict[str, dict]:
    """{path relative to ``uri``: {"size", "etag"}} of every object under the prefix ``uri``."""
    fs, p = _fs(uri)
    _fresh(fs, p)
    p = p.rstrip("/")
    try:
        found = fs.find(p, detail=True)
    except FileNotFoundError:
        return {}
    out = {}
    for k, info in found.items():
        if info.get("type") == "directory" or not k.startswith(p + "/"):
            continue
        out[k[len(p) + 1:]] = {"size": int(info.get("size") or 0),
                               "etag": str(info.get("ETag") or info.get("etag") or info.get("mtime") or "")}
    return out


def read_json(uri: str) -> dict | None:
    fs, p = _fs(uri)
    try:
        with _fresh(fs, p).open(p, "rb") as f:
            d = json.loads(f.read().decode())
    except FileNotFoundError:
        return None
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


# ============================================================================ reading

class RangedFile(io.RawIOBase):
    """A read-only, seekable file over an fsspec file: every read fetches only the bytes asked
    for (plus the fsspec block); ``bytes_read`` / ``reads`` count what came over the wire."""

    def __init__(self, uri: str, block_size: int = 1 << 18):
        super().__init__()
        fs, p = _fs(uri)
        self.uri = str(uri)
        self._f = fs.open(p, "rb", block_size=block_size, cache_type="blockcache")
        self.size = int(self._f.size)
        self.bytes_read = 0
        self.reads = 0
        fetch = self._f._fetch_range

        def counted(start, end):
            data = fetch(start, end)
            self.bytes_read += len(data)
            self.reads += 1
            return data

        self._f.cache.fetcher = counted  # the cache calls this for every range it lacks

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        data = self._f.read(len(b))
        b[:len(data)] = data
        return len(data)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._f.close()
        super().close()

    def __str__(self) -> str:  # error messages name the object
        return self.uri


def open_ranged(uri: str, block_size: int = 1 << 18) -> RangedFile:
    """A seekable reader of one object that never downloads it whole (PyAV reads through it)."""
    return RangedFile(uri, block_size)


def cache_root() -> Path:
    """``$CURATE_CACHE`` or ``~/.cache/curate/objects``: downloads keyed by URI + ETag."""
    return Path(os.environ.get("CURATE_CACHE") or Path.home() / ".cache" / "curate" / "objects")


def _key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:20]


_ENTRY = re.compile(r"^[0-9a-f]{20}$")  # a cache entry's folder name (_key)


def _used(entry: Path) -> None:
    """Mark a cache entry as just used (its folder's mtime orders :func:`prune_cache`)."""
    with contextlib.suppress(OSError):
        os.utime(entry)


def cache_entries(root: Path | None = None) -> list[dict]:
    """The cache's entries (only folders named as curate names them), least recently used first:
    {path, bytes, used (epoch s), names (what was copied: the names inside)}."""
    root = root or cache_root()
    out = []
    for d in sorted(root.iterdir()) if root.is_dir() else []:
        if not (d.is_dir() and _ENTRY.match(d.name)):
            continue
        files = [f for f in d.rglob("*") if f.is_file()]
        out.append({"path": d, "bytes": sum(f.stat().st_size for f in files), "used": d.stat().st_mtime,
                    "names": sorted(x.name for x in d.iterdir() if not x.name.startswith("."))})
    return sorted(out, key=lambda e: e["used"])


def prune_cache(max_bytes: int | None = None, older_than_s: float | None = None, dry_run: bool = False,
                root: Path | None = None) -> list[dict]:
    """Delete whole cache entries, least recently used first, until the cache holds at most ``max_bytes``
    and none unused for more than ``older_than_s`` (both None: every entry). Only curate's entries are
    touched. An entry a running process still reads must not be pruned: prune between runs. Returns
    the entries deleted (or that would be, with ``dry_run``)."""
    entries = cache_entries(root)
    total = sum(e["bytes"] for e in entries)
    now = time.time()
    gone = []
    for e in entries:
        old = older_than_s is not None and now - e["used"] > older_than_s
        over = max_bytes is not None and total > max_bytes
        if (max_bytes is None and older_than_s is None) or old or over:
            gone.append(e)
            total -= e["bytes"]
            if not dry_run:
                shutil.rmtree(e["path"])  # read-only files in a writable folder: removable
    return gone


def _read_only(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        if p.is_file():
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def local_copy(uri: str | os.PathLike, include: Iterable[str] | None = None,
               siblings: Iterable[str] = ()) -> Path:
    """A local, read-only copy of the object or prefix ``uri`` (a local path is returned as it is).

    Folder: only the keys under the ``include`` prefixes (all when None), laid out as under the
    prefix; ``siblings``: folders beside ``uri`` fetched too (a checkpoint's ``../encoders``), so the
    copy of ``uri`` is ``<cache>/<key>/<name>``. The key hashes the URI and every ETag: a changed
    object gives a new copy; an unchanged one is downloaded once per machine."""
    if not is_remote(uri):
        return Path(uri)
    uri = str(uri).rstrip("/")
    fs, p = _fs(uri)
    name = uri.rsplit("/", 1)[-1]
    if _fresh(fs, p).isfile(p):
        info = fs.info(p)
        dest = cache_root() / _key(uri, info.get("ETag") or info.get("size")) / name
        if not dest.is_file():
            _download_all([(p, dest)], fs)
            _read_only(dest.parent)
        _used(dest.parent)
        return dest
    objs = _objects(uri, include)
    parent = uri.rsplit("/", 1)[0]
    sib = {s: listing(f"{parent}/{s}") for s in siblings}
    if not objs:
        raise FileNotFoundError(f"{uri}: no such object or prefix")
    top = cache_root() / _key(uri, sorted((r, v["etag"]) for r, v in objs.items()),
                              {s: sorted((r, v["etag"]) for r, v in o.items()) for s, o in sib.items()})
    dest = top / name
    if (top / ".complete").is_file():
        _used(top)
        return dest
    pairs = [(f"{p}/{r}", dest / r) for r in objs]
    ppath = p.rsplit("/", 1)[0]
    pairs += [(f"{ppath}/{s}/{r}", top / s / r) for s, o in sib.items() for r in o]
    _download_all(pairs, fs)
    _read_only(top)
    (top / ".complete").write_text("")
    return dest


def rename_paths(x: Any, where: dict[str, str]) -> Any:
    """A JSON value with every string that names a local folder of ``where`` (or a path inside it)
    naming its URI instead: provenance of a run on cached copies names what it read."""
    if isinstance(x, dict):
        return {k: rename_paths(v, where) for k, v in x.items()}
    if isinstance(x, list):
        return [rename_paths(v, where) for v in x]
    if isinstance(x, str):
        for loc, uri in where.items():
            if x == loc or x.startswith(loc.rstrip("/") + "/"):
                return uri + x[len(loc):]
    return x


def copy_stamp(path: str | os.PathLike, where: dict[str, str]) -> str | None:
    """The cache key of the copy ``path`` lies in (it hashes the URI and every ETag: the same on any
    machine for the same objects), or None when ``path`` is not under a copy of ``where``."""
    p = str(Path(path).resolve())
    for loc in where:
        if p == loc or p.startswith(loc.rstrip("/") + "/"):
            return Path(loc).parent.name
    return None


def _objects(uri: str, include: Iterable[str] | None) -> dict[str, dict]:
    """{rel: {"size", "etag"}} under ``uri``: everything, or only the ``include`` entries (a name
    ending in ``/`` is a sub-prefix, listed on its own; another is one object) — a source's
    metadata copy never lists its videos."""
    if include is None:
        return listing(uri)
    fs, p = _fs(uri)
    out: dict[str, dict] = {}
    for inc in include:
        if inc.endswith("/"):
            out.update({f"{inc}{r}": v for r, v in listing(f"{uri}/{inc.rstrip('/')}").items()})
            continue
        try:
            info = _fresh(fs, f"{p}/{inc}").info(f"{p}/{inc}")
        except FileNotFoundError:
            continue
        if info.get("type") != "directory":
            out[inc] = {"size": int(info.get("size") or 0), "etag": str(info.get("ETag") or info.get("size"))}
    return out


def _download_all(pairs: list[tuple[str, Path]], fs) -> None:
    """Each object to its local path, through a temporary name (a reader never sees a partial file)."""
    for src, dest in pairs:
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            fs.get_file(src, str(tmp))
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)


# ============================================================================ writing

def _tmp_key(uri: str) -> str:
    head, name = uri.rsplit("/", 1)
    return f"{head}/.{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def publish(local: str | os.PathLike, uri: str) -> None:
    """Upload ``local`` to a temporary key beside ``uri``, then copy it onto ``uri`` and drop the
    temporary key: the final key holds the old object or the whole new one, never a part."""
    fs, p = _fs(uri)
    tmp = _tmp_key(p)
    fs.put_file(os.fspath(local), tmp)
    try:
        fs.copy(tmp, p)
    finally:
        with contextlib.suppress(FileNotFoundError):
            fs.rm_file(tmp)


def remove(uri: str, rels: Iterable[str]) -> list[str]:
    """Delete ``uri/rel`` for each ``rel`` (missing ones skipped); returns those deleted."""
    fs, p = _fs(uri)
    gone = []
    for rel in sorted(set(rels)):
        with contextlib.suppress(FileNotFoundError):
            fs.rm_file(f"{p.rstrip('/')}/{rel}")
            gone.append(rel)
    return gone


def is_temp_key(rel: str) -> bool:
    return bool(_TEMP.match(rel.rsplit("/", 1)[-1]))


@contextlib.contextmanager
def publishing(out: str | os.PathLike, last: Iterable[str] = (MANIFEST,)) -> Iterator[Path]:
    """The local folder to write the output ``out`` into: ``out`` itself for a path; for a URI a temporary
    folder, published to ``out`` (the ``last`` files after the others) when the block ends without an error."""
    if not is_remote(out):
        yield Path(out)
        return
    with tempfile.TemporaryDirectory(prefix="curate-out-") as tmp:
        yield Path(tmp)
        publish_tree(tmp, str(out), last=last)


def publish_tree(local: str | os.PathLike, uri: str, *, last: Iterable[str] = (MANIFEST,)) -> list[str]:
    """Every file under ``local`` to ``uri`` (:func:`publish`), the ``last`` ones after all others.
    Returns the relative paths."""
    local = Path(local)
    rels = sorted(p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file())
    tail = [r for r in last if r in rels]
    for r in [r for r in rels if r not in tail] + tail:
        publish(local / r, f"{uri.rstrip('/')}/{r}")
    return rels


def weights_file(info: dict) -> Path:
    """The external weights an encoder config names: its local path, or (not on this node) a
    cached copy of the object it was taken from (``weights_uri``)."""
    p = Path(str(info.get("weights_path")))
    if p.exists() or not info.get("weights_uri"):
        return p
    return local_copy(info["weights_uri"])
