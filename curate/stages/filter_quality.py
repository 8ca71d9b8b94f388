"""``curate filter``'s quality tables: :class:`Quality` and :func:`load_quality` (``chunks.parquet``,
``values.parquet``), ``episodes.parquet``'s per-episode quality, the checked Parquet readers and
:class:`QualityMismatch` (a quality table that does not match its dataset)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import InputError, first_line
from ..stage import StageError

MAX_LISTED = 5


class QualityMismatch(StageError):
    """The quality tables do not match the datasets they claim to describe."""



def _problem_list(what: str, items: list[str]) -> str:
    more = f" (+{len(items) - MAX_LISTED} more)" if len(items) > MAX_LISTED else ""
    return f"{len(items)} {what}: " + "; ".join(items[:MAX_LISTED]) + more



def _read(path: Path, columns: list[str], required: list[str], dictionary: tuple[str, ...] = ()) -> pa.Table:
    if not path.is_file():
        raise StageError(f"{path}: missing (written by `curate score`)")
    try:
        have = pq.read_schema(path).names
    except (pa.ArrowException, OSError) as exc:
        raise InputError("not a Parquet file", path, first_line(exc)) \
            from exc
    miss = [c for c in required if c not in have]
    if miss:
        raise StageError(f"{path}: missing columns {miss} (has {have})")
    try:
        return pq.read_table(path, columns=[c for c in columns if c in have], memory_map=True,
                             read_dictionary=[c for c in dictionary if c in have] or None)
    except (pa.ArrowException, OSError) as exc:
        raise InputError("unreadable Parquet file", path, first_line(exc)) from exc


def _dict_codes(col: pa.ChunkedArray) -> tuple[np.ndarray, pa.Array]:
    """(int64 codes per row, dictionary) of a string column read as dictionary (no string
    materialisation: 10M episode keys cost a few ms)."""
    if not pa.types.is_dictionary(col.type):
        enc = col.combine_chunks().dictionary_encode()
        return enc.indices.to_numpy().astype(np.int64), enc.dictionary
    chunks = [c for c in col.chunks if len(c)]
    if not chunks:
        return np.zeros(0, np.int64), pa.array([], pa.string())
    dictionary = chunks[0].dictionary
    parts = []
    for c in chunks:
        if c.dictionary.equals(dictionary):
            parts.append(c.indices.to_numpy(zero_copy_only=False).astype(np.int64))
        else:  # remap this chunk's dictionary onto the first one (extending it)
            new = pc.index_in(c.dictionary, value_set=dictionary).to_numpy(zero_copy_only=False)
            new = np.where(np.isnan(new.astype(np.float64)), -1, new).astype(np.int64)
            miss = np.flatnonzero(new < 0)
            if len(miss):
                dictionary = pa.concat_arrays([dictionary, c.dictionary.take(pa.array(miss))])
                new[miss] = len(dictionary) - len(miss) + np.arange(len(miss))
            parts.append(new[c.indices.to_numpy(zero_copy_only=False).astype(np.int64)])
    return np.concatenate(parts), dictionary


@dataclass
class Quality:
    """Per-frame arrays (rows grouped by episode, frames in order) and per-episode arrays."""
    dataset: np.ndarray  # per episode: dataset name
    key: np.ndarray  # per episode: episode_key
    ep_start: np.ndarray  # per episode: first row
    ep_len: np.ndarray
    ep_index_col: np.ndarray | None  # per episode: the quality table's episode_index (or None)
    row_ep: np.ndarray  # per row: episode id
    frame: np.ndarray
    delta: np.ndarray
    value: np.ndarray | None
    index_col: np.ndarray | None  # per row: the quality table's LeRobot global index (nullable → -1)


def load_quality(qdir: Path) -> Quality:
    t = _read(qdir / "chunks.parquet", ["dataset", "episode_key", "episode_index", "frame_index", "source_index",
                                        "index", "delta"],
              ["dataset", "episode_key", "frame_index", "delta"], dictionary=("dataset", "episode_key"))
    n = t.num_rows
    if n == 0:
        raise StageError(f"{qdir / 'chunks.parquet'}: empty")
    codes, dictionary = _dict_codes(t.column("episode_key"))
    used = np.flatnonzero(np.bincount(codes, minlength=len(dictionary)))
    if len(used) != len(dictionary):  # a dictionary may hold unused keys: compact it
        remap = np.full(len(dictionary), -1, np.int64)
        remap[used] = np.arange(len(used))
        codes, dictionary = remap[codes], dictionary.take(pa.array(used))
    keys = dictionary.to_numpy(zero_copy_only=False)
    frame = np.asarray(t.column("frame_index").to_numpy(), np.int64)
    order = None
    starts, lens, row_ep, ok = _episode_runs(codes, frame, len(keys))
    if not ok:  # not grouped by episode / not in frame order: sort once and check again
        order = np.lexsort((frame, codes))
        codes, frame = codes[order], frame[order]
        starts, lens, row_ep, ok = _episode_runs(codes, frame, len(keys))
    if not ok:
        expect = np.arange(n) - starts[row_ep]
        bad = np.flatnonzero(frame != expect)
        probs = []
        for e in np.unique(row_ep[bad])[:MAX_LISTED]:
            f = frame[starts[e]:starts[e] + lens[e]]
            dup = len(f) - len(np.unique(f))
            probs.append(f"{keys[codes[starts[e]]]}: {lens[e]} rows with frame_index {int(f.min())}..{int(f.max())}"
                         + (f", {dup} duplicated" if dup else ", gaps"))
        raise QualityMismatch(f"{qdir / 'chunks.parquet'}: {len(np.unique(row_ep[bad]))} episodes do not have "
                              f"frame_index 0..n-1 exactly once: " + "; ".join(probs))

    def col(name, dtype=None, fill=None):
        if name not in t.column_names:
            return None
        c = t.column(name)
        if fill is not None and c.null_count:
            c = pc.fill_null(c, fill)
        a = c.to_numpy()
        if dtype is not None:
            a = np.asarray(a, dtype)
        return a[order] if order is not None else a

    delta = col("delta", np.float64)
    dcodes, ddict = _dict_codes(t.column("dataset"))
    if order is not None:
        dcodes = dcodes[order]
    ds_ep = np.asarray(ddict.to_numpy(zero_copy_only=False), dtype=object)[dcodes[starts]].astype(str)
    epi = col("episode_index", np.int64, -1)
    idx = col("source_index", np.int64, -1)  # the SOURCE's global index (older quality tables: "index")
    if idx is None:
        idx = col("index", np.int64, -1)
    value = None
    vpath = qdir / "values.parquet"
    if vpath.is_file():
        value = _aligned_values(vpath, dictionary, codes, frame)
        bad = ~np.isfinite(value)
        if bad.any():  # refused: NaN would become NaN rows of wvm_progress.parquet
            eps = np.unique(codes[bad])
            raise InputError("values are not finite", vpath,
                             f"{int(bad.sum())} rows of {len(eps)} episodes hold NaN / inf (e.g. {keys[eps[0]]}); "
                             "rescore them with `curate score` (a progress sidecar never carries NaN)")
    return Quality(ds_ep, np.asarray(keys[codes[starts]]).astype(str), starts, lens,
                   None if epi is None else epi[starts], row_ep, frame, delta, value, idx)


def _episode_runs(codes: np.ndarray, frame: np.ndarray, n_keys: int):
    """(starts, lengths, episode id per row, ok): ok when every episode's rows are contiguous
    and carry frame_index 0..n-1 in order."""
    n = len(codes)
    new = np.empty(n, bool)
    new[0] = True
    np.not_equal(codes[1:], codes[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    lens = np.diff(np.append(starts, n))
    row_ep = np.cumsum(new) - 1
    ok = len(starts) == n_keys and bool(np.array_equal(frame, np.arange(n) - starts[row_ep]))
    return starts, lens, row_ep, ok


def _aligned_values(vpath: Path, dictionary: pa.Array, codes: np.ndarray, frame: np.ndarray) -> np.ndarray:
    v = _read(vpath, ["episode_key", "frame_index", "value"], ["episode_key", "frame_index", "value"],
              dictionary=("episode_key",))
    vcodes, vdict = _dict_codes(v.column("episode_key"))
    remap = pc.fill_null(pc.index_in(vdict, value_set=dictionary), -1).to_numpy().astype(np.int64)
    vc = remap[vcodes] if len(vcodes) else vcodes
    vf = np.asarray(v.column("frame_index").to_numpy(), np.int64)
    vcol = v.column("value")
    val = (pc.fill_null(vcol.cast(pa.float64()), float("nan")) if vcol.null_count else vcol).to_numpy()
    if not (len(vc) == len(codes) and np.array_equal(vc, codes) and np.array_equal(vf, frame)):
        vcn = vc
        o = np.lexsort((vf, vcn))
        vcn, vf, val = vcn[o], vf[o], val[o]
        keep = vcn >= 0
        vcn, vf, val = vcn[keep], vf[keep], val[keep]
        if not (len(vcn) == len(codes) and np.array_equal(vcn, codes) and np.array_equal(vf, frame)):
            raise QualityMismatch(f"{vpath}: rows do not match chunks.parquet ({len(vcn)} matching rows for "
                                  f"{len(codes)} chunks; every (episode_key, frame_index) must be in both)")
    return val



def _episode_quality(qdir: Path, q: Quality) -> np.ndarray:
    t = _read(qdir / "episodes.parquet", ["episode_key", "quality"], ["episode_key", "quality"])
    ks = t.column("episode_key").to_numpy(zero_copy_only=False).astype(str)
    qual = pc.fill_null(t.column("quality").cast(pa.float64()), float("nan")).to_numpy()
    m = dict(zip(ks, qual))
    missing = [k for k in q.key if k not in m]
    if missing:
        raise QualityMismatch(f"{qdir / 'episodes.parquet'}: " + _problem_list(
            "episodes of chunks.parquet have no row", list(missing)))
    return np.array([m[k] for k in q.key], np.float64)

