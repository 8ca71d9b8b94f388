"""RoboReward reader (OXE + RoboArena sub-datasets).

Layout: ``{split}/metadata.jsonl`` with ``{"file_name": "<sub_dataset>/<episode>.mp4",
"task", "reward": 1..5}`` per line, ``file_name`` relative to the split folder, and the
video at ``{split}/{file_name}`` (verified on ``/work/shared/samples/roboreward``).

* ``source_id`` = ``video_path`` = ``"{split}/{file_name}"`` (unique across splits).
* ``labels``: ``reward`` (int), ``sub_dataset`` (first component of ``file_name``),
  ``view`` ('left' | 'right' | 'wrist' | None).
* ``embodiment``: ``cfg.embodiment`` or the sub-dataset name.

Options: ``sub_datasets`` (allow-list), ``min_reward`` (paper: 5), ``droid_view``
(paper: 'left'; applies to sub-datasets whose name starts with 'droid'),
``keep_unknown_view`` (default True), ``probe`` (see :class:`FileReaderBase`).

View detection (the release's DROID naming is unverified here): a ``view`` or
``camera`` field of the metadata line wins; otherwise the tokens of the ``file_name``
(split on non-alphanumerics, e.g. ``000001_exterior_image_1_left``) are searched for
'left', 'right', 'wrist' (DROID's RLDS keys are ``exterior_image_1_left``,
``exterior_image_2_left``, ``wrist_image_left``: 'wrist' wins over 'left'). DROID files
whose view cannot be told are kept (``keep_unknown_view``) with ``labels.view = None``.
Filtered-out lines are not errors and are not yielded.
"""
from __future__ import annotations

import os
import re
from typing import Iterator

from curate.lerobot.meta import iter_jsonl
from curate.paths import check_relative
from curate.sources._files import FileReaderBase
from curate.sources.base import EpisodeRef, ListingError
from curate.sources.errors import BadMetadata, EmptySource, MissingInstruction, MissingMetadata, SourceError

_TOK = re.compile(r"[^a-z0-9]+")


def detect_view(file_name: str, row: dict | None = None) -> str | None:
    for k in ("view", "camera"):
        v = (row or {}).get(k)
        if isinstance(v, str) and v.strip():
            toks = set(_TOK.split(v.lower()))
            for name in ("wrist", "left", "right"):
                if name in toks:
                    return name
            return v.strip().lower()
    toks = set(_TOK.split(os.path.splitext(file_name)[0].lower()))
    for name in ("wrist", "left", "right"):
        if name in toks:
            return name
    return None


class RoboRewardReader(FileReaderBase):
    family = "roboreward"

    def list_episodes(self) -> Iterator[EpisodeRef | ListingError]:
        opts = self.cfg.options
        allow = set(opts["sub_datasets"]) if opts.get("sub_datasets") else None
        min_reward = opts.get("min_reward")
        droid_view = opts.get("droid_view")
        keep_unknown = bool(opts.get("keep_unknown_view", True))
        if not os.path.isdir(self.root):
            yield ListingError(self.cfg.name, "MissingMetadata", f"{self.root}: source root does not exist")
            return
        n_ok = 0
        for split in self.cfg.splits:
            mp = os.path.join(self.root, split, "metadata.jsonl")
            if not os.path.isfile(mp):
                yield ListingError(f"{self.cfg.name}:{split}", "MissingMetadata", f"{mp}: missing")
                continue
            for n, row in iter_jsonl(mp):
                uid = f"{self.cfg.name}:{split}/metadata.jsonl:{n}"
                try:
                    if isinstance(row, Exception):
                        raise row
                    fn = row.get("file_name")
                    if not isinstance(fn, str):
                        raise BadMetadata(f"{mp}:{n}: 'file_name' missing or not a string")
                    rel = check_relative(fn)
                    uid = f"{self.cfg.name}:{split}/{rel}"
                    task = row.get("task")
                    if not isinstance(task, str) or not task.strip():
                        raise MissingInstruction(f"{mp}:{n}: no 'task' for {fn}")
                    reward = row.get("reward")
                    if isinstance(reward, bool) or not isinstance(reward, (int, float)) or not 1 <= reward <= 5:
                        raise BadMetadata(f"{mp}:{n}: 'reward' must be 1..5, got {reward!r}")
                    parts = rel.split("/")
                    sub = parts[0] if len(parts) > 1 else ""
                    if allow is not None and sub not in allow:
                        continue
                    if min_reward is not None and reward < min_reward:
                        continue
                    view = detect_view(rel, row)
                    if droid_view and sub.lower().startswith("droid"):
                        if view is None and not keep_unknown or view is not None and view != droid_view:
                            continue
                    vrel, facts = self._video(f"{split}/{rel}")
                    n_ok += 1
                    yield EpisodeRef(dataset=self.cfg.name, format="roboreward", source_id=vrel, episode_index=None,
                                     task=task, camera=view, video_path=vrel, from_timestamp=0.0, to_timestamp=None,
                                     split=split, embodiment=self.cfg.embodiment or sub or None,
                                     labels={"reward": int(reward) if float(reward).is_integer() else reward,
                                             "sub_dataset": sub, "view": view}, **facts)
                except SourceError as e:
                    yield ListingError(uid, type(e).__name__, str(e))
        if n_ok == 0:
            yield ListingError(self.cfg.name, "EmptySource",
                               f"{self.root}: no episodes listed for splits {list(self.cfg.splits)}")
