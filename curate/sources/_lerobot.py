"""Shared parts of the LeRobot v2.1 / v3.0 readers."""
from __future__ import annotations

import os
from typing import Any, Iterator

from curate.lerobot import meta
from curate.paths import safe_join
from curate.sources.base import EpisodeRef, ListingError, SourceConfig
from curate.sources.errors import EmptySource, MissingVideo, SourceError
from curate.video import Frame, decode_resampled


class LeRobotReaderBase:
    family = "lerobot"
    version = ""

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg
        self.root = os.fspath(cfg.path)
        self._rroot = os.path.realpath(self.root)
        self.info: dict[str, Any] | None = None
        self.camera: str | None = None

    # -- helpers -------------------------------------------------------------------
    def _load_info(self) -> dict:
        if self.info is None:
            info = meta.read_info(self.root)
            self.camera = meta.choose_camera(info, self.cfg.camera)
            self.info = info
        return self.info

    def _video_size(self) -> tuple[int | None, int | None]:
        ft = self.info["features"][self.camera]
        vi = ft.get("info") or {}
        w, h = vi.get("video.width"), vi.get("video.height")
        if (w is None or h is None) and isinstance(ft.get("shape"), list) and len(ft["shape"]) == 3:
            names = ft.get("names") or ["height", "width", "channels"]
            dims = dict(zip(names, ft["shape"]))
            h, w = dims.get("height", ft["shape"][0]), dims.get("width", ft["shape"][1])
        return (int(w) if w is not None else None, int(h) if h is not None else None)

    def _checked(self, rel: str, cache: dict | None = None, must_exist: bool = True) -> str:
        """Validate a relative path (inside the root, exists); returns it. Cached per path."""
        if cache is not None and rel in cache:
            r = cache[rel]
            if isinstance(r, Exception):
                raise r
            return r
        try:
            p = safe_join(self.root, rel, resolved_root=self._rroot)
            if must_exist and not p.is_file():
                raise MissingVideo(f"{p}: video file does not exist")
            r: Any = rel
        except SourceError as e:
            r = e
        if cache is not None:
            cache[rel] = r
        if isinstance(r, Exception):
            raise r
        return r

    def _wanted_splits(self) -> tuple[dict, set | None]:
        ranges = meta.split_ranges(self.info)
        want = set(self.cfg.splits)
        return ranges, (None if "*" in want or "all" in want else want)

    def _whole_source_error(self, e: Exception) -> ListingError:
        return ListingError(unit_id=self.cfg.name, error_class=type(e).__name__, message=str(e))

    def _ref(self, **kw) -> EpisodeRef:
        w, h = self._size
        return EpisodeRef(dataset=self.cfg.name, format=f"lerobot-{self.version}", source_fps=float(self.info["fps"]),
                          camera=self.camera, width=w, height=h,
                          embodiment=self.cfg.embodiment or self.info.get("robot_type"), **kw)

    # -- interface -----------------------------------------------------------------
    def list_episodes(self) -> Iterator[EpisodeRef | ListingError]:
        try:
            self._load_info()
            self._size = self._video_size()
        except SourceError as e:
            yield self._whole_source_error(e)
            return
        n = 0
        try:
            for item in self._iter_episodes():
                if isinstance(item, EpisodeRef):
                    n += 1
                yield item
        except SourceError as e:
            yield self._whole_source_error(e)
            return
        if n == 0:
            yield self._whole_source_error(EmptySource(
                f"{self.root}: no episodes listed for splits {list(self.cfg.splits)}"))

    def _iter_episodes(self) -> Iterator[EpisodeRef | ListingError]:  # pragma: no cover
        raise NotImplementedError

    def frames(self, ep: EpisodeRef, fps: float, size: tuple[int, int]) -> Iterator[Frame]:
        path = safe_join(self.root, ep.video_path, resolved_root=self._rroot)
        return decode_resampled(path, target_fps=fps, size=size, from_timestamp=ep.from_timestamp,
                                to_timestamp=ep.to_timestamp, expected_frames=ep.n_source_frames,
                                source_fps=ep.source_fps)

    def frame_data(self, ep: EpisodeRef):
        if ep.data_path is None:
            return None
        return meta.read_episode_rows(self.root, ep.data_path, ep.episode_index)
