"""The one writer of a LeRobot v3.0 dataset's ``meta/`` (and of the bits both dataset writers share).

Used by :class:`~curate.lerobot.writer.LeRobotV3Writer` (``curate synth``, the policy recorder)
and :func:`~curate.lerobot.cut_write.write_cut` (``curate filter``), so the two write the same
schemas and pandas metadata, checked against ``../shared/samples/lerobot-v3.0`` (written by
lerobot 0.4.4 itself) in ``tests/lerobot/test_meta_writer.py``:

* :func:`write_episodes` — ``meta/episodes/chunk-000/file-000.parquet``: the caller's base and
  video columns, then ``stats/{feature}/{stat}`` (lists; integer stats int64, the rest float64,
  image stats [3][1][1]), then ``meta/episodes/{chunk,file}_index``;
* :func:`write_tasks` — ``meta/tasks.parquet``: ``task_index`` int64 and the task string as the
  pandas index ``__index_level_0__`` (large_string), with the pandas metadata lerobot 0.4.4
  writes (pandas 3.1.2, index ``pandas_type`` object / ``numpy_type`` str);
* :func:`write_stats` — ``meta/stats.json`` (strict JSON, :func:`.stats.stats_json`);
* :func:`write_info` — ``meta/info.json`` (keys in lerobot's order);
* :func:`hf_metadata` — the ``huggingface`` schema metadata of a data parquet;
* :func:`video_feature` / :func:`codec_label` — a video feature's ``info.json`` entry;
* :func:`link_or_copy` — a source video hard-linked into the output (copied where refused).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .layout import CODEBASE_VERSION, DATA_PATH, EPISODES_PATH, STAT_KEYS, VIDEO_PATH, hf_feature
from .stats import stats_json

# what lerobot 0.4.4 writes into meta/tasks.parquet (its pandas 3.1.2 DataFrame, task string as the index)
_TASKS_PANDAS_VERSION = "3.1.2"


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike, allow_link: bool = True) -> str:
    """Hard-link ``src`` to ``dst``; copy where the filesystem refuses. Returns 'linked'/'copied'."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if allow_link:
        try:
            os.link(src, dst)
            return "linked"
        except OSError:
            pass
    shutil.copyfile(src, dst)
    return "copied"


def codec_label(decoder_name: str) -> str:
    """A container's codec (PyAV decoder name) as ``info.json`` names it: ``av1`` / ``h264`` / as is."""
    name = decoder_name or ""
    return "av1" if "av1" in name or "dav1d" in name else ("h264" if "264" in name else name)


def video_feature(height: int, width: int, codec: str, pix_fmt: str, fps: int) -> dict:
    """The ``info.json`` feature entry of a video key (lerobot's keys and order)."""
    h, w = int(height), int(width)
    return {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": pix_fmt,
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}


def hf_metadata(features: Mapping[str, Mapping[str, Any]]) -> bytes:
    """The ``huggingface`` schema metadata of a data parquet for ``features`` (no video keys)."""
    hf = {k: hf_feature(v) for k, v in features.items()}
    fp = hashlib.sha256(json.dumps(hf, sort_keys=True).encode()).hexdigest()[:16]
    return json.dumps({"info": {"features": hf}, "fingerprint": fp}).encode()


def _list_array(values: np.ndarray) -> pa.Array:
    """[S, a, b, ...] numpy -> nested variable-size pa.list_ arrays (as lerobot writes the stats);
    integers become int64, everything else float64."""
    values = np.asarray(values)
    values = values.astype(np.int64 if np.issubdtype(values.dtype, np.integer) else np.float64, copy=False)
    S = values.shape[0]
    arr: pa.Array = pa.array(values.reshape(-1))
    n = len(arr)
    for size in reversed(values.shape[1:]):
        arr = pa.ListArray.from_arrays(pa.array(np.arange(0, n + 1, size, dtype=np.int32)), arr)
        n //= size
    assert n == S
    return arr


def write_episodes(root: str | os.PathLike, columns: Mapping[str, pa.Array],
                   stats: Mapping[str, Mapping[str, np.ndarray]]) -> Path:
    """Write ``meta/episodes/chunk-000/file-000.parquet``.

    ``columns``: the base columns (``episode_index``, ``tasks``, ``length``, ``data/*``,
    ``dataset_from_index``, ``dataset_to_index``) and ``videos/{key}/*``, in order, as Arrow
    arrays of one row per episode; ``stats``: per feature (in ``info.json`` order: videos
    first) the per-episode stats arrays [S, ...] by stat name (written in ``STAT_KEYS``
    order, those present)."""
    cols: dict[str, Any] = dict(columns)
    n = len(next(iter(cols.values())))
    for feat, st in stats.items():
        for s in STAT_KEYS:
            if s in st:
                cols[f"stats/{feat}/{s}"] = _list_array(st[s])
    cols["meta/episodes/chunk_index"] = pa.array(np.zeros(n, np.int64))
    cols["meta/episodes/file_index"] = pa.array(np.zeros(n, np.int64))
    p = Path(root) / EPISODES_PATH.format(chunk_index=0, file_index=0)
    p.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), p, compression="snappy", use_dictionary=False)
    return p


def tasks_table(tasks: list[str]) -> pa.Table:
    """``meta/tasks.parquet`` of ``tasks`` (task_index = position), with lerobot's pandas metadata."""
    t = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                  "__index_level_0__": pa.array([str(x) for x in tasks], pa.large_string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "object",
                     "numpy_type": "str", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": _TASKS_PANDAS_VERSION}
    return t.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def write_tasks(root: str | os.PathLike, tasks: list[str]) -> Path:
    p = Path(root) / "meta" / "tasks.parquet"
    p.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(tasks_table(tasks), p, compression="snappy")
    return p


def write_stats(root: str | os.PathLike, stats: Mapping[str, Mapping[str, Any]]) -> Path:
    """``meta/stats.json`` of the aggregated ``stats`` (feature -> stat -> array / list)."""
    p = Path(root) / "meta" / "stats.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(stats_json(dict(stats)))
    return p


def write_info(root: str | os.PathLike, *, robot_type: str | None, total_episodes: int, total_frames: int,
               total_tasks: int, chunks_size: int, data_files_size_in_mb: float, video_files_size_in_mb: float,
               fps: int, features: Mapping[str, dict]) -> Path:
    """``meta/info.json``; ``features`` in lerobot's order (videos, data features, default columns)."""
    has_video = any(ft.get("dtype") == "video" for ft in features.values())
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": total_episodes,
            "total_frames": total_frames, "total_tasks": total_tasks, "chunks_size": chunks_size,
            "data_files_size_in_mb": data_files_size_in_mb, "video_files_size_in_mb": video_files_size_in_mb,
            "fps": fps, "splits": {"train": f"0:{total_episodes}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if has_video else None, "features": dict(features)}
    p = Path(root) / "meta" / "info.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(info, indent=4))
    return p
