"""``curate report``: one self-contained report folder per run (no network at view time).

``OUT/index.html`` holds everything but the videos (CSS, script, plots and data inlined):
the benchmark metrics table (WVM vs baselines), per dataset a histogram of episode quality
and the filter summary, then a sortable table of EVERY scored episode (quality, final
value, detected segments, kept fraction of the filter run, annotated type and whether the
detection agrees) beside a viewer: the episode's source video, played from the existing
mp4 over the episode's range (``#t=from,to`` media fragment, no re-encoding), kept in sync
with its value curve (a cursor follows ``currentTime``; a click on the curve seeks), with
Δ against κ, kept / dropped frames, detected segments and the ground truth.

``OUT/media/<dataset>/<path in the source>`` are the source video files the page plays:
hard links where the filesystem allows, else copies (:mod:`.report_media`), each resolved
inside its dataset root first, so the folder still works when copied elsewhere.
``OUT/report.json`` records what went in (counts, media links/copies, refusals).
"""
from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from .. import atomic
from ..stage import StageError
from ..value.labels import load_annotations
from ..value.metrics import METRIC_LABEL, METRICS
from .filter import find_catalog
from .report_data import episode_records, source_roots
from .report_media import MediaLinker

TYPE_COLOURS = {"hesitation": "#f0a030", "retry": "#d03030"}


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img_tag(src: str, alt: str, cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="{src}">'


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "/"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def metrics_table(metrics: dict) -> str:
    """HTML table of bench's metrics.json: one row per (dataset, method), one column per metric."""
    tables = metrics.get("tables") or {}
    if not tables:
        return "<p>No benchmark metrics.</p>"
    groups = list(metrics.get("datasets", [])) + ["Average"]
    head = "<th>dataset</th><th>method</th>" + "".join(
        f"<th>{html.escape(METRIC_LABEL.get(m, m))}</th>" for m in METRICS)
    body = []
    for d in groups:
        for mth in metrics.get("methods", []):
            cells = []
            for met in METRICS:
                c = tables.get(met, {}).get(mth, {}).get(d)
                txt = "–" if c is None else _fmt(c.get("mean"))
                if c and c.get("undefined"):
                    txt += f" <small>({c['undefined']} undef.)</small>"
                cells.append(f"<td>{txt}</td>")
            label = "WVM" if mth == "model" else mth
            body.append(f"<tr><td>{html.escape(d)}</td><td>{html.escape(label)}</td>{''.join(cells)}</tr>")
    return f'<table class="metrics"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _quality_hist(q: np.ndarray, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 2.8))
    ax.hist(q, bins=20, range=(0, 1), color="#4070c0")
    ax.set_xlabel("episode quality score")
    ax.set_ylabel("episodes")
    ax.set_title(title)
    return _png(fig)


def _read(path: Path):
    import polars as pl

    return pl.read_parquet(path) if path.exists() else None


def _find_catalog(qd: Path, ingest_dir: Path | None):
    """The catalog (ingest/episodes.parquet): ``ingest_dir``, else where the quality tables' manifest says."""
    import polars as pl

    if ingest_dir and (Path(ingest_dir) / "episodes.parquet").is_file():
        return pl.read_parquet(Path(ingest_dir) / "episodes.parquet"), Path(ingest_dir)
    try:
        p = find_catalog(qd)
    except StageError:
        return None, None
    return pl.read_parquet(p), p.parent


def find_filter_report(quality_dir: Path) -> Path | None:
    """A ``filter_report.json`` one folder beside ``quality_dir`` whose run read these quality tables."""
    qd = Path(quality_dir).resolve()
    for p in sorted(qd.parent.glob("*/filter_report.json")):
        try:
            q = json.loads(p.read_text()).get("inputs", {}).get("quality")
        except (OSError, ValueError):
            continue
        if q and Path(q).resolve() == qd:
            return p
    return None


def _annotation_lookup(annotations):
    if not annotations:
        return lambda ds, ei: None

    rows, has_ds = load_annotations(annotations)
    by = {(r["dataset"] if has_ds else None, int(r["episode_index"])): r for r in rows}

    def look(ds, ei):
        if ei is None:
            return None
        return by.get((ds, int(ei))) or by.get((None, int(ei)))
    return look


def _kv_table(d: dict, per_row: int = 3, skip: tuple[str, ...] = ()) -> str:
    """Scalars of ``d`` as a compact table, ``per_row`` key/value pairs a row."""
    items = [(k, v) for k, v in d.items() if not isinstance(v, (dict, list)) and k not in skip]
    rows = []
    for i in range(0, len(items), per_row):
        rows.append("<tr>" + "".join(f"<th>{html.escape(str(k))}</th><td>{_fmt(v)}</td>"
                                     for k, v in items[i:i + per_row]) + "</tr>")
    return "<table class='filter'>" + "".join(rows) + "</table>"


def _filter_section(fr: dict, ds: str, recs: list[dict]) -> str:
    d = fr["datasets"][ds]
    out = "<div><h4>Filter output</h4>" + _kv_table(d, skip=("source_root", "output")) + "</div>"
    # the viewer's kept frames are recomputed from the rule; say so where they disagree with what was written
    kept = sum(r["kf"] * r["n"] for r in recs if r["ds"] == ds and r["kf"] is not None)
    if fr.get("mode") == "cut" and d.get("frames_out") is not None and any(r["kf"] is not None for r in recs):
        if round(kept) != int(d["frames_out"]):
            out += (f"<p class='warn'>kept frames shown: {round(kept)}; the filter output holds "
                    f"{int(d['frames_out'])} (the rule recomputed here differs from the filter run)</p>")
    return out


def build_report(quality_dir: str | Path, out: str | Path, *, metrics: dict | None = None,
                 annotations: str | Path | None = None, filter_report: dict | None = None,
                 ingest_dir: str | Path | None = None, sources: dict[str, str] | None = None,
                 videos: str = "link", rrd: bool = True) -> Path:
    """Write the report folder ``out``; returns the path of its ``index.html``.

    ``sources``: dataset name -> source root (default: the ingest manifest's, else the filter
    report's); ``videos``: ``link`` (hard link, else copy), ``copy`` or ``none``; ``rrd``: also
    ``episodes.rrd`` where rerun-sdk is installed."""
    import polars as pl

    qd = Path(quality_dir)
    values = _read(qd / "values.parquet")
    episodes = _read(qd / "episodes.parquet")
    if values is None or episodes is None:
        raise FileNotFoundError(f"{qd}: values.parquet and episodes.parquet are required (run curate score)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "report.json").is_file())):
        raise FileExistsError(f"{out}: exists and is not a curate report folder; not replacing it")
    catalog, cat_dir = _find_catalog(qd, Path(ingest_dir) if ingest_dir else None)
    look = _annotation_lookup(annotations)
    roots = source_roots(cat_dir, filter_report, sources)
    fr = None if not filter_report else {k: filter_report.get(k) for k in
                                         ("rule", "mode", "kappa", "kappa_episodes", "min_run", "extend", "top")}
    with atomic.atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        linker = MediaLinker(tmp, videos)
        recs = episode_records(values, episodes, _read(qd / "segments.parquet"), _read(qd / "chunks.parquet"),
                               catalog, look, fr, linker, roots)
        parts = [f"<h1>curate report</h1><p class='src'>{html.escape(str(qd.resolve()))}</p>"]
        if metrics:
            parts.append("<h2>Suboptimal-Value-Bench</h2>" + metrics_table(metrics))
            if metrics.get("note"):
                parts.append(f"<p class='note'>{html.escape(str(metrics['note']))}</p>")
        parts.append("<h2>Datasets</h2><div class='datasets'>")
        for ds in sorted(episodes["dataset"].unique().to_list()):
            e = episodes.filter(pl.col("dataset") == ds)
            mine = [r for r in recs if r["ds"] == ds]
            flags = [r["flag"] for r in mine if r["flag"] not in (None, "ok")]
            parts.append(f"<div class='dataset'><h3>{html.escape(ds)}</h3>")
            parts.append(f"<p>{e.height} episodes, mean quality {e['quality'].mean():.3f}, "
                         f"{sum(r['nh'] for r in mine)} hesitations and {sum(r['nr'] for r in mine)} retries "
                         f"detected" + (f"; <b>{len(flags)}</b> disagree with the annotations" if any(
                             r["type"] for r in mine) else "") + ".</p>")
            parts.append("<div class='row'>" + _img_tag(_quality_hist(e["quality"].to_numpy(),
                                                                     f"{ds}: episode quality"), f"{ds} quality histogram"))
            if filter_report and ds in (filter_report.get("datasets") or {}):
                parts.append(_filter_section(filter_report, ds, recs))
            parts.append("</div></div>")
        parts.append("</div>")
        if filter_report:
            parts.append("<h3>Filter run</h3>" + _kv_table(filter_report, per_row=5))
        media = linker.summary()
        n_vid = sum(r["vid"] is not None for r in recs)
        note = (f"{len(recs)} episodes; {n_vid} with video "
                f"({media['files_linked']} file(s) hard-linked, {media['files_copied']} copied into media/)")
        parts.append(_EPISODES.format(note=html.escape(note)) + "".join(
            f"<p class='warn'>{html.escape(r)}</p>" for r in media["refused"][:5]))
        data = {"episodes": recs, "colours": TYPE_COLOURS, "filter": fr}
        # "<" escaped as JSON's \u003c: no "</script>" or "<!--" can end the data block early
        blob = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
        page = _PAGE.format(css=_asset("report.css"), body="\n".join(parts), data=blob, js=_asset("report.js"))
        (tmp / "index.html").write_text(page, encoding="utf-8")
        atomic.write_json(tmp / "report.json", {
            "quality": str(qd.resolve()), "episodes": len(recs), "episodes_with_video": n_vid, "media": media,
            "annotations": None if not annotations else str(annotations), "filter": fr,
            "rrd": _maybe_rrd(tmp, recs) if rrd else {"written": False, "why": "not asked for"}})
    return out / "index.html"


def _asset(name: str) -> str:
    return (Path(__file__).resolve().parent.parent / "assets" / "report" / name).read_text(encoding="utf-8")


def _maybe_rrd(folder: Path, recs: list[dict]) -> dict:
    """``episodes.rrd`` for Rerun users, only where rerun-sdk is installed (never required)."""
    try:
        from .report_rrd import write_rrd  # why local: it imports rerun-sdk, optional and never required
    except ImportError:
        return {"written": False, "why": "rerun-sdk not installed"}
    return {"written": True, "file": "episodes.rrd", **write_rrd(folder / "episodes.rrd", folder, recs)}


_EPISODES = """<h2>Episodes</h2><p class='note'>{note}. Click a row to view the episode, a column
header to sort; in the viewer, click or drag on the curve to seek, ←/→ step a frame, ↑/↓ the
previous / next episode, space plays.</p>
<div class='episodes'>
<div id='tablewrap'><table id='eptable'><thead id='ep-head'></thead><tbody id='ep-body'></tbody></table></div>
<div id='viewer' tabindex='0'>
 <div class='vtop'>
  <div class='vwrap'><video id='vid' muted playsinline preload='auto' controls></video><div id='vmsg'></div></div>
  <div class='vmeta'><div id='vtitle'></div><div id='vflag'></div><div id='vtask'></div>
   <div id='readout'></div>
   <button id='prev' type='button'>◀ previous</button> <button id='next' type='button'>next ▶</button>
   <label><input id='loop' type='checkbox'> loop</label>
   <div class='legend'><span><i class='l-value'></i>WVM value (± std)</span><span><i class='l-gt'></i>ground truth</span>
    <span><i style='background:#f0a030'></i>hesitation</span><span><i style='background:#d03030'></i>retry</span>
    <span><i style='background:#3a9a4a'></i>kept / Δ ≥ κ</span><span><i style='background:#c8c8c8'></i><span id='l-drop'>dropped</span></span></div>
  </div>
 </div>
 <svg id='curve' xmlns='http://www.w3.org/2000/svg' role='img' aria-label='value curve'></svg>
</div>
</div>"""

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="generator" content="curate report">
<title>curate report</title>
<style>
{css}</style></head><body>
{body}
<script type="application/json" id="report-data">{data}</script>
<script>
{js}</script>
</body></html>
"""
