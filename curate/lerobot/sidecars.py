"""Sidecar tables of a filtered LeRobot v3.0 dataset, each stamped with the identity of the
dataset it describes (``curate filter`` writes them, ``curate check`` verifies them).

Sidecars (keyed by the filtered dataset's OWN global ``index``, lerobot's convention):

* ``wvm_progress.parquet``: ``index, episode_index, frame_index, progress_sparse,
  progress_dense`` (float32) — the WVM value V per frame (both columns: WVM has one head);
* ``sarm_progress.parquet`` (the file lerobot's RA-BC reads by default), same columns: the
  filter rule encoded so that RA-BC's weights reproduce it (:mod:`.rabc`; metadata
  ``curate.progress`` says how and for which ``chunk_size``);
* ``sample_weights.parquet``: ``index, weight`` (float32 >= 0; lerobot's proposed static
  sample weighting);
* ``meta/curate_lineage.parquet``: per frame where it came from — ``index, episode_index,
  frame_index`` (this dataset) and ``source_dataset, episode_key, source_episode_index,
  source_frame_index, source_index`` (the source; ``episode_key`` + ``source_frame_index``
  join the ``quality/`` tables' ``episode_key`` + ``frame_index``, ``source_index`` their
  ``index``).

Every sidecar's Parquet schema metadata carries ``curate.identity`` (JSON): ``rows`` (its own
row count), ``total_frames`` / ``total_episodes`` (meta/info.json) and ``fingerprint`` —
sha256 over the bytes of ``meta/episodes/**.parquet`` and, per ``data/**.parquet``, its
path, size and row count (read from the footer: no data is read). An edit of the dataset
(lerobot's ``delete_episodes``, a re-aggregation, a rewritten data file) changes it.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..paths import files_inside

PROGRESS = "wvm_progress.parquet"
PROGRESS_ALIAS = "sarm_progress.parquet"
WEIGHTS = "sample_weights.parquet"
LINEAGE = "meta/curate_lineage.parquet"
ALL = (PROGRESS, PROGRESS_ALIAS, WEIGHTS, LINEAGE)
IDENTITY_KEY = b"curate.identity"
FINGERPRINT_OF = "sha256: meta/episodes/**.parquet bytes + data/**.parquet (path, size, rows)"


def _files(root: Path, sub: str) -> list[Path]:
    """The Parquet files under ``root/sub`` that resolve inside ``root`` (links that escape it are
    never read: the fingerprint then differs and ``curate check`` names them)."""
    return files_inside(root, sub, ".parquet")[0] if (root / sub).is_dir() else []


def identity(root: str | os.PathLike) -> dict:
    """The identity of the LeRobot v3.0 dataset at ``root`` (see the module doc)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    h = hashlib.sha256()
    for p in _files(root, "meta/episodes"):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    for p in _files(root, "data"):
        rows = pq.ParquetFile(p).metadata.num_rows
        h.update(f"{p.relative_to(root).as_posix()}\0{p.stat().st_size}\0{rows}\0".encode())
    return {"total_frames": int(info.get("total_frames", -1)), "total_episodes": int(info.get("total_episodes", -1)),
            "fingerprint": h.hexdigest(), "fingerprint_of": FINGERPRINT_OF}


def read_identity(path: str | os.PathLike) -> dict | None:
    md = pq.read_schema(path).metadata or {}
    raw = md.get(IDENTITY_KEY)
    return json.loads(raw) if raw else None


def _md(ident: dict, rows: int, provenance: dict | None, extra: dict | None = None) -> dict:
    md = {b"curate.sidecar": b"1", IDENTITY_KEY: json.dumps({**ident, "rows": int(rows), "index": "this dataset"},
                                                             sort_keys=True).encode()}
    if provenance:
        md[b"curate.provenance"] = json.dumps(provenance, sort_keys=True, default=str).encode()
        md[b"reward_model_path"] = str(provenance.get("model", "curate-wvm")).encode()
    for k, v in (extra or {}).items():
        md[k.encode()] = json.dumps(v, sort_keys=True, default=str).encode()
    return md


def _str_column(codes: np.ndarray, names) -> pa.Array:
    """Plain strings (readers join them with the quality tables' strings without casts; the
    Parquet pages stay dictionary-encoded)."""
    d = pa.DictionaryArray.from_arrays(pa.array(np.asarray(codes, np.int32)), pa.array(list(names), pa.string()))
    return d.cast(pa.string())


def write_sidecars(root: Path, index: np.ndarray, episode_index: np.ndarray, frame_index: np.ndarray,
                   progress: np.ndarray | None, weight: np.ndarray | None, provenance: dict | None = None,
                   lineage: dict | None = None, progress_meta: dict | None = None,
                   rabc_progress: np.ndarray | None = None) -> list[str]:
    """Write the sidecars of the (complete) dataset at ``root``, stamped with its identity.

    All per-row arrays (N,) in this dataset's row order. ``progress``: the value V per frame
    (both progress columns; WVM has one head); ``weight``: the rule's weight; ``lineage``:
    {"dataset": (codes (N,), names), "episode_key": (codes (N,), names), "source_episode_index"
    (N,), "source_frame_index" (N,), "source_index" (N,) (-1: none), "sources": {name: {root,
    format}}}; ``rabc_progress``: the progress written as ``sarm_progress.parquet`` (the rule
    encoded for RA-BC; without it that file is ``wvm_progress.parquet`` under a second name);
    ``progress_meta``: its JSON metadata (how it was derived, who honours it). Returns the paths
    written, relative to ``root``."""
    root = Path(root)
    ident = identity(root)
    n = len(index)
    out = []
    idx = pa.array(np.asarray(index, np.int64))
    ep = pa.array(np.asarray(episode_index, np.int64))
    fi = pa.array(np.asarray(frame_index, np.int64))
    def progress_file(values, name, meta):
        v = pa.array(np.asarray(values, np.float32))
        t = pa.table({"index": idx, "episode_index": ep, "frame_index": fi, "progress_sparse": v, "progress_dense": v})
        pq.write_table(t.replace_schema_metadata(_md(ident, n, provenance, meta)), root / name,
                       use_dictionary=["episode_index"])
        out.append(name)

    if progress is not None:
        progress_file(progress, PROGRESS, {"curate.progress": {"holds": "the WVM value V per frame"}})
    if rabc_progress is not None:  # the rule, encoded for lerobot's RA-BC (curate/lerobot/rabc.py)
        progress_file(rabc_progress, PROGRESS_ALIAS, progress_meta)
    elif progress is not None:
        _link_or_copy(root / PROGRESS, root / PROGRESS_ALIAS)
        out.append(PROGRESS_ALIAS)
    if weight is not None:
        t = pa.table({"index": idx, "weight": pa.array(np.asarray(weight, np.float32))})
        pq.write_table(t.replace_schema_metadata(_md(ident, n, provenance)), root / WEIGHTS, use_dictionary=False)
        out.append(WEIGHTS)
    if lineage is not None:
        si = np.asarray(lineage["source_index"], np.int64)
        t = pa.table({"index": idx, "episode_index": ep, "frame_index": fi,
                      "source_dataset": _str_column(*lineage["dataset"]),
                      "episode_key": _str_column(*lineage["episode_key"]),
                      "source_episode_index": pa.array(np.asarray(lineage["source_episode_index"], np.int64)),
                      "source_frame_index": pa.array(np.asarray(lineage["source_frame_index"], np.int64)),
                      "source_index": pa.array(si, mask=si < 0)})
        (root / LINEAGE).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t.replace_schema_metadata(_md(ident, n, provenance, {"curate.sources": lineage.get("sources")})),
                       root / LINEAGE, use_dictionary=["source_dataset", "episode_key", "episode_index"])
        out.append(LINEAGE)
    return out


def _link_or_copy(src: Path, dst: Path) -> None:
    from .meta_writer import link_or_copy

    link_or_copy(src, dst)
