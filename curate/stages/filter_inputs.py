"""``curate filter``'s inputs: finding the catalog and each dataset's source (root, format), reading
the catalog, and matching the quality episodes to each source (:func:`prepare_dataset` →
:class:`Prepared`; every mismatch is returned as a problem, nothing is written here)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import InputError, first_line
from ..lerobot import cut
from ..sources import get_reader
from ..sources.base import EpisodeRef, SourceConfig
from ..sources.errors import PathEscapes
from ..stage import StageError
from .filter_quality import Quality, _problem_list

if TYPE_CHECKING:  # why: annotations only; filter imports this module (a true cycle)
    from .filter import FilterConfig


def _read_manifest(d: Path) -> dict:
    p = d / "_manifest.json"
    if p.is_file():
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
    return {}


def find_catalog(quality_dir: Path, catalog: str | None = None) -> Path:
    cands: list[tuple[str, Path]] = []
    if catalog:
        p = Path(catalog)
        cands.append(("--catalog", p / "episodes.parquet" if p.is_dir() else p))
    else:
        m = _read_manifest(quality_dir)
        inputs = m.get("inputs") if isinstance(m.get("inputs"), dict) else {}
        for key in ("catalog", "ingest"):  # `curate score` records inputs.ingest (the ingest folder)
            c = inputs.get(key)
            if c:
                p = Path(c)
                if not p.is_absolute():
                    p = quality_dir / p
                cands.append((f"{quality_dir / '_manifest.json'} inputs.{key}",
                              p / "episodes.parquet" if p.suffix != ".parquet" else p))
        cands.append(("default", quality_dir.parent / "ingest" / "episodes.parquet"))
    for why, p in cands:
        if p.is_file():
            return p
    tried = "; ".join(f"{p} ({why})" for why, p in cands)
    raise StageError(f"no catalog found (tried {tried}); pass --catalog <ingest dir or episodes.parquet>")


def find_sources(catalog_path: Path, overrides: dict[str, str], recipe: dict | None) -> dict[str, dict]:
    """{dataset: {"format", "path"}} from the ingest manifest, the recipe and --source."""
    out: dict[str, dict] = {}
    if recipe:
        for s in recipe.get("sources") or []:
            out[s["name"]] = {"format": s["format"], "path": str(s["path"]), **{k: v for k, v in s.items()
                                                                             if k not in ("name", "format", "path")}}
    m = _read_manifest(catalog_path.parent)
    for name, s in (m.get("inputs") or {}).items():
        if isinstance(s, dict) and "path" in s:
            out.setdefault(name, {}).update({"format": s.get("format", out.get(name, {}).get("format")),
                                             "path": str(s["path"])})
    for name, path in overrides.items():
        out.setdefault(name, {})["path"] = path
    return out


def pd_fill(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return np.where(np.isnan(a), -1, a)


def _catalog(path: Path) -> dict[str, pa.Table]:
    try:
        t = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise InputError("unreadable catalog", path, first_line(exc)) \
            from exc
    need = ["episode_key", "dataset", "format", "source_id", "episode_index", "task", "source_fps",
            "n_source_frames", "video_path"]
    miss = [c for c in need if c not in t.column_names]
    if miss:
        raise StageError(f"{path}: not a curate catalog (missing {miss})")
    out = {}
    for d in pc.unique(t.column("dataset")).to_pylist():
        out[d] = t.filter(pc.equal(t.column("dataset"), d))
    return out


@dataclass
class Prepared:
    name: str
    spec: dict
    src: cut.CutSource
    q_eps: np.ndarray  # quality episode ids of this dataset (in source order)
    src_pos: np.ndarray  # per quality episode: position in src's episode arrays
    report: dict = field(default_factory=dict)
    action_chunk: int = 10  # H: the policy's action chunk (recipe / catalog action_chunk)


def _action_chunk(spec: dict, cat: pa.Table | None) -> int:
    """H of a dataset: the recipe's ``sources[].action_chunk``, else the catalog's (largest), else 10."""
    if spec.get("action_chunk"):
        return int(spec["action_chunk"])
    if cat is not None and "action_chunk" in cat.column_names and cat.column("action_chunk").null_count < cat.num_rows:
        return int(pc.max(cat.column("action_chunk")).as_py())
    return 10



def prepare_dataset(name: str, spec: dict, cat: pa.Table | None, q: Quality, q_eps: np.ndarray,
                    cfg: FilterConfig) -> tuple[Prepared | None, list[str]]:
    """Open the source, match the quality episodes to it. Returns (prepared, problems)."""
    probs: list[str] = []
    root = spec.get("path")
    fmt = str(spec.get("format") or (cat.column("format")[0].as_py() if cat is not None and cat.num_rows else ""))
    if not root:
        return None, [f"dataset {name!r}: source root unknown (not in the ingest manifest; pass --source {name}=PATH)"]
    if cat is None:
        return None, [f"dataset {name!r}: {len(q_eps)} quality episodes, none in the catalog"]
    keys = q.key[q_eps]
    ck = cat.column("episode_key").to_numpy(zero_copy_only=False).astype(str)
    status = cat.column("status").to_numpy(zero_copy_only=False).astype(str) if "status" in cat.column_names \
        else np.full(len(ck), "ok")
    pos_in_cat = {k: i for i, k in enumerate(ck)}
    not_in_cat = [k for k in keys if k not in pos_in_cat]
    if not_in_cat:
        probs.append(f"dataset {name!r}: " + _problem_list("quality episodes are not in the catalog", not_in_cat))
    qset = set(keys.tolist())
    missing = [f"{k} (episode_index {cat.column('episode_index')[i].as_py()})" for i, k in enumerate(ck)
               if status[i] == "ok" and k not in qset]
    if missing and not cfg.allow_missing:
        probs.append(f"dataset {name!r}: " + _problem_list(
            "catalog episodes (status ok) have no rows in the quality tables", missing))
    if probs:
        return None, probs
    ci = np.array([pos_in_cat[k] for k in keys], np.int64)

    try:
        if fmt.startswith("lerobot"):
            src = cut.open_lerobot(root, name)
        else:
            src = _file_source(name, fmt, root, cat, ci, spec)
    except (cut.SourceEscape, PathEscapes) as e:  # the path policy stops the command, not one dataset
        raise StageError(f"dataset {name!r}: {e} (nothing was written)") from None
    except cut.CutError as e:
        return None, [f"dataset {name!r}: {e}"]
    except Exception as e:  # unreadable metadata etc.
        return None, [f"dataset {name!r} ({root}): {type(e).__name__}: {e}"]
    qlen = q.ep_len[q_eps]
    if fmt.startswith("lerobot"):
        cat_ei = cat.column("episode_index").to_numpy(zero_copy_only=False)[ci]
        ei = np.where(pd_fill(cat_ei) >= 0, pd_fill(cat_ei), -1).astype(np.int64)
        if q.ep_index_col is not None:
            qi = q.ep_index_col[q_eps]
            diff = np.flatnonzero((qi >= 0) & (qi != ei))
            if len(diff):
                probs.append(f"dataset {name!r}: " + _problem_list(
                    "quality episodes have another episode_index than the catalog",
                    [f"{keys[i]}: quality {qi[i]}, catalog {ei[i]}" for i in diff]))
        sp = np.searchsorted(src.ep_index, ei)
        sp = np.minimum(sp, len(src.ep_index) - 1)
        absent = np.flatnonzero(src.ep_index[sp] != ei)
        if len(absent):
            probs.append(f"dataset {name!r} ({root}): " + _problem_list(
                "quality episodes are not in the source's meta/episodes",
                [f"episode_index {ei[i]} ({keys[i]})" for i in absent]))
        src_pos = sp
    else:
        src_pos = np.arange(len(q_eps), dtype=np.int64)
    if not probs:
        slen = src.ep_length[src_pos]
        diff = np.flatnonzero(slen != qlen)
        if len(diff):
            what = [f"{keys[i]}" + (f" (episode_index {src.ep_index[src_pos[i]]})" if src.ep_index[src_pos[i]] >= 0
                                    else "") + f": quality {qlen[i]} frames, source {slen[i]}" for i in diff]
            probs.append(f"dataset {name!r} ({root}): " + _problem_list("episodes differ in frame count", what))
        if q.index_col is not None and src.family == "lerobot-v3.0" and not probs:
            # the quality table's global index (where given) must be the source's
            dfi = src.ep_global_from
            pos, seg, off = cut.expand_segments(q.ep_start[q_eps], q.ep_len[q_eps])
            got = q.index_col[pos]
            want = dfi[src_pos][seg] + off
            bad = np.flatnonzero((got >= 0) & (got != want))
            if len(bad):
                j = bad[0]
                probs.append(f"dataset {name!r} ({root}): {len(bad)} quality rows carry another global index "
                             f"than the source, first: {keys[seg[j]]} frame {off[j]}: index {got[j]}, source "
                             f"{want[j]}")
    if probs:
        return None, probs
    return Prepared(name, {**spec, "format": fmt}, src, q_eps, src_pos), []


def _file_source(name: str, fmt: str, root: str, cat: pa.Table, ci: np.ndarray, spec: dict) -> cut.CutSource:
    rows = cat.take(pa.array(ci)).to_pylist()
    eps = []
    for r in rows:
        n = r.get("n_source_frames")
        fps = r.get("source_fps")
        if n is None or fps is None or (isinstance(fps, float) and math.isnan(fps)):
            pr = cut.probe_video_file(cut.source_file(root, r["video_path"]))
            n = n if n is not None else pr["frames"]
            fps = fps if fps is not None and not (isinstance(fps, float) and math.isnan(fps)) else pr["fps"]
        if r.get("from_timestamp") not in (None, 0, 0.0):
            raise cut.CutError(f"{r['video_path']}: episode starts at {r['from_timestamp']} s inside its file; "
                               "only whole-file episodes are supported for this format")
        eps.append({"video_path": r["video_path"], "n_frames": n, "fps": fps, "task": r["task"],
                    "source_id": r["source_id"], "episode_key": r["episode_key"]})
    frame_data = None
    if fmt == "egodex":
        frame_data = _egodex_frame_data(name, root, spec)
    return cut.video_source(name, fmt, root, eps, frame_data)


def _egodex_frame_data(name: str, root: str, spec: dict):
    opts = {k: v for k, v in spec.items() if k not in ("format", "path", "name")}
    reader = get_reader(SourceConfig(name=name, format="egodex", path=root, options=opts))

    def fd(e: dict):
        ref = EpisodeRef(dataset=name, format="egodex", source_id=e["source_id"], episode_index=None, task=e["task"],
                         source_fps=float(e["fps"]), n_source_frames=e["n_frames"], camera=None,
                         video_path=e["video_path"], from_timestamp=0.0, to_timestamp=None, width=None, height=None,
                         split=None, embodiment=None, labels={}, data_path=e["source_id"] + ".hdf5")
        return reader.frame_data(ref)

    return fd
