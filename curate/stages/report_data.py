"""Per-episode records of the report: curves, segments, kept frames, ground truth, video range.

One record per scored episode (every episode, not a sample), JSON-ready (NaN -> None),
consumed by the page's script (``curate/assets/report/report.js``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..lerobot.runs import chunk_safe_runs
from ..value.labels import gt_curve

SEGMENT_TYPES = ("hesitation", "retry")


def _num(x, nd: int = 4):
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _series(a, nd: int = 3) -> list | None:
    if a is None:
        return None
    a = np.asarray(a, np.float64)
    return [None if not math.isfinite(x) else round(float(x), nd) for x in a]


def runs_of(mask: np.ndarray) -> list[list[int]]:
    """[[start, end), ...] of the True runs of a bool array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(m[1:] != m[:-1])
    return [[int(a), int(b)] for a, b in zip(d[::2], d[1::2])]


def kept_mask(delta: np.ndarray | None, quality: float | None, fr: dict | None,
              dataset: str | None = None) -> np.ndarray | None:
    """Frames of one episode the filter run ``fr`` (filter_report.json) keeps, or None.

    The rule applied to this episode's Δ as ``curate filter`` does: ``top``/``binary``
    keep Δ >= κ (NaN never), ``episodes`` keeps the whole episode iff quality >= κ_episodes;
    cut mode then bridges gaps < ``merge_gap``, drops runs shorter than ``min_run`` and extends
    runs by ``extend`` (``lerobot.runs.chunk_safe_runs``, as the filter does). ``awr`` only weights frames: None."""
    if not fr or delta is None:
        return None
    rule = fr.get("rule")
    n = len(delta)
    if rule in ("top", "binary"):
        kappa = fr.get("kappa")
        if kappa is None:
            return None
        d = np.asarray(delta, np.float64)
        keep = np.isfinite(d) & (d >= float(kappa))
    elif rule == "episodes":
        k = fr.get("kappa_episodes")
        if k is None or quality is None:
            return None
        keep = np.full(n, float(quality) >= float(k))
    else:
        return None
    if fr.get("mode", "cut") == "cut" and n:
        # the dataset's own min_run (None in the top level means "the action chunk H")
        ds = (fr.get("datasets") or {}).get(dataset) or {} if dataset else {}
        min_run = ds.get("min_run") or fr.get("min_run") or fr.get("action_chunk") or 1
        runs = chunk_safe_runs(np.zeros(n, np.int64), keep, np.array([n]), int(min_run),
                               int(fr.get("merge_gap") or 0), int(fr.get("extend") or 0))
        keep = np.zeros(n, bool)
        for a, b in zip(runs.start, runs.end):
            keep[a:b] = True
    return keep


def check_flag(gt_type: str | None, seg_types: list[str]) -> str | None:
    """How detection compares with the annotation: 'false hesitation', 'missed retry', 'ok', ..."""
    if gt_type is None:
        return None
    found = set(seg_types)
    if gt_type == "expert":
        return "false " + "+".join(t for t in SEGMENT_TYPES if t in found) if found else "ok"
    if gt_type not in found:
        return f"missed {gt_type}"
    return "ok"


def source_roots(ingest_dir: Path | None, filter_report: dict | None, overrides: dict | None) -> dict[str, str]:
    """Dataset name -> source root: ``overrides``, else the ingest manifest's inputs, else the filter report's."""
    roots: dict[str, str] = {}
    if filter_report:
        for name, d in (filter_report.get("datasets") or {}).items():
            if d.get("source_root") and not d.get("merged_from"):
                roots[name] = d["source_root"]
        for name, d in ((filter_report.get("inputs") or {}).get("sources") or {}).items():
            if isinstance(d, dict) and d.get("path"):
                roots.setdefault(name, d["path"])
    if ingest_dir and (Path(ingest_dir) / "_manifest.json").is_file():
        man = json.loads((Path(ingest_dir) / "_manifest.json").read_text())
        for name, d in (man.get("inputs") or {}).items():
            if isinstance(d, dict) and d.get("path"):
                roots[name] = d["path"]
    roots.update(overrides or {})
    return roots


def episode_records(values, episodes, segments, chunks, catalog, ann_lookup, fr: dict | None,
                    linker, roots: dict[str, str]) -> list[dict[str, Any]]:
    """One JSON-ready record per row of ``episodes`` (polars frames; ``segments``/``chunks``/``catalog``
    may be None; ``ann_lookup(dataset, episode_index)`` -> annotation dict or None)."""
    def groups(df, cols):
        if df is None:
            return {}
        return {k[0]: g for k, g in df.select(cols).group_by("episode_key", maintain_order=True)}

    v_cols = ["episode_key", "frame_index", "value"] + (["value_std"] if "value_std" in values.columns else [])
    vals = groups(values, v_cols)
    segs = groups(segments, ["episode_key", "type", "start", "end", "confidence"])
    dels = groups(chunks, ["episode_key", "frame_index", "delta"])
    cat = {} if catalog is None else {r["episode_key"]: r for r in catalog.to_dicts()}
    out = []
    for e in episodes.to_dicts():
        key, ds = e["episode_key"], e["dataset"]
        v = vals.get(key)
        if v is None:
            continue
        v = v.sort("frame_index")
        fi = v["frame_index"].to_numpy()
        n = int(fi.max()) + 1 if len(fi) else 0
        val = np.full(n, np.nan)
        val[fi] = v["value"].to_numpy()
        std = None
        if "value_std" in v.columns:
            std = np.full(n, np.nan)
            std[fi] = v["value_std"].to_numpy()
            if not np.isfinite(std).any():
                std = None
        delta = None
        if key in dels:
            dg = dels[key]
            delta = np.full(n, np.nan)
            ok = dg["frame_index"].to_numpy() < n
            delta[dg["frame_index"].to_numpy()[ok]] = dg["delta"].to_numpy()[ok]
        sg = [] if key not in segs else [[s["type"], int(s["start"]), int(s["end"]), _num(s["confidence"], 3)]
                                          for s in segs[key].sort("start").to_dicts()]
        c = cat.get(key, {})
        fps = c.get("source_fps") or e.get("source_fps") or e.get("fps") or 1.0
        a = ann_lookup(ds, e.get("episode_index"))
        gt = gtm = None
        if a is not None:
            gt = gt_curve(a["type"], a["m"], a["n"], int(a["T"]))
            gtm = [a["m"], a["n"]] if a["m"] is not None else None
        keep = kept_mask(delta, e.get("quality"), fr, ds)
        rec = {"k": key, "ds": ds, "ei": e.get("episode_index"), "task": c.get("task"), "n": n, "fps": float(fps),
               "q": _num(e.get("quality")), "fv": _num(e.get("final_value")),
               "nh": sum(s[0] == "hesitation" for s in sg), "nr": sum(s[0] == "retry" for s in sg), "segs": sg,
               "v": _series(val), "sd": _series(std), "d": _series(delta),
               "kept": None if keep is None else runs_of(keep),
               "kf": None if keep is None or not n else round(float(keep.mean()), 4),
               "type": None if a is None else a["type"], "gt": _series(gt), "gtm": gtm,
               "flag": check_flag(None if a is None else a["type"], [s[0] for s in sg]),
               "vid": None, "why": None}
        src, why = linker.add(ds, roots.get(ds), c.get("video_path"))
        if src:
            f0 = float(c.get("from_timestamp") or 0.0)
            t1 = c.get("to_timestamp")
            n_src = c.get("n_source_frames") or n
            t1 = float(t1) if t1 is not None and math.isfinite(float(t1)) else f0 + n_src / float(fps)
            rec["vid"] = {"src": src, "from": round(f0, 6), "to": round(t1, 6)}
        else:
            rec["why"] = why
        out.append(rec)
    return out
