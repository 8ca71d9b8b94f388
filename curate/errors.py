"""Expected error classes: problems with the user's inputs, not bugs.

The command line (:mod:`curate.cli`) prints each as one line,
``error: <what> — <file>: <why>``, and exits 2; ``--verbose`` adds the traceback.
Nothing here imports the rest of curate (the bottom floor of the package).
"""
from __future__ import annotations

import errno
import os


class CurateError(Exception):
    """``what`` went wrong with ``file`` (a path, or None) because ``why``."""

    def __init__(self, what: str, file: str | os.PathLike | None = None, why: str = ""):
        self.what, self.file, self.why = what, (os.fspath(file) if file is not None else None), why
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.file is None:
            return f"{self.what}: {self.why}" if self.why else self.what
        return f"{self.what} — {self.file}: {self.why}" if self.why else f"{self.what} — {self.file}"

    def __reduce__(self):  # survives pickling through Ray with its fields
        return (type(self), (self.what, self.file, self.why))


class StageError(Exception):
    """A problem that stops a stage before it does any work (bad output folder, …).
    ``curate.stage`` re-exports it."""


class OutputRefused(StageError):
    """An output folder curate will not write (location, ownership, lock): exit 2, one line."""


class CheckpointError(CurateError):
    """A model / encoder file that cannot be used (format, header, shapes, missing)."""


class InputError(CurateError):
    """An input file of a stage that is unreadable or holds unusable values."""


class FrameStoreError(CurateError):
    """A frame-store shard that is truncated or corrupt."""


class ClusterUnreachable(CurateError):
    """``--address`` names a Ray cluster that does not answer in time."""


# ---------------------------------------------------------------- bad source input
# The error classes of the source readers (and of every module that reads a source's files:
# video.py, paths.py, lerobot/meta.py). Every message names the file (or dataset) and the
# problem; ``error_class`` in an ``errors.parquet`` row / a ``ListingError`` is the class name.
# ``curate.sources.errors`` re-exports them.

class SourceError(Exception):
    """Base of every error a source reader raises on bad input."""


class MissingMetadata(SourceError):
    """A required metadata file (``meta/info.json``, ``tasks``, a manifest, ...) is missing."""


class BadMetadata(SourceError):
    """A metadata file exists but is malformed or inconsistent (bad JSON, wrong fps, missing feature, ...)."""


class PathEscapes(SourceError):
    """A path from metadata escapes the dataset root (``..``, absolute, or symlink outside)."""


class MissingVideo(SourceError):
    """The video file an episode points at does not exist."""


class VideoDecodeError(SourceError):
    """Container unreadable, truncated, zero frames, or decoding failed."""


class LengthMismatch(SourceError):
    """The metadata/parquet frame count and the video frame count disagree beyond tolerance."""


class MissingInstruction(SourceError):
    """No usable task/instruction text for an episode (absent, 'description unavailable', non-UTF-8)."""


class EmptySource(SourceError):
    """The source root exists but contains no episodes."""


class DuplicateEpisode(BadMetadata):
    """The metadata lists the same episode twice (the first listing is kept)."""


class NonFiniteFeature(SourceError):
    """A float feature of an episode (observation.state, action, ...) holds NaN or inf."""


_OS_WHAT = {errno.EACCES: "permission denied", errno.EPERM: "permission denied",
            errno.EROFS: "read-only file system", errno.ENOTDIR: "not a folder",
            errno.EEXIST: "exists and is not a folder", errno.EISDIR: "is a folder",
            errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.ENOENT: "not found"}


def first_line(exc: BaseException) -> str:
    """An exception's message as one line (its first), or its class name when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def os_error_line(exc: OSError) -> str:
    """An OSError as ``<what> — <file>: <why>`` (the file it names, when it names one)."""
    what = _OS_WHAT.get(exc.errno or -1, "I/O error")
    why = exc.strerror or str(exc)
    if exc.filename is None:
        return f"{what}: {why}"
    f = os.fspath(exc.filename)
    if exc.filename2 is not None:
        f += f" -> {os.fspath(exc.filename2)}"
    return f"{what} — {f}: {why}"


def with_filename(exc: OSError, path: str | os.PathLike) -> OSError:
    """``exc`` naming ``path`` when it names no file (a write that hit ENOSPC / EIO)."""
    if exc.filename is not None or exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror or os.strerror(exc.errno), os.fspath(path))
