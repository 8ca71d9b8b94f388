"""``curate check DATASET [--source SRC]``: does a filtered LeRobot v3.0 dataset still match
its sidecars (and its source)? Every mismatch is named; nothing is changed.

Checks, per dataset (DATASET itself, or each dataset of a ``curate filter`` output folder):

* ``meta/``: episode lengths add up to ``total_frames``; the data files hold that many rows;
* each sidecar (``wvm_progress`` / ``sarm_progress`` / ``sample_weights`` /
  ``meta/curate_lineage``, :mod:`curate.lerobot.sidecars`): its ``curate.identity`` stamp
  (row count, ``total_frames``, fingerprint of ``meta/episodes`` + data files) against the
  dataset as it is now; its ``index`` column against the data's ``index``; its
  ``episode_index`` / ``frame_index`` against the data's at the same ``index``;
* with a source (``--source PATH`` or ``NAME=PATH``, else the roots the lineage records):
  every lineage frame exists in the source (episode, frame, global index) and every numeric
  per-frame feature of the dataset equals the source's at that frame.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..lerobot import cut, sidecars
from ..lerobot.layout import row_matrix
from ..paths import files_inside, safe_join
from ..sources.errors import PathEscapes
from ..stage import StageError

MAX_LISTED = 5


def _first(mask: np.ndarray, what) -> str:
    bad = np.flatnonzero(mask)
    more = f" (+{len(bad) - MAX_LISTED} more)" if len(bad) > MAX_LISTED else ""
    return f"{len(bad)} rows, first: " + "; ".join(what(int(i)) for i in bad[:MAX_LISTED]) + more


def _parquet(root: Path, sub: str, probs: list[str] | None = None) -> list[Path]:
    """The Parquet files of ``root/sub`` inside the dataset root; entries that resolve outside
    it are never read and are named as problems."""
    if not (root / sub).is_dir() and not (root / sub).is_symlink():
        return []
    files, escapes = files_inside(root, sub, ".parquet")
    if probs is not None:
        probs += [f"{rel}: resolves outside the dataset root (a symlink); not read" for rel in escapes]
    return files


def _data(root: Path, cols: list[str]) -> pa.Table:
    files = _parquet(root, "data")
    return pa.concat_tables([pq.read_table(f, columns=cols) for f in files]) if files else pa.table({c: [] for c in cols})


def check_dataset(root: str | os.PathLike, sources: dict[str, str] | None = None) -> tuple[list[str], dict]:
    """(problems, summary) for the dataset at ``root``; ``sources``: {dataset name or "": root}."""
    root = Path(root)
    probs: list[str] = []
    info_p = root / "meta" / "info.json"
    try:  # nothing of the checked dataset is read from outside its root
        safe_join(root, "meta/info.json")
    except PathEscapes as exc:
        raise StageError(f"{root}: {exc}") from None
    if not info_p.is_file():
        raise StageError(f"{root}: no meta/info.json (not a LeRobot dataset root)")
    info = json.loads(info_p.read_text())
    total = int(info.get("total_frames", -1))
    ep_files = _parquet(root, "meta/episodes", probs)
    _parquet(root, "data", probs)
    eps = pa.concat_tables([pq.read_table(f, columns=["episode_index", "length"]) for f in ep_files]) \
        if ep_files else None
    if eps is None:
        probs.append("meta/episodes: no files")
    else:
        n_len = int(np.asarray(eps.column("length").to_numpy()).sum())
        if n_len != total:
            probs.append(f"meta/episodes: lengths add up to {n_len} frames, meta/info.json total_frames is {total}")
        if eps.num_rows != int(info.get("total_episodes", -1)):
            probs.append(f"meta/episodes: {eps.num_rows} episodes, meta/info.json total_episodes is "
                         f"{info.get('total_episodes')}")
    data = _data(root, ["index", "episode_index", "frame_index"])
    if data.num_rows != total:
        probs.append(f"data/: {data.num_rows} rows, meta/info.json total_frames is {total}")
    d_idx = data.column("index").to_numpy()
    order = np.argsort(d_idx, kind="stable")
    d_sorted = d_idx[order]
    ident = sidecars.identity(root)
    summary = {"root": str(root), "total_frames": total, "total_episodes": info.get("total_episodes"),
               "fingerprint": ident["fingerprint"], "sidecars": {}}
    present = []
    for s in (s for s in sidecars.ALL if (root / s).is_file()):
        try:
            safe_join(root, s)
            present.append(s)
        except PathEscapes:
            probs.append(f"{s}: resolves outside the dataset root (a symlink); not read")
    if not present:
        probs.append("no curate sidecars (wvm_progress / sarm_progress / sample_weights / meta/curate_lineage)")
    for name in present:
        p = root / name
        t = pq.read_table(p)
        sid = sidecars.read_identity(p)
        summary["sidecars"][name] = {"rows": t.num_rows, "stamped": sid is not None}
        if sid is None:
            probs.append(f"{name}: no curate.identity stamp (written by an older curate, or not by curate)")
        else:
            if sid.get("rows") != t.num_rows:
                probs.append(f"{name}: has {t.num_rows} rows, its stamp says {sid.get('rows')}")
            if sid.get("total_frames") != total:
                probs.append(f"{name}: written for a dataset of {sid.get('total_frames')} frames, "
                             f"the dataset has {total}")
            if sid.get("total_episodes") != info.get("total_episodes"):
                probs.append(f"{name}: written for {sid.get('total_episodes')} episodes, the dataset has "
                             f"{info.get('total_episodes')}")
            if sid.get("fingerprint") != ident["fingerprint"]:
                probs.append(f"{name}: dataset fingerprint {str(sid.get('fingerprint'))[:12]}… at writing, now "
                             f"{ident['fingerprint'][:12]}… (meta/episodes or data files changed since curate "
                             "wrote it, e.g. by lerobot-edit-dataset)")
        if t.num_rows != total:
            probs.append(f"{name}: {t.num_rows} rows for {total} frames")
        if "index" not in t.column_names:
            probs.append(f"{name}: no index column")
            continue
        s_idx = t.column("index").to_numpy()
        pos = np.minimum(np.searchsorted(d_sorted, s_idx), max(len(d_sorted) - 1, 0))
        found = (d_sorted[pos] == s_idx) if len(d_sorted) else np.zeros(len(s_idx), bool)
        if not found.all():
            probs.append(f"{name}: index values not in the data: " +
                         _first(~found, lambda i: f"index {s_idx[i]}"))
        if len(np.unique(s_idx)) != len(s_idx):
            probs.append(f"{name}: duplicate index values")
        if len(s_idx) and found.any():
            rowpos = order[pos]
            for col in ("episode_index", "frame_index"):
                if col in t.column_names:
                    want = data.column(col).to_numpy()[rowpos]
                    got = t.column(col).to_numpy()
                    bad = found & (got != want)
                    if bad.any():
                        probs.append(f"{name}: {col} differs from the data at the same index: " + _first(
                            bad, lambda i: f"index {s_idx[i]}: {col} {got[i]}, data {want[i]}"))
    lin_p = root / sidecars.LINEAGE
    if sources is not None:
        if sidecars.LINEAGE not in present:
            if not lin_p.is_file():
                probs.append(f"{sidecars.LINEAGE}: missing, the frames cannot be traced to a source")
        else:
            summary["notes"] = []
            probs += _check_source(root, pq.read_table(lin_p), sources, info, summary["notes"])
    return probs, summary


def _check_source(root: Path, lin: pa.Table, sources: dict[str, str], info: dict,
                  notes: list[str]) -> list[str]:
    probs = []
    recorded = json.loads((pq.read_schema(root / sidecars.LINEAGE).metadata or {}).get(b"curate.sources", b"{}")
                          or b"{}") or {}
    ds = lin.column("source_dataset").combine_chunks()
    if not pa.types.is_dictionary(ds.type):
        ds = ds.dictionary_encode()
    ds_names = ds.dictionary.to_pylist()
    ds_code = ds.indices.to_numpy()
    feats = [k for k, f in info["features"].items() if f.get("dtype") not in ("video", "image", "string")
             and k not in ("index", "episode_index", "frame_index", "timestamp", "task_index")]
    data = _data(root, ["index"] + feats)
    d_order = np.argsort(data.column("index").to_numpy(), kind="stable")
    lin_idx = lin.column("index").to_numpy()
    for code, name in enumerate(ds_names):
        sel = np.flatnonzero(ds_code == code)
        if not len(sel):
            continue
        path = sources.get(name) or (sources.get("") if len(ds_names) == 1 else None) or \
            (recorded.get(name) or {}).get("root")
        fmt = (recorded.get(name) or {}).get("format", "")
        if not path:
            probs.append(f"source {name!r}: no root (pass --source {name}=PATH)")
            continue
        if not str(fmt).startswith("lerobot") and not (Path(path) / "meta" / "info.json").is_file():
            notes.append(f"source {name!r} ({path}): {fmt or 'not LeRobot'}: per-frame data not compared")
            continue
        try:
            src = cut.open_lerobot(str(path), name)
        except Exception as e:  # noqa: BLE001 - unreadable source: report it, do not crash
            probs.append(f"source {name!r} ({path}): cannot be opened: {type(e).__name__}: {e}")
            continue
        sei = lin.column("source_episode_index").to_numpy()[sel]
        sfi = lin.column("source_frame_index").to_numpy()[sel]
        spos = np.minimum(np.searchsorted(src.ep_index, sei), len(src.ep_index) - 1)
        ok = src.ep_index[spos] == sei
        if not ok.all():
            probs.append(f"source {name!r}: episodes not in the source: " +
                         _first(~ok, lambda i: f"source_episode_index {sei[i]}"))
        ok_f = ok & (sfi >= 0) & (sfi < src.ep_length[spos])
        if not ok_f[ok].all():
            probs.append(f"source {name!r}: frames past their source episode's end: " +
                         _first(ok & ~ok_f, lambda i: f"episode {sei[i]} frame {sfi[i]} (length {src.ep_length[spos[i]]})"))
        sgi = lin.column("source_index").to_numpy(zero_copy_only=False)[sel]
        if src.ep_global_from is not None:
            want = src.ep_global_from[spos] + sfi
            has = ~np.isnan(sgi.astype(np.float64))
            bad = ok_f & has & (np.nan_to_num(sgi.astype(np.float64), nan=-1).astype(np.int64) != want)
            if bad.any():
                probs.append(f"source {name!r}: source_index differs from the source's index: " +
                             _first(bad, lambda i: f"episode {sei[i]} frame {sfi[i]}: {sgi[i]}, source {want[i]}"))
        d_sorted = data.column("index").to_numpy()[d_order]
        at = np.minimum(np.searchsorted(d_sorted, lin_idx[sel]), max(len(d_sorted) - 1, 0))
        in_data = (d_sorted[at] == lin_idx[sel]) if len(d_sorted) else np.zeros(len(sel), bool)
        good = np.flatnonzero(ok_f & in_data)  # frames present here and in the source: compare them
        if not len(good) or not feats:
            continue
        try:
            srows = src.read_rows(spos[good], sfi[good])
        except cut.CutError as e:
            probs.append(f"source {name!r}: {e}")
            continue
        dpos = d_order[at[good]]
        for f in feats:
            if f not in srows.column_names:
                probs.append(f"source {name!r}: has no feature {f!r}")
                continue
            a = _matrix(data.column(f).take(pa.array(dpos)))
            b = _matrix(srows.column(f))
            diff = ~np.all((a == b) | (np.isnan(a) & np.isnan(b)), axis=1) if a.shape == b.shape else None
            if diff is None:
                probs.append(f"source {name!r}: {f} has shape {a.shape[1:]} here, {b.shape[1:]} in the source")
            elif diff.any():
                probs.append(f"source {name!r}: {f} differs from the source frame it traces to: " + _first(
                    diff, lambda i: f"index {lin_idx[sel][good][i]} <- episode {sei[good][i]} frame {sfi[good][i]}"))
    return probs


def _matrix(col) -> np.ndarray:
    return np.asarray(row_matrix(col), np.float64)


def dataset_roots(path: str | os.PathLike) -> list[Path]:
    """DATASET itself, or every dataset of a ``curate filter`` output folder."""
    p = Path(path)
    if (p / "meta" / "info.json").is_file():
        return [p]
    subs = sorted(d for d in p.iterdir() if (d / "meta" / "info.json").is_file()) if p.is_dir() else []
    if not subs:
        raise StageError(f"{p}: neither a LeRobot dataset (meta/info.json) nor a folder of them")
    return subs


def run_check(path: str | os.PathLike, sources: dict[str, str] | None = None) -> dict:
    """{"ok": bool, "datasets": {root: {"problems": [...], ...summary}}}."""
    out = {"ok": True, "datasets": {}}
    for r in dataset_roots(path):
        probs, summ = check_dataset(r, sources)
        out["datasets"][str(r)] = {**summ, "problems": probs}
        out["ok"] &= not probs
    return out
