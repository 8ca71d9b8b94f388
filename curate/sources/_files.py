"""Helpers shared by the file-per-episode readers (RoboReward, video folder, EgoDex)."""
from __future__ import annotations

import math
import os
from typing import Any, Iterator

from curate.paths import safe_join
from curate.sources.base import EpisodeRef, SourceConfig
from curate.sources.errors import MissingVideo, SourceError
from curate.video import Frame, decode_resampled, probe_video


def coerce(v: Any) -> Any:
    """CSV cell -> bool / int / float / None / str."""
    if not isinstance(v, str):
        return v
    s = v.strip()
    if s == "":
        return None
    low = s.lower()
    if low in ("true", "false"):
        return low == "true"
    for t in (int, float):
        try:
            return t(s)
        except ValueError:
            pass
    return s


class FileReaderBase:
    """``options.probe`` (default True): read container headers at listing for fps,
    frame count and size (PyAV open, no decoding; ~1 ms per local file). With
    ``probe: false`` listing touches only metadata: ``source_fps`` comes from
    ``options.source_fps`` (NaN if absent — the decoder then uses the container's),
    ``n_source_frames``/``width``/``height`` stay None."""

    family = ""
    default_probe = True

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg
        self.root = os.fspath(cfg.path)
        self._rroot = os.path.realpath(self.root)
        self.probe = bool(cfg.options.get("probe", self.default_probe))

    def _video(self, rel: str) -> tuple[str, dict]:
        """Validate ``rel`` (inside the root, exists), probe if enabled."""
        p = safe_join(self.root, rel, resolved_root=self._rroot)
        if not p.is_file():
            raise MissingVideo(f"{p}: video file does not exist")
        facts: dict = {"source_fps": float(self.cfg.options.get("source_fps", math.nan)), "n_source_frames": None,
                       "width": None, "height": None}
        if self.probe:
            vi = probe_video(p)
            facts.update(source_fps=vi.fps or facts["source_fps"], n_source_frames=vi.n_frames, width=vi.width,
                         height=vi.height)
        return os.path.relpath(p, self.root).replace(os.sep, "/"), facts

    def frames(self, ep: EpisodeRef, fps: float, size: tuple[int, int]) -> Iterator[Frame]:
        path = safe_join(self.root, ep.video_path, resolved_root=self._rroot)
        sfps = None if ep.source_fps is None or math.isnan(ep.source_fps) else ep.source_fps
        return decode_resampled(path, target_fps=fps, size=size, from_timestamp=ep.from_timestamp,
                                to_timestamp=ep.to_timestamp, expected_frames=ep.n_source_frames, source_fps=sfps)

    def frame_data(self, ep: EpisodeRef):
        return None


__all__ = ["FileReaderBase", "coerce", "SourceError"]
