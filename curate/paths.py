"""Path safety helpers for reading untrusted source datasets.

The policy, for every read, link and copy of a source file: nothing whose real path
(symlinks resolved) lies outside the source dataset root is read, linked or copied.

* Every relative path that comes out of dataset metadata (LeRobot path templates,
  RoboReward ``file_name``, a video-folder manifest ``path``, EgoDex file names) goes
  through :func:`safe_join` before it is opened;
* a path built some other way (a glob, a walk) goes through :func:`resolve_inside`;
* a whole tree is listed with :func:`walk_inside`, which follows symlinked folders only
  while they stay inside the root and reports every entry that leaves it;
* a file is linked or copied by its real path, so an output never holds a symlink into
  a source.
"""
from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from curate.errors import PathEscapes

__all__ = ["safe_join", "check_relative", "is_within", "resolve_inside", "walk_inside"]


def check_relative(rel: str | os.PathLike) -> str:
    """Lexical check of a metadata path: must be relative, no ``..``, no drive, no NUL.

    Returns the normalised posix form (``a/b/c.mp4``). Raises :class:`PathEscapes`.
    """
    s = os.fspath(rel)
    if not isinstance(s, str):
        raise PathEscapes(f"path {s!r} is not a string")
    if s == "" or "\x00" in s:
        raise PathEscapes(f"path {s!r} is empty or contains NUL")
    if s.startswith(("/", "\\")) or PureWindowsPath(s).drive or PureWindowsPath(s).is_absolute():
        raise PathEscapes(f"path {s!r} is absolute")
    parts = PurePosixPath(s.replace("\\", "/")).parts
    if any(p == ".." for p in parts):
        raise PathEscapes(f"path {s!r} contains '..'")
    return "/".join(p for p in parts if p != ".")


def safe_join(root: str | os.PathLike, rel: str | os.PathLike, *, resolved_root: str | None = None) -> Path:
    """Join ``rel`` onto ``root`` and guarantee the result stays inside ``root``.

    Rejects (with :class:`PathEscapes`): absolute paths, ``..`` components, and paths
    whose real path (symlinks resolved, also for a file that does not exist yet)
    leaves the real path of ``root``. ``resolved_root`` lets hot loops pass
    ``os.path.realpath(root)`` once.
    """
    norm = check_relative(rel)
    rroot = resolved_root if resolved_root is not None else os.path.realpath(os.fspath(root))
    joined = os.path.join(os.fspath(root), norm)
    real = os.path.realpath(joined)
    if not is_within(real, rroot):
        raise PathEscapes(f"path {os.fspath(rel)!r} resolves to {real}, outside the source root {rroot}")
    return Path(joined)


def is_within(path: str, root: str) -> bool:
    """Whether the real path ``path`` is ``root`` or lies below it (both already real paths)."""
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def resolve_inside(root: str | os.PathLike, path: str | os.PathLike, *, resolved_root: str | None = None) -> str:
    """The real path of ``path`` (a path under ``root``); :class:`PathEscapes` when it resolves
    outside the real path of ``root``."""
    rroot = resolved_root if resolved_root is not None else os.path.realpath(os.fspath(root))
    real = os.path.realpath(os.fspath(path))
    if not is_within(real, rroot):
        raise PathEscapes(f"{os.fspath(path)} resolves to {real}, outside the source root {rroot}")
    return real


def walk_inside(root: str | os.PathLike, tops: tuple[str, ...] | None = None
                ) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """Every file of the tree under ``root`` (only the top-level entries in ``tops``, when given).

    Returns ``(files, escapes)``: ``files`` are (relative path, real path) of the files whose
    real path lies inside the root — symlinked files and folders that resolve inside it are
    followed (a folder link back into its own ancestors is not: no cycles); ``escapes`` are
    (relative path, real path) of the symlinked files and folders that resolve outside it, and
    of dangling links, never followed."""
    root = os.fspath(root)
    rroot = os.path.realpath(root)
    files: list[tuple[str, str]] = []
    escapes: list[tuple[str, str]] = []

    def visit(rel_dir: str, stack: tuple[str, ...]) -> None:
        d = os.path.join(root, rel_dir) if rel_dir else root
        with os.scandir(d) as it:
            entries = sorted(it, key=lambda e: e.name)
        for e in entries:
            rel = os.path.join(rel_dir, e.name) if rel_dir else e.name
            if not rel_dir and tops is not None and e.name not in tops:
                continue
            link = e.is_symlink()
            real = os.path.realpath(e.path) if link else os.path.join(stack[-1], e.name)
            if link and (not is_within(real, rroot) or not os.path.exists(real)):
                escapes.append((rel, real))
            elif e.is_dir():
                if real not in stack and len(stack) < 64:
                    visit(rel, stack + (real,))
            elif e.is_file():
                files.append((rel, real))

    visit("", (rroot,))
    return files, escapes


def files_inside(root: str | os.PathLike, sub: str, suffix: str) -> tuple[list[Path], list[str]]:
    """Files ending in ``suffix`` under ``root/sub`` (sorted, by their path under the root) that
    resolve inside ``root``, and the relative paths under ``sub`` of the entries that do not
    (never followed): :func:`walk_inside` for one subfolder, as ``rglob`` would list it."""
    top = Path(sub).parts[0]
    prefix = Path(sub).as_posix().rstrip("/") + "/"
    files, escapes = walk_inside(root, (top,))
    keep = [Path(root) / rel for rel, _ in files if Path(rel).as_posix().startswith(prefix) and rel.endswith(suffix)]
    bad = [rel for rel, _ in escapes if (Path(rel).as_posix() + "/").startswith(prefix)
           or prefix.startswith(Path(rel).as_posix() + "/")]  # the folder itself, or one above it
    return keep, bad
