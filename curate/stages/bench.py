"""`curate bench`: Suboptimal-Value-Bench on predicted values and built-in baselines.

Inputs
  values       Parquet with at least dataset, episode_index, frame_index, value (the table
               `curate score` writes); optional.  Without it only the baselines are scored.
  annotations  annotations.parquet (from `curate synth`) or *.annotations.jsonl with
               episode_index, type, m, n, T[, success, task, dataset].
  dataset_root LeRobot v3.0 dataset (or {dataset: root}) for the frame-based baselines.
  segments     optional detections (dataset, episode_index, type, start, end, confidence).

Matching: on (dataset, episode_index) when the annotations and the values both carry a
dataset, else on episode_index alone (an error if that is ambiguous).  Values on a coarser
frame grid are evaluated at the frames both sides have; frames used / annotated is reported.

Aggregation (paper Tables 1-3 layout): per dataset the mean over trajectories with a defined
score, with the undefined count; "Average" is the mean of the per-dataset means.

Paired comparison (with values and baselines): per metric, the model minus each baseline on
the trajectories both score, pooled over datasets, with a bootstrap 95 % interval and the
number of trajectories on which the model is better.

Segment detection: a detection matches an annotated [m, n] of the same type and trajectory
when IoU >= 0.3 (inclusive frame intervals); greedy by confidence, one-to-one.  Precision =
matched detections / detections, recall = matched annotations / annotated segments, mean IoU
over matched pairs.
"""
from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..value import baselines as B
from ..value.labels import gt_curve, load_annotations  # noqa: F401  (load_annotations: re-exported)
from .. import atomic
from ..value.metrics import (LOWER_IS_BETTER, METRIC_LABEL, METRICS, MissingDataError, paired_difference,
                             score_trajectory, summarize)

IOU_MATCH = 0.3
MODEL = "model"


# ----------------------------------------------------------------------------- loading
def load_values(path: str | Path) -> dict[tuple[str | None, int], tuple[np.ndarray, np.ndarray]]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"values not found: {path}")
    names = pq.read_schema(path).names
    for c in ("episode_index", "frame_index", "value"):
        if c not in names:
            raise ValueError(f"{path}: values table lacks column {c!r} (has {names})")
    cols = ["episode_index", "frame_index", "value"] + (["dataset"] if "dataset" in names else [])
    t = pq.read_table(path, columns=cols).to_pydict()
    ds = t.get("dataset") or [None] * len(t["episode_index"])
    groups: dict = defaultdict(lambda: ([], []))
    for d, e, f, v in zip(ds, t["episode_index"], t["frame_index"], t["value"]):
        g = groups[(None if d is None else str(d), int(e))]
        g[0].append(int(f))
        g[1].append(float(v) if v is not None else math.nan)
    return {k: (np.array(f, np.int64), np.array(v, np.float64)) for k, (f, v) in groups.items()}


def match_values(ann: list[dict], ann_has_ds: bool, vals: Mapping) -> dict:
    """Map each annotated (dataset, episode) to its (frames, values); error naming the missing ones."""
    vals_have_ds = all(k[0] is not None for k in vals)
    by_ep: dict = defaultdict(list)
    for k in vals:
        by_ep[k[1]].append(k)
    out, missing, ambiguous = {}, [], []
    for r in ann:
        key = (r["dataset"], r["episode_index"])
        if ann_has_ds and vals_have_ds:
            hit = key if key in vals else None
        else:
            cands = by_ep.get(r["episode_index"], [])
            if len(cands) > 1:
                ambiguous.append((r["episode_index"], sorted(c[0] for c in cands)))
                continue
            hit = cands[0] if cands else None
        if hit is None:
            missing.append(key)
        else:
            out[key] = vals[hit]
    if ambiguous:
        raise ValueError(f"values match annotations on episode_index only (annotations carry no dataset) but "
                         f"several datasets have the same episode: {ambiguous[:5]}; add a dataset column to the "
                         f"annotations")
    if missing:
        raise MissingDataError(f"values have no rows for {len(missing)} annotated trajectories "
                               f"(dataset, episode_index): {missing[:10]}" + (" ..." if len(missing) > 10 else ""))
    return out


def _roots(dataset_root, datasets: Iterable[str]) -> dict:
    if dataset_root is None:
        return {}
    if isinstance(dataset_root, Mapping):
        return {str(k): Path(v) for k, v in dataset_root.items()}
    return {d: Path(dataset_root) for d in datasets}


def baseline_curves(name: str, ann: list[dict], dataset_root=None) -> dict:
    """{(dataset, episode): (frames, values)} for a built-in baseline over all annotated trajectories."""
    if name not in B.BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {B.BASELINES}")
    if name == "linear":
        return {(r["dataset"], r["episode_index"]): (np.arange(r["T"]), B.linear(r["T"])) for r in ann}
    roots = _roots(dataset_root, {r["dataset"] for r in ann})
    out = {}
    by_ds = defaultdict(list)
    for r in ann:
        by_ds[r["dataset"]].append(r)
    for ds, rows in by_ds.items():
        if ds not in roots:
            raise ValueError(f"baseline {name!r} decodes frames: pass dataset_root for dataset {ds!r}")
        from ..lerobot.episode_frames import iter_episode_frames  # why local: PyAV, only for the motion baseline
        want = {r["episode_index"]: r for r in rows}
        got = {}
        for ep, frames in iter_episode_frames(roots[ds], episodes=set(want)):
            T = want[ep]["T"]
            if len(frames) != T:
                raise ValueError(f"{ds} episode {ep}: decoded {len(frames)} frames but annotation T = {T}")
            got[ep] = B.motion_energy(frames)
        miss = sorted(set(want) - set(got))
        if miss:
            raise MissingDataError(f"{roots[ds]}: no video for annotated episodes {miss[:10]}")
        for ep, v in got.items():
            out[(ds, ep)] = (np.arange(len(v)), v)
    return out


# ----------------------------------------------------------------------------- segments
def _iou(a0, a1, b0, b1) -> float:
    inter = max(0, min(a1, b1) - max(a0, b0) + 1)
    union = (a1 - a0 + 1) + (b1 - b0 + 1) - inter
    return inter / union if union > 0 else 0.0


def segment_scores(ann: list[dict], ann_has_ds: bool, seg_path: str | Path) -> dict:
    t = pq.read_table(seg_path).to_pylist() if str(seg_path).endswith(".parquet") else \
        [json.loads(x) for x in Path(seg_path).read_text().splitlines() if x.strip()]
    gts = {(r["dataset"], r["episode_index"], r["type"]): (r["m"], r["n"]) for r in ann
           if r["type"] in ("hesitation", "retry") and r["m"] is not None}
    dets = []
    for d in t:
        ds = str(d["dataset"]) if (ann_has_ds and d.get("dataset") is not None) else None
        dets.append((float(d.get("confidence", 1.0) or 0.0), ds, int(d["episode_index"]), d["type"],
                     int(d["start"]), int(d["end"])))
    if not ann_has_ds:  # match on episode only
        ds_of = {r["episode_index"]: r["dataset"] for r in ann}
        dets = [(c, ds_of.get(e, "?"), e, ty, s, en) for c, _, e, ty, s, en in dets]
    dets.sort(key=lambda x: -x[0])
    used = set()
    per = {ty: {"tp": 0, "det": 0, "gt": sum(1 for k in gts if k[2] == ty), "ious": []} for ty in ("hesitation", "retry")}
    for c, ds, e, ty, s, en in dets:
        if ty in per:
            per[ty]["det"] += 1
        k = (ds, e, ty)
        if k in gts and k not in used:
            iou = _iou(s, en, *gts[k])
            if iou >= IOU_MATCH:
                used.add(k)
                per[ty]["tp"] += 1
                per[ty]["ious"].append(iou)
    def fin(d):
        return {"precision": d["tp"] / d["det"] if d["det"] else None,
                "recall": d["tp"] / d["gt"] if d["gt"] else None,
                "mean_iou": float(np.mean(d["ious"])) if d["ious"] else None,
                "detections": d["det"], "annotated": d["gt"], "matched": d["tp"]}
    allp = {"tp": sum(p["tp"] for p in per.values()), "det": len(dets), "gt": len(gts),
            "ious": [i for p in per.values() for i in p["ious"]]}
    return {"iou_threshold": IOU_MATCH, "overall": fin(allp), **{ty: fin(p) for ty, p in per.items()}}


# ----------------------------------------------------------------------------- report
def _fmt(s: dict | None, digits=3) -> str:
    if s is None or s.get("mean") is None:
        txt = "undef"
    else:
        txt = f"{s['mean']:.{digits}f}"
    if s and s.get("undefined"):
        txt += f" ({s['undefined']} undef)"
    return txt


def render_tables(report: dict) -> str:
    methods, datasets = report["methods"], report["datasets"]
    lines = []
    for met in METRICS:
        tab = report["tables"][met]
        lines.append(f"### {METRIC_LABEL[met]}\n")
        lines.append(f"| {report.get('group_by', 'dataset')} | " + " | ".join(methods) + " |")
        lines.append("|---" * (len(methods) + 1) + "|")
        for d in datasets + ["Average"]:
            cells = [_fmt(tab[mth].get(d)) for mth in methods]
            name = f"**{d}**" if d == "Average" else d
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if report.get("paired"):
        lines.append(f"### {MODEL} − baseline (paired over trajectories, bootstrap 95 % CI)\n")
        lines.append("| metric | baseline | difference | 95 % CI | model better |")
        lines.append("|---|---|---|---|---|")
        for met, per in report["paired"].items():
            for b, x in per.items():
                if x["mean"] is not None:
                    lines.append(f"| {METRIC_LABEL[met]} | {b} | {x['mean']:+.3f} | [{x['lo']:+.3f}, {x['hi']:+.3f}] | "
                                 f"{x['wins']}/{x['n']} |")
        lines.append("")
    fr = report["frames"]
    lines.append("Frames used / annotated: " + ", ".join(
        f"{m}: {fr[m]['used']}/{fr[m]['annotated']}" for m in methods))
    if report.get("segments"):
        s = report["segments"]
        lines.append("")
        lines.append(f"### Segment detection (IoU >= {s['iou_threshold']})\n")
        lines.append("| type | precision | recall | mean IoU | detections | annotated |")
        lines.append("|---|---|---|---|---|---|")
        for ty in ("hesitation", "retry", "overall"):
            x = s[ty]
            f = lambda v: "n/a" if v is None else f"{v:.3f}"
            lines.append(f"| {ty} | {f(x['precision'])} | {f(x['recall'])} | {f(x['mean_iou'])} | "
                         f"{x['detections']} | {x['annotated']} |")
    return "\n".join(lines) + "\n"


def _plots(out: Path, ann: list[dict], curves: dict, methods: list[str], per_type: int) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    paths = []
    colors = {"linear": "tab:orange", "motion": "tab:green", MODEL: "tab:blue"}
    for ty in ("expert", "hesitation", "retry"):
        rows = [r for r in ann if r["type"] == ty][:per_type]
        if not rows:
            continue
        fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.2), squeeze=False)
        for ax, r in zip(axes[0], rows):
            T = r["T"]
            gt = gt_curve(ty, r["m"], r["n"], T)
            if r["m"] is not None:
                ax.axvspan(r["m"], r["n"], color="tab:red" if ty == "retry" else "gold", alpha=0.2,
                           label=f"[m, n] = [{r['m']}, {r['n']}]")
            ax.plot(np.arange(T), gt, "k-", lw=2.2, label="ground truth")
            for mth in methods:
                f, v = curves[mth][(r["dataset"], r["episode_index"])]
                ax.plot(f, v, "--" if mth == "linear" else "-", marker="." if len(f) < 40 else None, lw=1.3,
                        color=colors.get(mth), label=mth)
            ax.set_title(f"{r['dataset']} ep {r['episode_index']} ({ty}, T={T})", fontsize=9)
            ax.set_xlabel("frame")
            ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("value")
        axes[0][0].legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        p = out / "plots" / f"{ty}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(str(p))
    return paths


def _paired(per_rows: list[dict], baselines: list[str]) -> dict:
    """{metric: {baseline: paired_difference(model, baseline)}} over the scored trajectories."""
    val = {(x["method"], x["dataset"], x["episode_index"]): math.nan if x["value"] is None else x["value"]
           for x in per_rows}
    out: dict = {}
    for met in METRICS:
        keys = [(x["dataset"], x["episode_index"]) for x in per_rows if x["method"] == MODEL and x["metric"] == met]
        if keys:
            a = [val[(MODEL, *k)] for k in keys]
            out[met] = {b: paired_difference(a, [val[(b, *k)] for k in keys], met in LOWER_IS_BETTER)
                        for b in baselines}
    return out


def run_bench(values: str | Path | None, annotations: str | Path, out: str | Path | None = None,
              baselines: Iterable[str] = ("linear",), dataset_root=None, segments: str | Path | None = None,
              plots: bool = True, plots_per_type: int = 3, verbose: bool = True,
              group_by: str = "dataset") -> dict:
    """Score predicted values (if given) and baselines on Suboptimal-Value-Bench; returns the report dict
    and, when ``out`` is set, writes metrics.json, metrics.md, per_trajectory.parquet and plots/*.png.
    ``group_by`` names the annotation column that makes the table rows (default the dataset; e.g.
    ``family`` for the synthetic task families)."""
    ann, ann_has_ds = load_annotations(annotations)
    for r in ann:
        if group_by not in r or r[group_by] is None:
            raise ValueError(f"annotations have no {group_by!r} for episode {r['episode_index']}")
        r["_group"] = str(r[group_by])
    baselines = [b for b in (baselines or ()) if b]
    if values is None and not baselines:
        raise ValueError("nothing to score: give values and/or at least one baseline")
    curves: dict[str, dict] = {}
    methods: list[str] = []
    scored = [r for r in ann if r["type"] in ("expert", "hesitation", "retry")]
    if values is not None:
        curves[MODEL] = match_values(scored, ann_has_ds, load_values(values))
        methods.append(MODEL)
    for b in baselines:
        curves[b] = baseline_curves(b, scored, dataset_root)
        methods.append(b)
    datasets = sorted({r["_group"] for r in ann})
    per_rows = []
    for mth in methods:
        for r in scored:
            f, v = curves[mth][(r["dataset"], r["episode_index"])]
            what = f"{mth}: {r['dataset']} episode {r['episode_index']} ({r['type']})"
            s = score_trajectory(r["type"], r["m"], r["n"], r["T"], v, frames=f, what=what)
            per_rows.append({"method": mth, "dataset": r["dataset"], "group": r["_group"],
                             "episode_index": r["episode_index"],
                             "type": r["type"], "m": r["m"], "n": r["n"], "T": r["T"], "metric": s["metric"],
                             "value": None if math.isnan(s["value"]) else s["value"],
                             "frames_used": s["frames_used"], "frames_annotated": s["frames_annotated"]})
    tables: dict = {}
    for met in METRICS:
        tables[met] = {}
        for mth in methods:
            cell = {}
            for d in datasets:
                vals = [math.nan if x["value"] is None else x["value"] for x in per_rows
                        if x["method"] == mth and x["group"] == d and x["metric"] == met]
                if vals:
                    cell[d] = summarize(vals)
            means = [c["mean"] for c in cell.values() if c["mean"] is not None]
            cell["Average"] = {"mean": float(np.mean(means)) if means else None, "n": sum(c["n"] for c in cell.values()),
                               "undefined": sum(c["undefined"] for c in cell.values())}
            tables[met][mth] = cell
    frames = {m: {"used": sum(x["frames_used"] for x in per_rows if x["method"] == m),
                  "annotated": sum(x["frames_annotated"] for x in per_rows if x["method"] == m)} for m in methods}
    report: dict[str, Any] = {
        "methods": methods, "datasets": datasets, "group_by": group_by, "tables": tables, "frames": frames,
        "trajectories": {ty: sum(1 for r in ann if r["type"] == ty) for ty in sorted({r["type"] for r in ann})},
        "aggregation": "per dataset: mean over trajectories with a defined score; Average: mean of dataset means",
    }
    if MODEL in methods and len(methods) > 1:
        report["paired"] = _paired(per_rows, methods[1:])
    if segments is not None:
        report["segments"] = segment_scores(ann, ann_has_ds, segments)
    text = render_tables(report)
    report["table_md"] = text
    if verbose:
        print(text)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(out / "metrics.json",
                           json.dumps({k: v for k, v in report.items() if k != "table_md"}, indent=2).encode())
        atomic.write_bytes(out / "metrics.md", ("# Suboptimal-Value-Bench\n\n" + text).encode())
        pt = pa.Table.from_pylist(per_rows, schema=pa.schema([
            ("method", pa.string()), ("dataset", pa.string()), ("group", pa.string()), ("episode_index", pa.int64()),
            ("type", pa.string()),
            ("m", pa.int64()), ("n", pa.int64()), ("T", pa.int64()), ("metric", pa.string()), ("value", pa.float64()),
            ("frames_used", pa.int64()), ("frames_annotated", pa.int64())]))
        atomic.write_parquet(out / "per_trajectory.parquet", pt)
        report["plots"] = _plots(out, scored, curves, methods, plots_per_type) if plots else []
    return report
