"""Video-folder reader: ``*.mp4`` files under the root + a manifest.

Manifest: ``options.manifest`` (a file name relative to the root) or the first of
``manifest.jsonl``, ``manifest.csv``, ``metadata.jsonl``, ``metadata.csv``. Columns:
``path`` (or ``file_name``; relative to the root), ``task``; optional ``split`` (then
``cfg.splits`` filters), ``camera``, ``embodiment``; every other column becomes a label
(CSV cells coerced: true/false, ints, floats, empty -> None).

``source_id`` = ``video_path`` = the normalised relative path.
"""
from __future__ import annotations

import csv
import json
import os
from typing import Iterator

from curate.paths import check_relative
from curate.sources._files import FileReaderBase, coerce
from curate.sources.base import EpisodeRef, ListingError
from curate.sources.errors import BadMetadata, MissingInstruction, SourceError

_DEFAULT_MANIFESTS = ("manifest.jsonl", "manifest.csv", "metadata.jsonl", "metadata.csv")
_RESERVED = {"path", "file_name", "task", "split", "camera", "embodiment"}


def _rows(path: str) -> Iterator[tuple[int, dict | Exception]]:
    is_csv = path.endswith(".csv")
    header = None
    with open(path, "rb") as f:
        for n, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            try:
                text = raw.decode("utf-8-sig" if n == 1 else "utf-8")
            except UnicodeDecodeError as e:
                yield n, MissingInstruction(f"{path}:{n}: line is not valid UTF-8 ({e})")
                continue
            if is_csv:
                cells = next(csv.reader([text]))
                if header is None:
                    header = [c.strip() for c in cells]
                    continue
                if len(cells) != len(header):
                    yield n, BadMetadata(f"{path}:{n}: {len(cells)} cells, header has {len(header)}")
                    continue
                yield n, {k: (v if k in ("path", "file_name", "task") else coerce(v)) for k, v in zip(header, cells)}
            else:
                try:
                    obj = json.loads(text)
                except json.JSONDecodeError as e:
                    yield n, BadMetadata(f"{path}:{n}: not valid JSON ({e.msg})")
                    continue
                yield n, obj if isinstance(obj, dict) else BadMetadata(f"{path}:{n}: not a JSON object")


class VideoFolderReader(FileReaderBase):
    family = "videofolder"

    def _manifest(self) -> str | None:
        name = self.cfg.options.get("manifest")
        cands = [name] if name else list(_DEFAULT_MANIFESTS)
        for c in cands:
            p = os.path.join(self.root, check_relative(c))
            if os.path.isfile(p):
                return p
        return None

    def list_episodes(self) -> Iterator[EpisodeRef | ListingError]:
        if not os.path.isdir(self.root):
            yield ListingError(self.cfg.name, "MissingMetadata", f"{self.root}: source root does not exist")
            return
        try:
            mp = self._manifest()
        except SourceError as e:
            yield ListingError(self.cfg.name, type(e).__name__, str(e))
            return
        if mp is None:
            want = self.cfg.options.get("manifest") or " / ".join(_DEFAULT_MANIFESTS)
            yield ListingError(self.cfg.name, "MissingMetadata", f"{self.root}: no manifest ({want})")
            return
        want_splits = set(self.cfg.splits)
        n_ok = 0
        for n, row in _rows(mp):
            uid = f"{self.cfg.name}:{os.path.basename(mp)}:{n}"
            try:
                if isinstance(row, Exception):
                    raise row
                rel = row.get("path", row.get("file_name"))
                if not isinstance(rel, str) or not rel:
                    raise BadMetadata(f"{mp}:{n}: no 'path'")
                rel = check_relative(rel)
                uid = f"{self.cfg.name}:{rel}"
                task = row.get("task")
                if not isinstance(task, str) or not task.strip():
                    raise MissingInstruction(f"{mp}:{n}: no 'task' for {rel}")
                split = row.get("split")
                if split is not None and "*" not in want_splits and str(split) not in want_splits:
                    continue
                vrel, facts = self._video(rel)
                labels = {k: v for k, v in row.items() if k not in _RESERVED}
                n_ok += 1
                yield EpisodeRef(dataset=self.cfg.name, format="videofolder", source_id=vrel, episode_index=None,
                                 task=task, camera=row.get("camera"), video_path=vrel, from_timestamp=0.0,
                                 to_timestamp=None, split=None if split is None else str(split),
                                 embodiment=self.cfg.embodiment or row.get("embodiment"), labels=labels, **facts)
            except SourceError as e:
                yield ListingError(uid, type(e).__name__, str(e))
        if n_ok == 0:
            yield ListingError(self.cfg.name, "EmptySource", f"{mp}: no episodes listed")
