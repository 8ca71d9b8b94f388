"""LeRobot codebase v3.0 dataset writer (own implementation, mirrors the layout lerobot 0.4.4 writes).

Layout written under ``root``::

    meta/info.json  meta/stats.json  meta/tasks.parquet
    meta/episodes/chunk-XXX/file-XXX.parquet
    data/chunk-XXX/file-XXX.parquet                       (many episodes per file, one row group each)
    videos/{video_key}/chunk-XXX/file-XXX.mp4             (many episodes per file)

Everything is written into a temp directory next to ``root`` and renamed into place by
:meth:`LeRobotV3Writer.finalize`; :meth:`abort` (or an exception inside ``with``) removes it.

Two ways to add an episode's video:

* ``videos={key: frames_uint8[N,H,W,3]}`` -> encoded (AV1 ``libsvtav1`` by default, yuv420p,
  a keyframe every ``gop`` frames); the episode is appended to the current video file of that
  key, its ``from_timestamp`` being the previous episode's ``to_timestamp``; the file rolls
  over once it has reached ``video_files_size_in_mb``.
* ``videos={key: VideoRef(path, from_timestamp, to_timestamp)}`` -> no re-encode: the source
  file is hard-linked (copy as fallback) once into its own ``file-XXX.mp4`` and the episode's
  from/to timestamps point into it.

Rollover: a data file is closed once the Arrow (uncompressed, >= on-disk) size of the rows
written to it reaches ``data_files_size_in_mb``; a video file once its packet bytes reach
``video_files_size_in_mb``; the check runs after each episode, so a file holds at least one
episode and may exceed the limit by one episode.  Data and video roll independently;
``chunks_size`` files per chunk folder.  Identical inputs give identical bytes (SVT-AV1 runs
with one logical processor, MP4s are muxed bitexact).

The layout constants live in :mod:`.layout`, the stats in :mod:`.stats` (re-exported here);
``meta/`` is written by :mod:`.meta_writer`, the one writer of it (the cut uses it too).
"""
from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..video import probe_video
from . import _video
from .layout import (ARROW, CODEBASE_VERSION, DATA_PATH, DEFAULT_FEATURES, EPISODES_PATH,  # noqa: F401
                     QUANTILES, STAT_KEYS, VIDEO_PATH, arrow_type, chunk_file, hf_feature)
from .meta_writer import (codec_label, hf_metadata, link_or_copy, video_feature, write_episodes, write_info,
                          write_stats, write_tasks)
from .stats import (MAX_IMAGE_STAT_FRAMES, _hist_quantiles, aggregate_stats, feature_stats,  # noqa: F401
                    fill_non_finite, image_stats, stats_json)


@dataclass(frozen=True)
class VideoRef:
    """An existing video file segment [from_timestamp, to_timestamp) (seconds) to reference."""
    path: str | os.PathLike
    from_timestamp: float
    to_timestamp: float


class LeRobotV3Writer:
    """Write a LeRobot v3.0 dataset episode by episode; see the module docstring."""

    def __init__(self, root: str | os.PathLike, fps: int, features: Mapping[str, Mapping[str, Any]],
                 video_keys: Mapping[str, tuple[int, int]] | None = None, robot_type: str | None = None,
                 codec: str = "libsvtav1", gop: int = 2, crf: int = 30, pix_fmt: str = "yuv420p",
                 chunks_size: int = 1000, data_files_size_in_mb: float = 100,
                 video_files_size_in_mb: float = 200, overwrite: bool = False):
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise FileExistsError(f"{self.root} exists (pass overwrite=True to replace it)")
        self.overwrite = overwrite
        self.fps = int(fps)
        self.robot_type = robot_type
        self.codec, self.gop, self.crf, self.pix_fmt = codec, int(gop), int(crf), pix_fmt
        self.chunks_size = int(chunks_size)
        self.data_files_size_in_mb = data_files_size_in_mb
        self.video_files_size_in_mb = video_files_size_in_mb
        for k in features:
            if "/" in k:
                raise ValueError(f"feature names must not contain '/': {k!r}")
            if k in DEFAULT_FEATURES:
                raise ValueError(f"{k!r} is added by the writer; do not pass it")
            if len(list(features[k]["shape"])) > 1:
                raise ValueError(f"only scalar or 1-D features are supported, got shape {list(features[k]['shape'])}")
        self.user_features = {k: {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v.get("names")}
                              for k, v in features.items()}
        self.video_keys = {k: (int(h), int(w)) for k, (h, w) in (video_keys or {}).items()}
        for k in self.video_keys:
            if "/" in k:
                raise ValueError(f"video key must not contain '/': {k!r}")
        self.data_features = {**self.user_features, **DEFAULT_FEATURES}
        self._schema = self._make_schema()
        self.tmp = self.root.parent / f".{self.root.name}.tmp-{uuid.uuid4().hex[:8]}"
        self.tmp.mkdir(parents=True)
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.episode_stats: list[dict] = []
        self.total_frames = 0
        # data file state
        self._data_idx = 0
        self._data_writer: pq.ParquetWriter | None = None
        self._data_bytes = 0
        # video state per key
        self._vid_next_idx = {k: 0 for k in self.video_keys}
        self._vid_cur: dict[str, tuple[int, _video.Mp4Concat] | None] = {k: None for k in self.video_keys}
        self._vid_linked: dict[tuple[str, str], int] = {}
        self._vid_info: dict[str, dict] = {}
        self.bytes_linked = self.bytes_copied = self.bytes_encoded = 0
        self._done = False

    @property
    def staging_dir(self) -> Path:
        """The temp directory that becomes ``root`` at finalize (for sidecar files)."""
        return self.tmp

    # ------------------------------------------------------------------ schema
    def _make_schema(self) -> pa.Schema:
        fields = [pa.field(k, arrow_type(v)) for k, v in self.data_features.items()]
        return pa.schema(fields, metadata={b"huggingface": hf_metadata(self.data_features)})

    # ------------------------------------------------------------------ episodes
    def add_episode(self, task: str, data: Mapping[str, np.ndarray],
                    videos: Mapping[str, Any] | None = None,
                    video_stats: Mapping[str, Mapping[str, Any]] | None = None) -> int:
        """Append one episode; returns its episode_index."""
        if self._done:
            raise RuntimeError("writer already finalized")
        videos = dict(videos or {})
        missing = set(self.user_features) - set(data)
        extra = set(data) - set(self.user_features)
        if missing or extra:
            raise ValueError(f"episode data keys mismatch: missing {sorted(missing)}, unexpected {sorted(extra)}")
        if set(videos) != set(self.video_keys):
            raise ValueError(f"videos must have keys {sorted(self.video_keys)}, got {sorted(videos)}")
        lengths = {k: len(v) for k, v in data.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"features have different lengths: {lengths}")
        n = next(iter(lengths.values())) if lengths else None
        for k, v in videos.items():
            if not isinstance(v, VideoRef):
                if n is None:
                    n = len(v)
                if len(v) != n:
                    raise ValueError(f"video {k} has {len(v)} frames, data has {n}")
        if n is None:
            vr = next(iter(videos.values()))
            n = int(round((vr.to_timestamp - vr.from_timestamp) * self.fps))
        if n <= 0:
            raise ValueError("empty episode")
        ep = len(self.episodes)
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        tidx = self.tasks[task]
        row: dict[str, Any] = {"episode_index": ep, "tasks": [task], "length": n}
        stats: dict[str, dict] = {}

        # ---- videos first (a failure leaves the data files untouched)
        vrow = {}
        for key in self.video_keys:
            v = videos[key]
            if isinstance(v, VideoRef):
                fidx, frm, to = self._add_ref(key, v, n)
                if video_stats and key in video_stats:
                    stats[key] = {s: np.asarray(video_stats[key][s]) for s in STAT_KEYS if s in video_stats[key]}
                else:
                    fr = _video.decode_frames(v.path, v.from_timestamp, v.to_timestamp, self.fps)
                    stats[key] = image_stats(fr)
            else:
                frames = np.asarray(v)
                h, w = self.video_keys[key]
                if frames.shape[1:] != (h, w, 3):
                    raise ValueError(f"video {key}: frames {frames.shape[1:]} != {(h, w, 3)}")
                fidx, frm, to = self._add_encoded(key, frames)
                stats[key] = (image_stats(frames) if not (video_stats and key in video_stats)
                              else {s: np.asarray(video_stats[key][s]) for s in STAT_KEYS})
            c, f = chunk_file(fidx, self.chunks_size)
            vrow[f"videos/{key}/chunk_index"] = c
            vrow[f"videos/{key}/file_index"] = f
            vrow[f"videos/{key}/from_timestamp"] = float(frm)
            vrow[f"videos/{key}/to_timestamp"] = float(to)

        # ---- data
        cols = {}
        for k, ft in self.user_features.items():
            arr = np.asarray(data[k], dtype=ft["dtype"])
            if list(ft["shape"]) == [1]:
                arr = arr.reshape(n)
                cols[k] = pa.array(arr, type=ARROW[ft["dtype"]])
                stats[k] = feature_stats(arr.reshape(n, 1), keep_int=ft["dtype"].startswith("int"))
            else:
                arr = arr.reshape(n, ft["shape"][0])
                cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=ARROW[ft["dtype"]]),
                                                            ft["shape"][0])
                stats[k] = feature_stats(arr, keep_int=ft["dtype"].startswith("int"))
        fi = np.arange(n, dtype=np.int64)
        ts = (fi / self.fps).astype(np.float32)
        default = {"timestamp": ts, "frame_index": fi, "episode_index": np.full(n, ep, np.int64),
                   "index": fi + self.total_frames, "task_index": np.full(n, tidx, np.int64)}
        for k, arr in default.items():
            cols[k] = pa.array(arr)
            stats[k] = feature_stats(arr.reshape(n, 1), keep_int=arr.dtype == np.int64)
        table = pa.Table.from_arrays([cols[k] for k in self.data_features], schema=self._schema)
        didx = self._write_data(table)
        c, f = chunk_file(didx, self.chunks_size)
        row.update({"data/chunk_index": c, "data/file_index": f,
                    "dataset_from_index": self.total_frames, "dataset_to_index": self.total_frames + n})
        row.update(vrow)
        self.total_frames += n
        self.episodes.append(row)
        self.episode_stats.append(stats)
        return ep

    def _write_data(self, table: pa.Table) -> int:
        if self._data_writer is None:
            c, f = chunk_file(self._data_idx, self.chunks_size)
            p = self.tmp / DATA_PATH.format(chunk_index=c, file_index=f)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(p, self._schema, compression="snappy")
            self._data_bytes = 0
        self._data_writer.write_table(table, row_group_size=max(1, table.num_rows))
        self._data_bytes += table.nbytes
        idx = self._data_idx
        if self._data_bytes >= self.data_files_size_in_mb * 1024 * 1024:
            self._data_writer.close()
            self._data_writer = None
            self._data_idx += 1
        return idx

    def _video_path(self, key: str, fidx: int) -> Path:
        c, f = chunk_file(fidx, self.chunks_size)
        return self.tmp / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)

    def _add_encoded(self, key: str, frames: np.ndarray) -> tuple[int, float, float]:
        mp4 = _video.encode_episode(frames, self.fps, codec=self.codec, gop=self.gop, crf=self.crf,
                                    pix_fmt=self.pix_fmt)
        if self._vid_cur[key] is None:
            fidx = self._vid_next_idx[key]
            self._vid_next_idx[key] += 1
            p = self._video_path(key, fidx)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._vid_cur[key] = (fidx, _video.Mp4Concat(p, self.fps))
        fidx, cat = self._vid_cur[key]
        frm, to = cat.append(mp4, len(frames))
        self.bytes_encoded += len(mp4)
        if key not in self._vid_info:
            h, w = self.video_keys[key]
            self._vid_info[key] = {"codec": "av1" if "av1" in self.codec else "h264", "pix_fmt": self.pix_fmt,
                                   "height": h, "width": w}
        if cat.bytes >= self.video_files_size_in_mb * 1024 * 1024:
            cat.close()
            self._vid_cur[key] = None
        return fidx, frm, to

    def _add_ref(self, key: str, ref: VideoRef, n: int) -> tuple[int, float, float]:
        src = Path(ref.path).resolve()
        if not src.is_file():
            raise FileNotFoundError(f"video {src} not found")
        if ref.to_timestamp <= ref.from_timestamp:
            raise ValueError(f"VideoRef to_timestamp {ref.to_timestamp} <= from_timestamp {ref.from_timestamp}")
        span = (ref.to_timestamp - ref.from_timestamp) * self.fps
        if abs(span - n) > 0.5:
            raise ValueError(f"VideoRef spans {span:.2f} frames at {self.fps} fps but the episode has {n} rows")
        lk = (key, str(src))
        if lk not in self._vid_linked:
            fidx = self._vid_next_idx[key]
            self._vid_next_idx[key] += 1
            how = link_or_copy(src, self._video_path(key, fidx))
            size = src.stat().st_size
            if how == "linked":
                self.bytes_linked += size
            else:
                self.bytes_copied += size
            self._vid_linked[lk] = fidx
            if key not in self._vid_info:
                vi = probe_video(src)
                self._vid_info[key] = {"codec": codec_label(vi.codec), "pix_fmt": vi.pix_fmt,
                                       "height": vi.height, "width": vi.width}
        return self._vid_linked[lk], float(ref.from_timestamp), float(ref.to_timestamp)

    # ------------------------------------------------------------------ finalize
    def _features_json(self) -> dict:
        feats = {}
        for key in self.video_keys:
            info = self._vid_info.get(key) or {"codec": "av1" if "av1" in self.codec else "h264",
                                               "pix_fmt": self.pix_fmt, "height": self.video_keys[key][0],
                                               "width": self.video_keys[key][1]}
            feats[key] = video_feature(info["height"], info["width"], info["codec"], info["pix_fmt"], self.fps)
        feats.update(self.data_features)
        return feats

    def _episode_columns(self) -> dict[str, pa.Array]:
        def col(name, typ):
            return pa.array([r[name] for r in self.episodes], typ)

        cols = {"episode_index": col("episode_index", pa.int64()), "tasks": col("tasks", pa.list_(pa.string())),
                "length": col("length", pa.int64())}
        for k in ("data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"):
            cols[k] = col(k, pa.int64())
        for key in self.video_keys:
            for s, t in (("chunk_index", pa.int64()), ("file_index", pa.int64()),
                         ("from_timestamp", pa.float64()), ("to_timestamp", pa.float64())):
                cols[f"videos/{key}/{s}"] = col(f"videos/{key}/{s}", t)
        return cols

    def finalize(self) -> dict:
        """Close files, write meta/, move the dataset into place; returns a summary dict."""
        if self._done:
            raise RuntimeError("writer already finalized")
        if not self.episodes:
            self.abort()
            raise ValueError("no episodes were added")
        try:
            if self._data_writer is not None:
                self._data_writer.close()
                self._data_writer = None
            for key, cur in self._vid_cur.items():
                if cur is not None:
                    cur[1].close()
                    self._vid_cur[key] = None
            order = list(self.video_keys) + list(self.data_features)
            write_episodes(self.tmp, self._episode_columns(),
                           {k: {s: np.stack([np.asarray(st[k][s]) for st in self.episode_stats]) for s in STAT_KEYS}
                            for k in order})
            write_tasks(self.tmp, sorted(self.tasks, key=self.tasks.get))
            stats = aggregate_stats(self.episode_stats)
            write_stats(self.tmp, {k: stats[k] for k in order})
            write_info(self.tmp, robot_type=self.robot_type, total_episodes=len(self.episodes),
                       total_frames=self.total_frames, total_tasks=len(self.tasks), chunks_size=self.chunks_size,
                       data_files_size_in_mb=self.data_files_size_in_mb,
                       video_files_size_in_mb=self.video_files_size_in_mb, fps=self.fps,
                       features=self._features_json())
            if self.root.exists():
                if not self.overwrite:
                    raise FileExistsError(self.root)
                shutil.rmtree(self.root)
            os.replace(self.tmp, self.root)
        except BaseException:
            self.abort()
            raise
        self._done = True
        return {"root": str(self.root), "episodes": len(self.episodes), "frames": self.total_frames,
                "tasks": len(self.tasks), "data_files": len({(r["data/chunk_index"], r["data/file_index"]) for r in self.episodes}),
                "video_files": dict(self._vid_next_idx),
                "bytes_linked": self.bytes_linked, "bytes_copied": self.bytes_copied,
                "bytes_encoded": self.bytes_encoded}

    def abort(self) -> None:
        """Drop everything written so far (nothing is left next to ``root``)."""
        try:
            if self._data_writer is not None:
                self._data_writer.close()
        except Exception:
            pass
        self._data_writer = None
        for cur in self._vid_cur.values():
            if cur is not None:
                try:
                    cur[1].close()
                except Exception:
                    pass
        self._vid_cur = {k: None for k in self._vid_cur}
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._done = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            if not self._done:
                self.abort()
            return False
        if not self._done:
            self.finalize()
        return False
