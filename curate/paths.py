"""Path safety helpers for reading untrusted source datasets.

Every relative path that comes out of dataset metadata (LeRobot path templates,
RoboReward ``file_name``, a video-folder manifest ``path``, EgoDex file names) goes
through :func:`safe_join` before it is opened.
"""
from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from curate.sources.errors import PathEscapes

__all__ = ["safe_join", "check_relative"]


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
    if real != rroot and not real.startswith(rroot.rstrip(os.sep) + os.sep):
        raise PathEscapes(f"path {os.fspath(rel)!r} resolves to {real}, outside the source root {rroot}")
    return Path(joined)
