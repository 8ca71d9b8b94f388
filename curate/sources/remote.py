"""LeRobot sources in an object store (``path: s3://bucket/prefix``, any fsspec URL).

The small parts — ``meta/``, ``data/`` (per-frame parquet) and ``annotations/`` — are read from a
local read-only copy (:func:`curate.storage.local_copy`, keyed by URI + ETags, downloaded once per
machine); videos are never downloaded whole: PyAV decodes from a ranged reader
(:func:`curate.storage.open_ranged`), so an episode in the middle of a long video file costs the
bytes of its own GOPs. Other source families are local only.
"""
from __future__ import annotations

import dataclasses
from typing import Iterator

from curate import storage
from curate.errors import InputError
from curate.paths import check_relative
from curate.sources.base import EpisodeRef, SourceConfig
from curate.sources.errors import BadMetadata, MissingVideo
from curate.sources.lerobot_v21 import LeRobotV21Reader
from curate.sources.lerobot_v30 import LeRobotV30Reader
from curate.video import Frame, decode_resampled

SMALL_PARTS = ("meta/", "data/", "annotations/")


class _RemoteLeRobot:
    """Mixin over a LeRobot reader: metadata from the local copy, videos by ranged reads."""

    def __init__(self, cfg: SourceConfig):
        self.uri = str(cfg.path).rstrip("/")
        local = storage.local_copy(self.uri, include=SMALL_PARTS)
        super().__init__(dataclasses.replace(cfg, path=str(local)))
        self._videos: set[str] | None = None

    def _checked(self, rel: str, cache: dict | None = None, must_exist: bool = True) -> str:
        norm = check_relative(rel)
        if not norm.startswith("videos/"):
            return super()._checked(rel, cache, must_exist)
        if self._videos is None:  # one listing of the videos/ prefix, not a request per episode
            self._videos = {f"videos/{r}" for r in storage.listing(f"{self.uri}/videos")}
        if must_exist and norm not in self._videos:
            raise MissingVideo(f"{self.uri}/{norm}: video object does not exist")
        return rel

    def frames(self, ep: EpisodeRef, fps: float, size: tuple[int, int]) -> Iterator[Frame]:
        f = storage.open_ranged(f"{self.uri}/{check_relative(ep.video_path)}")
        try:
            yield from decode_resampled(f, target_fps=fps, size=size, from_timestamp=ep.from_timestamp,
                                        to_timestamp=ep.to_timestamp, expected_frames=ep.n_source_frames,
                                        source_fps=ep.source_fps)
        finally:
            f.close()


def remote_reader(cfg: SourceConfig):
    """The reader of a source whose ``path`` is a URI (LeRobot v2.1 / v3.0 only)."""
    fmt = cfg.format.lower()
    if not fmt.startswith("lerobot"):
        raise InputError(f"source {cfg.name!r}: format {cfg.format} is read from local paths only; object-store "
                         f"URIs ({cfg.path}) are supported for LeRobot v2.1 / v3.0 sources")
    if fmt == "lerobot":
        info = storage.read_json(f"{str(cfg.path).rstrip('/')}/meta/info.json") or {}
        v = str(info.get("codebase_version", "v3.0"))
        v = v if v.startswith("v") else f"v{v}"
    else:
        v = "v3.0" if "3" in fmt else "v2.1"
    if v.startswith("v3"):
        return RemoteLeRobotV30Reader(cfg)
    if v.startswith("v2"):
        return RemoteLeRobotV21Reader(cfg)
    raise BadMetadata(f"{cfg.path}/meta/info.json: unsupported codebase_version {v!r}")


class RemoteLeRobotV30Reader(_RemoteLeRobot, LeRobotV30Reader):
    pass


class RemoteLeRobotV21Reader(_RemoteLeRobot, LeRobotV21Reader):
    pass
