"""LeRobot v2.1 / v3.0 metadata reading, shared by the source readers and ``curate filter``.

Plain functions; tables are pyarrow. Nothing here decodes video or reads data parquet
rows except :func:`read_episode_rows`.

Verified against the samples written by lerobot 0.3.3 (v2.1) and 0.4.4 (v3.0) in
``shared/samples`` (beside the repository):

* ``meta/info.json``: ``codebase_version`` ('v2.1' / 'v3.0'), ``fps`` (int), ``chunks_size``,
  ``splits`` ``{"train": "0:8"}``, ``data_path`` / ``video_path`` templates, ``features``;
  a video feature has ``dtype == "video"`` and ``info["video.fps"|"video.height"|"video.width"]``.
* v3.0 ``meta/tasks.parquet``: columns ``task_index`` and ``__index_level_0__`` (the
  pandas index holding the task string).
* v3.0 ``meta/episodes/chunk-XXX/file-XXX.parquet``: ``episode_index``, ``tasks`` (list),
  ``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
  ``dataset_to_index``, ``videos/{key}/{chunk_index,file_index,from_timestamp,to_timestamp}``,
  ``stats/...``, ``meta/episodes/...``.
* v2.1 ``meta/tasks.jsonl`` ``{"task_index", "task"}``, ``meta/episodes.jsonl``
  ``{"episode_index", "tasks", "length"}``; chunk = ``episode_index // chunks_size``.
"""
from __future__ import annotations

import glob
import json
import math
import os
from typing import Any, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from curate.paths import safe_join
from curate.errors import BadMetadata, MissingInstruction, MissingMetadata

__all__ = [
    "read_info", "codebase_version", "video_keys", "choose_camera", "split_ranges", "split_of",
    "iter_jsonl", "read_tasks", "read_episodes_v30", "episode_files_v30", "episodes_table_v30", "read_episodes_v21",
    "format_path", "read_episode_rows", "V30_EPISODE_BASE_COLUMNS",
]

V30_EPISODE_BASE_COLUMNS = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                            "dataset_from_index", "dataset_to_index"]
_REQUIRED_INFO = ("codebase_version", "fps", "features", "data_path")


def _meta_path(root: str | os.PathLike, name: str) -> str:
    """``root/meta/name``; PathEscapes when it resolves outside the root (curate.paths policy)."""
    return os.fspath(safe_join(root, f"meta/{name}"))


def read_info(root: str | os.PathLike) -> dict[str, Any]:
    """Read and validate ``meta/info.json``. Raises MissingMetadata / BadMetadata."""
    p = _meta_path(root, "info.json")
    if not os.path.isfile(p):
        raise MissingMetadata(f"{p}: missing (not a LeRobot dataset root?)")
    try:
        with open(p, "rb") as f:
            info = json.loads(f.read().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadMetadata(f"{p}: not valid UTF-8 JSON ({e})") from e
    if not isinstance(info, dict):
        raise BadMetadata(f"{p}: top level is not an object")
    missing = [k for k in _REQUIRED_INFO if k not in info]
    if missing:
        raise BadMetadata(f"{p}: missing keys {missing}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise BadMetadata(f"{p}: fps must be a positive number, got {fps!r}")
    if not isinstance(info["features"], dict) or not info["features"]:
        raise BadMetadata(f"{p}: 'features' must be a non-empty object")
    for k, ft in info["features"].items():
        if not isinstance(ft, dict) or "dtype" not in ft:
            raise BadMetadata(f"{p}: feature {k!r} has no dtype")
        if ft["dtype"] == "video":
            vfps = (ft.get("info") or {}).get("video.fps")
            if vfps is not None and abs(float(vfps) - float(fps)) > 0.01 * float(fps):
                raise BadMetadata(f"{p}: fps is {fps} but feature {k!r} has video.fps {vfps}")
    if video_keys(info) and not info.get("video_path"):
        raise BadMetadata(f"{p}: has video features but no video_path template")
    v = codebase_version(info)
    if v not in ("v2.0", "v2.1", "v3.0"):
        raise BadMetadata(f"{p}: unsupported codebase_version {info['codebase_version']!r}")
    if "chunks_size" not in info:
        info = {**info, "chunks_size": 1000}
    info["_path"] = p
    return info


def codebase_version(info: dict) -> str:
    v = str(info.get("codebase_version", ""))
    return v if v.startswith("v") else f"v{v}"


def video_keys(info: dict) -> list[str]:
    return [k for k, ft in info["features"].items() if isinstance(ft, dict) and ft.get("dtype") == "video"]


def choose_camera(info: dict, camera: str | None) -> str:
    """``camera`` if it is a video feature (also accepts the short name after
    ``observation.images.``), else the first video feature."""
    keys = video_keys(info)
    if not keys and camera is None:
        raise BadMetadata(f"{info.get('_path', 'info.json')}: no video feature (dtype 'video') in features")
    if camera is None:
        return keys[0]
    if camera in keys:
        return camera
    for k in keys:
        if k.split(".")[-1] == camera:
            return k
    raise BadMetadata(f"{info.get('_path', 'info.json')}: camera {camera!r} is not a video feature; have {keys}")


def split_ranges(info: dict) -> dict[str, list[tuple[int, int]]]:
    """``{"train": "0:8", "val": "8:10"}`` -> ``{"train": [(0, 8)], ...}`` (end exclusive).
    Comma-separated ranges are accepted. No ``splits`` -> everything is ``train``."""
    out: dict[str, list[tuple[int, int]]] = {}
    splits = info.get("splits") or {"train": f"0:{info.get('total_episodes', 1 << 62)}"}
    for name, spec in splits.items():
        rng = []
        for part in str(spec).split(","):
            try:
                a, b = part.split(":")
                rng.append((int(a), int(b)))
            except ValueError as e:
                raise BadMetadata(f"{info.get('_path', 'info.json')}: bad split {name!r}: {spec!r}") from e
        out[name] = rng
    return out


def split_of(episode_index: int, ranges: dict[str, list[tuple[int, int]]]) -> str | None:
    for name, rng in ranges.items():
        for a, b in rng:
            if a <= episode_index < b:
                return name
    return None


def iter_jsonl(path: str) -> Iterator[tuple[int, dict | Exception]]:
    """Yield ``(line_number, object | BadMetadata/MissingInstruction)`` per non-empty line.
    Bad lines (not UTF-8, not JSON, not an object) are reported, not raised."""
    with open(path, "rb") as f:
        for n, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                yield n, MissingInstruction(f"{path}:{n}: line is not valid UTF-8 ({e})")
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as e:
                yield n, BadMetadata(f"{path}:{n}: not valid JSON ({e.msg})")
                continue
            if not isinstance(obj, dict):
                yield n, BadMetadata(f"{path}:{n}: not a JSON object")
                continue
            yield n, obj


def read_tasks(root: str | os.PathLike, info: dict) -> tuple[pa.Table, list[Exception]]:
    """Tasks table ``(task_index int64, task string)`` and the per-line problems (v2.1)."""
    root = os.fspath(root)
    errors: list[Exception] = []
    if codebase_version(info) == "v3.0":
        p = _meta_path(root, "tasks.parquet")
        if not os.path.isfile(p):
            raise MissingMetadata(f"{p}: missing")
        t = pq.read_table(p)
        names = t.column_names
        if "task" in names:
            task = t.column("task")
        elif "__index_level_0__" in names:
            task = t.column("__index_level_0__")
        else:
            raise BadMetadata(f"{p}: no task column (expected pandas index '__index_level_0__' or 'task')")
        if "task_index" not in names:
            raise BadMetadata(f"{p}: no task_index column")
        return pa.table({"task_index": t.column("task_index").cast(pa.int64()),
                         "task": task.cast(pa.string())}), errors
    p = _meta_path(root, "tasks.jsonl")
    if not os.path.isfile(p):
        raise MissingMetadata(f"{p}: missing")
    idx, txt = [], []
    for n, obj in iter_jsonl(p):
        if isinstance(obj, Exception):
            errors.append(obj)
            continue
        if "task_index" not in obj or not isinstance(obj.get("task"), str):
            errors.append(BadMetadata(f"{p}:{n}: needs 'task_index' and a string 'task'"))
            continue
        idx.append(int(obj["task_index"]))
        txt.append(obj["task"])
    return pa.table({"task_index": pa.array(idx, pa.int64()), "task": pa.array(txt, pa.string())}), errors


def episode_files_v30(root: str | os.PathLike) -> list[str]:
    files = sorted(glob.glob(os.path.join(os.fspath(root), "meta", "episodes", "chunk-*", "file-*.parquet")))
    if not files:
        raise MissingMetadata(f"{os.path.join(os.fspath(root), 'meta', 'episodes')}: no chunk-*/file-*.parquet")
    rroot = os.path.realpath(os.fspath(root))
    return [os.fspath(safe_join(root, os.path.relpath(f, os.fspath(root)), resolved_root=rroot)) for f in files]


def v30_episode_columns(info: dict, keys: list[str] | None = None) -> list[str]:
    cols = list(V30_EPISODE_BASE_COLUMNS)
    for k in (video_keys(info) if keys is None else keys):
        cols += [f"videos/{k}/chunk_index", f"videos/{k}/file_index",
                 f"videos/{k}/from_timestamp", f"videos/{k}/to_timestamp"]
    return cols


def read_episodes_v30(root: str | os.PathLike, info: dict, *, video_keys_: list[str] | None = None,
                      extra_columns: bool = True) -> Iterator[tuple[str, pa.Table]]:
    """Yield ``(file, table)`` per episodes parquet, with the base + video columns
    (``stats/*`` never read). ``extra_columns``: also non-standard columns (labels)."""
    want = v30_episode_columns(info, video_keys_)
    for f in episode_files_v30(root):
        try:
            schema = pq.read_schema(f)
        except Exception as e:
            raise BadMetadata(f"{f}: unreadable parquet ({e})") from e
        names = schema.names
        missing = [c for c in want if c not in names and c not in ("data/chunk_index", "data/file_index",
                                                                  "dataset_from_index", "dataset_to_index")]
        if missing:
            raise BadMetadata(f"{f}: missing columns {missing}")
        cols = [c for c in want if c in names]
        if extra_columns:
            cols += [c for c in names if c not in cols and not c.startswith(("stats/", "videos/", "meta/", "data/"))
                     and c not in V30_EPISODE_BASE_COLUMNS]
        yield f, pq.read_table(f, columns=cols)


def episodes_table_v30(root: str | os.PathLike, stats_keys: list[str] | tuple[str, ...] = ()) -> pa.Table:
    """Every episodes parquet of a v3.0 dataset as one table sorted by ``episode_index``:
    all columns but ``stats/*``, except the ``stats/{key}/*`` of ``stats_keys`` (e.g. the video
    keys whose per-episode stats a cut carries over)."""
    tabs = []
    for f in episode_files_v30(root):
        names = pq.read_schema(f).names
        cols = [c for c in names if not c.startswith("stats/") or any(c.startswith(f"stats/{k}/") for k in stats_keys)]
        tabs.append(pq.read_table(f, columns=cols))
    return pa.concat_tables(tabs, promote_options="default").sort_by("episode_index")


def read_episodes_v21(root: str | os.PathLike) -> Iterator[tuple[int, dict | Exception]]:
    """``meta/episodes.jsonl`` rows (validated) or per-line errors."""
    p = _meta_path(root, "episodes.jsonl")
    if not os.path.isfile(p):
        raise MissingMetadata(f"{p}: missing")
    for n, obj in iter_jsonl(p):
        if isinstance(obj, dict):
            ei, ln, tasks = obj.get("episode_index"), obj.get("length"), obj.get("tasks")
            if not isinstance(ei, int) or not isinstance(ln, int) or ln < 0:
                obj = BadMetadata(f"{p}:{n}: needs integer 'episode_index' and 'length'")
            elif not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
                obj = BadMetadata(f"{p}:{n}: 'tasks' must be a list of strings")
        yield n, obj


def format_path(info: dict, template_key: str, **kw) -> str:
    tmpl = info.get(template_key)
    try:
        return str(tmpl).format(**kw)
    except (KeyError, IndexError, ValueError) as e:
        raise BadMetadata(f"{info.get('_path', 'info.json')}: cannot fill {template_key} {tmpl!r} ({e})") from e


def read_episode_rows(root: str | os.PathLike, data_path: str, episode_index: int | None = None,
                      columns: list[str] | None = None) -> pa.Table:
    """Per-frame rows of one episode from its data parquet (v3.0 files hold many
    episodes: filtered on ``episode_index``), sorted by ``frame_index``."""
    p = safe_join(root, data_path)
    if not p.is_file():
        raise MissingMetadata(f"{p}: data parquet missing")
    filters = [("episode_index", "=", episode_index)] if episode_index is not None else None
    try:
        t = pq.read_table(p, columns=columns, filters=filters)
    except Exception as e:
        raise BadMetadata(f"{p}: unreadable parquet ({e})") from e
    if "frame_index" in t.column_names:
        t = t.sort_by("frame_index")
    return t
