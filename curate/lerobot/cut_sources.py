"""Cut sources (``curate filter``): source-file access (:func:`source_file`, :class:`SourceEscape`, :func:`link_or_copy`),
and the source families behind one interface (:class:`CutSource`: :func:`open_lerobot` for LeRobot v3.0 /
v2.1, :func:`video_source` for plain video files). Split out of :mod:`.cut`, which re-exports it."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import PathEscapes
from ..paths import safe_join
from ..video import probe_video
from . import meta
from .cut_common import DEFAULT_COLUMNS, QKEYS, STAT_KEYS, CutError
from .layout import chunk_file as _chunk_file, is_list_type
from .meta_writer import link_or_copy, video_feature  # noqa: F401  (link_or_copy: re-exported)


# ============================================================================ files

class SourceEscape(CutError):
    """A file the output needs resolves outside its source root (:mod:`curate.paths` policy)."""


def source_file(root: str, rel: str, resolved_root: str | None = None) -> str:
    """The real path of ``root/rel``, the only form in which a source file is read, linked or
    copied; :class:`SourceEscape` when it resolves outside the source root."""
    try:
        return os.path.realpath(safe_join(root, rel, resolved_root=resolved_root))
    except PathEscapes as e:
        raise SourceEscape(f"{e}; curate never reads, links or copies a file from outside a dataset root") from None


# ============================================================================ sources

@dataclass
class VideoKey:
    key: str
    feature: dict  # the info.json feature entry (dtype video, shape, names, info)
    files: list[str]  # absolute source paths; episodes refer to them by position
    ep_file: np.ndarray  # per source episode: position in ``files``
    ep_from: np.ndarray  # per source episode: from_timestamp of its frame 0 in that file
    ep_stats: dict[str, np.ndarray] | None = None  # per source episode stats (carried over)


@dataclass
class CutSource:
    """What :func:`write_cut` needs from any source family."""
    name: str
    family: str  # lerobot-v3.0 | lerobot-v2.1 | roboreward | videofolder | egodex
    root: str
    fps: int
    robot_type: str | None
    features: dict[str, dict]  # per-frame data features (no video, no default columns)
    videos: list[VideoKey]
    ep_index: np.ndarray  # source episode_index per source episode (-1 where the source has none)
    ep_length: np.ndarray
    ep_task: list[str]
    ep_key: list[str] | None = None  # episode_key of each source episode (filled by the caller)
    read_rows: Callable[[np.ndarray, np.ndarray], pa.Table] | None = None  # (src_ep, frame) -> data rows
    info: dict = field(default_factory=dict)  # the source info.json (LeRobot) or {}
    hf_schema_metadata: bytes | None = None
    data_files: list[str] = field(default_factory=list)  # LeRobot v3.0 data files
    ep_global_from: np.ndarray | None = None  # LeRobot v3.0: dataset_from_index per source episode
    task_names: np.ndarray | None = None  # LeRobot: task string per source task_index (per-frame tasks)

    @property
    def n_episodes(self) -> int:
        return len(self.ep_length)


def take_rows(t: pa.Table, pos: np.ndarray) -> pa.Table:
    """``t.take(pos)``; for ascending ``pos`` chunk by chunk (take() across many chunks, or a
    combine_chunks() copy first, costs seconds at 10M rows)."""
    pos = np.asarray(pos, np.int64)
    if len(pos) < 2 or not np.all(pos[1:] >= pos[:-1]):
        return t.combine_chunks().take(pa.array(pos))
    cols = []
    for c in t.columns:
        bounds = np.concatenate([[0], np.cumsum([len(ch) for ch in c.chunks])]).astype(np.int64)
        cut_at = np.searchsorted(pos, bounds)
        parts = []
        for i, ch in enumerate(c.chunks):
            a, b = cut_at[i], cut_at[i + 1]
            if b > a:
                parts.append(ch.take(pa.array(pos[a:b] - bounds[i])))
        cols.append(pa.chunked_array(parts, type=c.type))
    return pa.Table.from_arrays(cols, schema=t.schema)


def _read_json(p) -> dict:
    with open(p, "rb") as f:
        return json.loads(f.read().decode("utf-8"))


def _data_features(info: dict) -> dict[str, dict]:
    out = {}
    for k, ft in info["features"].items():
        if ft.get("dtype") in ("video", "image") or k in DEFAULT_COLUMNS:
            continue
        out[k] = {"dtype": ft["dtype"], "shape": list(ft.get("shape") or [1]), "names": ft.get("names")}
    return out


def _video_stats_from_table(t: pa.Table, key: str) -> dict[str, np.ndarray] | None:
    cols = {s: f"stats/{key}/{s}" for s in STAT_KEYS}
    if not all(c in t.column_names for s, c in cols.items() if s in ("min", "max", "mean", "std")):
        return None
    out = {}
    for s, c in cols.items():
        if c in t.column_names and s != "count":
            a = t.column(c).combine_chunks()
            while is_list_type(a.type):
                a = a.flatten()
            v = np.asarray(a.to_numpy(zero_copy_only=False), np.float64)
            if v.size != t.num_rows * 3:
                return None
            out[s] = v.reshape(t.num_rows, 3, 1, 1)
    return out


def _task_names(root: str, info: dict) -> np.ndarray | None:
    try:
        t, errs = meta.read_tasks(root, info)
    except Exception:
        return None
    if t.num_rows == 0:
        return None
    ti = t.column("task_index").to_numpy()
    names = np.full(int(ti.max()) + 1, None, dtype=object)
    names[ti] = np.array(t.column("task").to_pylist(), dtype=object)
    return names


def open_lerobot(root: str, name: str | None = None) -> CutSource:
    info = meta.read_info(root)
    v = meta.codebase_version(info)
    if v == "v3.0":
        return _open_v30(root, info, name)
    return _open_v21(root, info, name)


def _fps_int(fps, where: str) -> int:
    f = float(fps)
    if abs(f - round(f)) > 1e-6:
        raise CutError(f"{where}: fps {f} is not an integer; LeRobot v3.0 stores an integer fps "
                       "(a non-integer-rate source cannot be referenced without re-encoding)")
    return int(round(f))


def _open_v30(root: str, info: dict, name: str | None) -> CutSource:
    keys = meta.video_keys(info)
    ep = meta.episodes_table_v30(root, stats_keys=keys)
    n = ep.num_rows
    ep_index = ep.column("episode_index").to_numpy().astype(np.int64)
    length = ep.column("length").to_numpy().astype(np.int64)
    tasks = [t[0] if t else "" for t in ep.column("tasks").to_pylist()]
    chunks_size = int(info.get("chunks_size", 1000))
    videos = []
    for k in keys:
        ci = ep.column(f"videos/{k}/chunk_index").to_numpy().astype(np.int64)
        fi = ep.column(f"videos/{k}/file_index").to_numpy().astype(np.int64)
        fid = ci * chunks_size + fi
        uniq, inv = np.unique(fid, return_inverse=True)
        files = []
        for u in uniq:
            c, f = _chunk_file(int(u), chunks_size)
            files.append(source_file(root, meta.format_path(info, "video_path", video_key=k, chunk_index=c,
                                                            file_index=f, episode_index=0)))
        videos.append(VideoKey(k, info["features"][k], files, inv.astype(np.int64),
                               ep.column(f"videos/{k}/from_timestamp").to_numpy().astype(np.float64),
                               _video_stats_from_table(ep, k)))
    dfi = ep.column("dataset_from_index").to_numpy().astype(np.int64)
    dti = ep.column("dataset_to_index").to_numpy().astype(np.int64)
    bad = np.flatnonzero(dti - dfi != length)
    if len(bad):
        i = bad[0]
        raise CutError(f"{root}: episode {ep_index[i]} has length {length[i]} but dataset_from/to_index "
                       f"{dfi[i]}:{dti[i]}")
    dc = ep.column("data/chunk_index").to_numpy().astype(np.int64)
    df = ep.column("data/file_index").to_numpy().astype(np.int64)
    data_ids = sorted(set((dc * chunks_size + df).tolist()))
    data_files = []
    for d in data_ids:
        c, f = _chunk_file(d, chunks_size)
        data_files.append(source_file(root, meta.format_path(info, "data_path", chunk_index=c, file_index=f,
                                                             episode_chunk=c, episode_index=0)))
    feats = _data_features(info)
    hf_md = None
    if data_files:
        md = pq.read_schema(data_files[0]).metadata or {}
        hf_md = md.get(b"huggingface")
    state: dict[str, Any] = {}

    def read_rows(src_ep: np.ndarray, frame: np.ndarray) -> pa.Table:
        if "table" not in state:
            cols = list(feats) + ["index", "episode_index", "frame_index", "task_index"]
            tabs = []
            for p in data_files:
                if not os.path.isfile(p):
                    raise CutError(f"{p}: data parquet missing")
                have = pq.read_schema(p).names
                miss = [c for c in cols if c not in have and c != "task_index"]
                if miss:
                    raise CutError(f"{p}: missing columns {miss} declared in meta/info.json")
                tabs.append(pq.read_table(p, columns=[c for c in cols if c in have], memory_map=True))
            t = pa.concat_tables(tabs)
            idx = t.column("index").to_numpy()
            state["table"], state["inv"] = t, None
            if not (len(idx) and idx[0] == 0 and len(idx) == idx[-1] + 1 and np.all(np.diff(idx) == 1)):
                inv = np.full(int(idx.max()) + 1 if len(idx) else 0, -1, np.int64)
                inv[idx] = np.arange(len(idx))
                state["inv"] = inv
        t, inv = state["table"], state["inv"]
        pos = dfi[src_ep] + frame
        if inv is not None:
            if pos.max(initial=-1) >= len(inv):
                raise CutError(f"{root}: data rows for global index {int(pos.max())} missing")
            pos = inv[pos]
            if (pos < 0).any():
                raise CutError(f"{root}: data rows for some global indices are missing")
        elif pos.max(initial=-1) >= t.num_rows:
            raise CutError(f"{root}: data parquet holds {t.num_rows} rows, episodes need {int(pos.max()) + 1}")
        keep_cols = [c for c in list(feats) + ["task_index"] if c in t.column_names]
        out = take_rows(t.select(keep_cols), pos)
        # the rows must be the episodes meta/episodes says: checked at every segment's first and
        # last row (rows in between are contiguous by construction)
        new = np.empty(len(pos), bool)
        if len(pos):
            new[0] = True
            np.not_equal(pos[1:], pos[:-1] + 1, out=new[1:])
        edge = np.flatnonzero(new | np.roll(new, -1))
        ec = t.column("episode_index").to_numpy()[pos[edge]]
        fc = t.column("frame_index").to_numpy()[pos[edge]]
        bad = edge[np.flatnonzero((ec != ep_index[src_ep[edge]]) | (fc != frame[edge]))]
        if len(bad):
            j = bad[0]
            got_e = {j: ec[np.searchsorted(edge, j)]}
            got_f = {j: fc[np.searchsorted(edge, j)]}
            raise CutError(f"{root}: data row of global index {int(dfi[src_ep[j]] + frame[j])} is episode "
                           f"{int(got_e[j])} frame {int(got_f[j])}, meta/episodes says episode "
                           f"{int(ep_index[src_ep[j]])} frame {int(frame[j])}")
        return out

    return CutSource(name=name or Path(root).name, family="lerobot-v3.0", root=root,
                     fps=_fps_int(info["fps"], info["_path"]), robot_type=info.get("robot_type"), features=feats,
                     videos=videos, ep_index=ep_index, ep_length=length, ep_task=tasks, read_rows=read_rows,
                     info=info, hf_schema_metadata=hf_md, data_files=data_files, ep_global_from=dfi,
                     task_names=_task_names(root, info))


def _open_v21(root: str, info: dict, name: str | None) -> CutSource:
    rows = []
    for n, obj in meta.read_episodes_v21(root):
        if isinstance(obj, Exception):
            raise CutError(str(obj))
        rows.append(obj)
    rows.sort(key=lambda r: r["episode_index"])
    ep_index = np.array([r["episode_index"] for r in rows], np.int64)
    length = np.array([r["length"] for r in rows], np.int64)
    tasks = [(r.get("tasks") or [""])[0] for r in rows]
    chunks_size = int(info.get("chunks_size", 1000))
    rroot = os.path.realpath(root)
    stats_by_ep: dict[int, dict] = {}
    sp = source_file(root, "meta/episodes_stats.jsonl")
    if os.path.isfile(sp):
        for n, obj in meta.iter_jsonl(sp):
            if isinstance(obj, dict) and "episode_index" in obj:
                stats_by_ep[int(obj["episode_index"])] = obj.get("stats") or {}
    videos = []
    for k in meta.video_keys(info):
        files = [source_file(root, meta.format_path(info, "video_path", episode_chunk=int(e) // chunks_size,
                                                    video_key=k, episode_index=int(e)), rroot) for e in ep_index]
        st = None
        if stats_by_ep and all(k in stats_by_ep.get(int(e), {}) for e in ep_index):
            st = {}
            for s in ("min", "max", "mean", "std") + QKEYS:
                if all(s in stats_by_ep[int(e)][k] for e in ep_index):
                    st[s] = np.array([stats_by_ep[int(e)][k][s] for e in ep_index], np.float64).reshape(-1, 3, 1, 1)
        videos.append(VideoKey(k, info["features"][k], files, np.arange(len(ep_index)),
                               np.zeros(len(ep_index)), st))
    feats = _data_features(info)
    data_paths = [source_file(root, meta.format_path(info, "data_path", episode_chunk=int(e) // chunks_size,
                                                     episode_index=int(e)), rroot) for e in ep_index]

    def read_rows(src_ep: np.ndarray, frame: np.ndarray) -> pa.Table:
        need = np.unique(src_ep)
        tabs, offs = [], np.zeros(len(length), np.int64)
        off = 0
        cols = list(feats) + ["episode_index", "frame_index", "task_index"]
        for e in need:
            p = data_paths[e]
            if not os.path.isfile(p):
                raise CutError(f"{p}: data parquet missing")
            have = pq.read_schema(p).names
            t = pq.read_table(p, columns=[c for c in cols if c in have], memory_map=True)
            if t.num_rows != length[e]:
                raise CutError(f"{p}: {t.num_rows} rows, meta/episodes.jsonl says length {length[e]}")
            t = t.sort_by("frame_index")
            tabs.append(t)
            offs[e] = off
            off += t.num_rows
        t = pa.concat_tables(tabs, promote_options="permissive").combine_chunks()
        out = t.take(pa.array(offs[src_ep] + frame))
        got_f = out.column("frame_index").to_numpy()
        bad = np.flatnonzero(got_f != frame)
        if len(bad):
            j = bad[0]
            raise CutError(f"{data_paths[src_ep[j]]}: frame_index is not 0..length-1 (row {int(frame[j])} "
                           f"holds frame {int(got_f[j])})")
        return out.select([c for c in list(feats) + ["task_index"] if c in out.column_names])

    return CutSource(name=name or Path(root).name, family="lerobot-v2.1", root=root,
                     fps=_fps_int(info["fps"], info["_path"]), robot_type=info.get("robot_type"), features=feats,
                     videos=videos, ep_index=ep_index, ep_length=length, ep_task=tasks, read_rows=read_rows, info=info,
                     task_names=_task_names(root, info))


def probe_video_file(path: str) -> dict:
    """Codec, pix_fmt, size, fps, frame count and start time of a video file, as a dict
    (:func:`curate.video.probe_video`)."""
    vi = probe_video(path)
    return {"codec": vi.codec, "pix_fmt": vi.pix_fmt, "width": vi.width, "height": vi.height, "fps": vi.fps,
            "frames": vi.n_frames, "start": vi.start}


def video_source(name: str, family: str, root: str, episodes: list[dict],
                 frame_data: Callable[[dict], pa.Table | None] | None = None,
                 video_key: str = "observation.images.main") -> CutSource:
    """A source of plain video files (RoboReward, video folder, EgoDex): one episode per
    file, frame k at k/fps. ``episodes``: dicts with ``video_path`` (relative to ``root``),
    ``n_frames``, ``fps``, ``task``. Per-frame data: ``frame_data(ep)`` (a table with
    ``frame_index`` and extra columns, e.g. EgoDex transforms) or timestamp-only rows."""
    if not episodes:
        raise CutError(f"{name}: no episodes")
    probes = []
    for e in episodes:
        p = source_file(root, e["video_path"])
        if not os.path.isfile(p):
            raise CutError(f"{name}: video {p} does not exist")
        probes.append(probe_video_file(p))
    fps_set = sorted({round(float(e["fps"]), 6) for e in episodes})
    if len(fps_set) > 1:
        raise CutError(f"{name}: episodes have different fps {fps_set}; one LeRobot dataset has one fps "
                       "(split the source, e.g. by sub-dataset)")
    fps = _fps_int(fps_set[0], name)
    sizes = sorted({(p["width"], p["height"]) for p in probes})
    if len(sizes) > 1:
        raise CutError(f"{name}: videos have different sizes {sizes}; one LeRobot video feature has one shape")
    for e, p in zip(episodes, probes):
        if abs(p["start"]) > 1e-6:
            raise CutError(f"{name}: {e['video_path']} starts at {p['start']:.4f} s, not 0; lerobot's decoder maps "
                           "timestamps to frame numbers from 0, so it cannot be referenced without re-muxing")
    w, h = sizes[0]
    p0 = probes[0]
    feature = video_feature(h, w, p0["codec"], p0["pix_fmt"], fps)
    n = len(episodes)
    vk = VideoKey(video_key, feature, [source_file(root, e["video_path"]) for e in episodes],
                  np.arange(n), np.zeros(n), None)
    length = np.array([int(e["n_frames"]) for e in episodes], np.int64)
    feats: dict[str, dict] = {}
    tables: list[pa.Table | None] = [None] * n
    if frame_data is not None:
        for i, e in enumerate(episodes):
            t = frame_data(e)
            if t is None:
                continue
            if "frame_index" in t.column_names:
                t = t.sort_by("frame_index")
            if t.num_rows != length[i]:
                raise CutError(f"{name}: {e['video_path']}: per-frame data has {t.num_rows} rows, "
                               f"video has {length[i]} frames")
            ren = {}
            for c in t.column_names:
                if c == "frame_index":
                    continue
                nm = "observation." + c.replace("/", ".")
                typ = t.schema.field(c).type
                if pa.types.is_fixed_size_list(typ):
                    ft = {"dtype": str(typ.value_type).replace("float", "float32") if str(typ.value_type) == "float"
                          else str(typ.value_type), "shape": [typ.list_size], "names": None}
                else:
                    ft = {"dtype": "float32" if str(typ) == "float" else str(typ), "shape": [1], "names": None}
                ft["dtype"] = {"double": "float64", "float": "float32"}.get(ft["dtype"], ft["dtype"])
                if nm in feats and feats[nm] != ft:
                    raise CutError(f"{name}: per-frame column {c} differs in type between episodes")
                feats[nm] = ft
                ren[c] = nm
            tables[i] = t.select(list(ren)).rename_columns(list(ren.values()))
        missing = [episodes[i]["video_path"] for i in range(n) if tables[i] is None or
                   set(tables[i].column_names) != set(feats)]
        if feats and missing:
            raise CutError(f"{name}: per-frame data missing or different for {missing[:5]}")

    def read_rows(src_ep: np.ndarray, frame: np.ndarray) -> pa.Table:
        if not feats:
            return pa.table({})
        offs = np.zeros(n, np.int64)
        need = np.unique(src_ep)
        parts, off = [], 0
        for e in need:
            offs[e] = off
            off += tables[e].num_rows
            parts.append(tables[e].select(list(feats)))
        return pa.concat_tables(parts).take(pa.array(offs[src_ep] + frame))

    return CutSource(name=name, family=family, root=root, fps=fps, robot_type=None, features=feats, videos=[vk],
                     ep_index=np.full(n, -1, np.int64), ep_length=length, ep_task=[e["task"] for e in episodes],
                     read_rows=read_rows)


# ============================================================================ stats
