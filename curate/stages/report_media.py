"""Source videos for the report folder: hard-linked (else copied) in, never re-encoded.

The report must keep working when its folder is copied elsewhere, so a page cannot point
at the dataset with an absolute path; it points at ``media/<dataset>/<path in the source>``
inside its own folder. Each file is resolved (symlinks followed) and must lie inside its
dataset root: a link that leads outside the root is refused, not followed.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import PathEscapes
from ..lerobot.meta_writer import link_or_copy
from ..paths import check_relative
from ..storage import is_remote, local_copy

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")

MODES = ("link", "copy", "none")


def safe_name(s: str) -> str:
    """A dataset name as one path component (no separators, no dot-only names)."""
    s = _SAFE.sub("_", str(s)).strip("._") or "dataset"
    return s


@dataclass
class MediaLinker:
    """Brings source video files into ``folder/media``; one copy per distinct file.

    ``mode``: ``link`` (hard link, else a copy where the filesystem refuses one),
    ``copy``, or ``none`` (no video in the report)."""

    folder: Path
    mode: str = "link"
    linked: int = 0
    copied: int = 0
    bytes_linked: int = 0
    bytes_copied: int = 0
    refused: list[str] = field(default_factory=list)
    _done: dict[tuple[str, str], tuple[str | None, str | None]] = field(default_factory=dict)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"videos: {self.mode!r} is not one of {MODES}")

    def add(self, dataset: str, root: str | os.PathLike | None, rel: str | None) -> tuple[str | None, str | None]:
        """-> (path relative to the report folder, None) or (None, why not)."""
        if self.mode == "none":
            return None, "videos not included (--videos none)"
        if not root or not rel:
            return None, "no source root or video path in the catalog"
        key = (dataset, rel)
        if key not in self._done:
            self._done[key] = self._bring(dataset, root, rel)
        return self._done[key]

    def _bring(self, dataset: str, root, rel: str) -> tuple[str | None, str | None]:
        if is_remote(root):  # a bucket source: the object under its root, from the read-only cache
            try:
                inside = Path(check_relative(rel))
                src = local_copy(f"{str(root).rstrip('/')}/{inside.as_posix()}")
            except (PathEscapes, OSError) as e:
                self.refused.append(f"{dataset}: {rel}: {e}")
                return None, f"video not found: {rel}"
            return self._place(dataset, src, inside)
        try:
            base = Path(root).resolve(strict=True)
            src = (base / rel).resolve(strict=True)
        except OSError as e:
            self.refused.append(f"{dataset}: {rel}: {e.strerror or e}")
            return None, f"video not found: {rel}"
        if not src.is_relative_to(base) or not src.is_file():
            self.refused.append(f"{dataset}: {rel}: resolves outside the dataset root {base} (or is not a file)")
            return None, f"{rel} resolves outside the dataset root: not linked"
        return self._place(dataset, src, src.relative_to(base))

    def _place(self, dataset: str, src: Path, inside: Path) -> tuple[str, None]:
        dest_rel = Path("media") / safe_name(dataset) / inside
        dest = self.folder / dest_rel
        size = src.stat().st_size
        if link_or_copy(src, dest, allow_link=self.mode == "link") == "linked":
            self.linked += 1
            self.bytes_linked += size
        else:  # --videos copy, another filesystem, or links not allowed
            self.copied += 1
            self.bytes_copied += size
        return dest_rel.as_posix(), None

    def summary(self) -> dict:
        return {"mode": self.mode, "files_linked": self.linked, "files_copied": self.copied,
                "bytes_linked": self.bytes_linked, "bytes_copied": self.bytes_copied, "refused": list(self.refused)}
