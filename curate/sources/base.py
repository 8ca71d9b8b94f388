"""Source-reader interface shared by every on-disk family.

A reader lists episodes from metadata alone (:meth:`SourceReader.list_episodes`),
then decodes one episode on demand (:meth:`SourceReader.frames`) and exposes the
per-source-frame rows the source has (:meth:`SourceReader.frame_data`).

``EpisodeRef.source_id`` conventions (stable, used in ``episode_key``):

* LeRobot v2.1 / v3.0: ``str(episode_index)``
* RoboReward: the video path relative to the source root, *including the split*
  (``"train/droid/000123.mp4"``) — the same ``file_name`` can occur in several splits.
* video folder: the manifest ``path`` (relative to the source root, normalised).
* EgoDex: ``"part/task/i"`` (no extension).
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterator, Mapping, Protocol, runtime_checkable

from curate.video import Frame

if TYPE_CHECKING:  # pragma: no cover
    import pyarrow as pa

__all__ = ["SourceConfig", "EpisodeRef", "ListingError", "SourceReader", "make_episode_key"]


@dataclass(frozen=True)
class SourceConfig:
    """One entry of a recipe's ``sources:`` list."""

    name: str
    format: str
    path: str
    fps: float = 2.0
    camera: str | None = None
    splits: tuple[str, ...] = ("train",)
    embodiment: str | None = None
    action_chunk: int = 10
    options: Mapping[str, Any] = field(default_factory=dict)  # plain dict: picklable (Ray)

    def __post_init__(self) -> None:
        if isinstance(self.splits, str):  # tolerate `splits: train` in YAML
            object.__setattr__(self, "splits", (self.splits,))
        elif not isinstance(self.splits, tuple):
            object.__setattr__(self, "splits", tuple(self.splits))
        if self.options is None:
            object.__setattr__(self, "options", {})


_SLUG = re.compile(r"[^A-Za-z0-9_-]+")


def _slug(s: str, n: int) -> str:
    return _SLUG.sub("_", s).strip("_")[:n] or "x"


def make_episode_key(dataset: str, source_id: str) -> str:
    """``{dataset-slug}-{source_id-slug}-{sha1(dataset NUL source_id)[:12]}``.

    Only ``[A-Za-z0-9_-]`` (no dots, no slashes: safe as a WebDataset key), at most
    ~80 characters, deterministic across runs and machines. The hash makes keys
    unique even when two slugs collide.
    """
    h = hashlib.sha1(f"{dataset}\x00{source_id}".encode("utf-8", "surrogateescape")).hexdigest()[:12]
    return f"{_slug(dataset, 24)}-{_slug(source_id, 40)}-{h}"


@dataclass(frozen=True)
class EpisodeRef:
    """One episode, listed from metadata only."""

    dataset: str
    format: str
    source_id: str
    episode_index: int | None
    task: str
    source_fps: float
    n_source_frames: int | None
    camera: str | None
    video_path: str  # relative to the source root, validated to stay inside it
    from_timestamp: float
    to_timestamp: float | None
    width: int | None
    height: int | None
    split: str | None
    embodiment: str | None
    labels: Mapping[str, Any]
    data_path: str | None = None  # LeRobot data parquet (relative to the source root)

    @property
    def episode_key(self) -> str:
        return make_episode_key(self.dataset, self.source_id)


@dataclass(frozen=True)
class ListingError:
    """A unit that could not even be listed (``unit_id`` = dataset name for the whole source)."""

    unit_id: str
    error_class: str
    message: str

    @classmethod
    def from_exc(cls, unit_id: str, exc: BaseException) -> "ListingError":
        return cls(unit_id=unit_id, error_class=type(exc).__name__, message=str(exc))


@runtime_checkable
class SourceReader(Protocol):
    family: str

    def __init__(self, cfg: SourceConfig): ...

    def list_episodes(self) -> Iterator[EpisodeRef | ListingError]: ...

    def frames(self, ep: EpisodeRef, fps: float, size: tuple[int, int]) -> Iterator["Frame"]: ...

    def frame_data(self, ep: EpisodeRef) -> "pa.Table | None": ...
