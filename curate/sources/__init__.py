"""Source readers, one module per on-disk family, and the registry by ``cfg.format``.

Formats: ``lerobot`` (auto-detects v2.1 / v3.0 from ``meta/info.json``
``codebase_version``), ``lerobot-v2.1`` / ``lerobot-v3.0`` (forced), ``egodex``,
``roboreward``, ``videofolder``.
"""
from __future__ import annotations

import os
from typing import Iterable, Iterator

from curate.sources.base import EpisodeRef, ListingError, SourceConfig, SourceReader, make_episode_key
from curate.sources.errors import *  # noqa: F401,F403
from curate.sources.errors import BadMetadata, SourceError
from curate.sources.egodex import EgoDexReader
from curate.sources.lerobot_v21 import LeRobotV21Reader
from curate.sources.lerobot_v30 import LeRobotV30Reader
from curate.sources.remote import remote_reader
from curate.sources.roboreward import RoboRewardReader
from curate.sources.videofolder import VideoFolderReader
from ..storage import is_remote

__all__ = ["get_reader", "open_readers", "list_all", "FORMATS", "SourceConfig", "EpisodeRef", "ListingError",
           "SourceReader", "make_episode_key"]

FORMATS = ("lerobot", "lerobot-v2.1", "lerobot-v3.0", "egodex", "roboreward", "videofolder")


class _BrokenSource:
    """Stand-in reader for a source whose family could not be determined: lists one ListingError."""

    family = "unknown"

    def __init__(self, cfg: SourceConfig, exc: Exception):
        self.cfg, self.exc = cfg, exc

    def list_episodes(self) -> Iterator[ListingError]:
        yield ListingError(unit_id=self.cfg.name, error_class=type(self.exc).__name__, message=str(self.exc))

    def frames(self, ep, fps, size):
        raise self.exc

    def frame_data(self, ep):
        return None


def _lerobot_version(root: str) -> str:
    import json

    p = os.path.join(root, "meta", "info.json")
    try:
        with open(p, "rb") as f:
            v = str(json.loads(f.read().decode("utf-8")).get("codebase_version", ""))
    except FileNotFoundError:
        return "v3.0"  # the reader reports MissingMetadata while listing
    except (ValueError, AttributeError):
        return "v3.0"  # BadMetadata reported while listing
    return v if v.startswith("v") else f"v{v}"


def get_reader(cfg: SourceConfig) -> SourceReader:

    if is_remote(cfg.path):  # s3://… (LeRobot only): metadata copied, videos read by ranged requests
        return remote_reader(cfg)
    fmt = cfg.format.lower()
    if fmt in ("lerobot", "lerobot-v2.1", "lerobot-v2", "lerobot-v3.0", "lerobot-v3"):
        v = _lerobot_version(os.fspath(cfg.path)) if fmt == "lerobot" else ("v3.0" if "3" in fmt else "v2.1")
        if v.startswith("v3"):
            return LeRobotV30Reader(cfg)
        if v.startswith("v2"):
            return LeRobotV21Reader(cfg)
        return _BrokenSource(cfg, BadMetadata(f"{cfg.path}/meta/info.json: unsupported codebase_version {v!r}"))
    if fmt == "egodex":
        return EgoDexReader(cfg)
    if fmt == "roboreward":
        return RoboRewardReader(cfg)
    if fmt in ("videofolder", "video_folder", "video-folder"):
        return VideoFolderReader(cfg)
    raise ValueError(f"source {cfg.name!r}: unknown format {cfg.format!r}; expected one of {FORMATS}")


def source_requires(fmt: str) -> tuple[str, ...]:
    """The optional packages (import names, :mod:`curate.requires`) the reader of ``fmt`` needs."""
    return EgoDexReader.requires if fmt.lower() == "egodex" else ()


def open_readers(cfgs: Iterable[SourceConfig]) -> list[SourceReader]:
    """One reader per source config (order kept). Unknown formats raise ValueError (a recipe error)."""
    return [get_reader(c) for c in cfgs]


def list_all(readers: Iterable[SourceReader]) -> Iterator[EpisodeRef | ListingError]:
    for r in readers:
        yield from r.list_episodes()
