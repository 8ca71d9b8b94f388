"""``curate report``: one self-contained HTML page per run (no network: plots inlined).

Per dataset: the benchmark metrics table (WVM vs baselines), a histogram of episode
quality scores, value curves against ground truth for sample expert / hesitation / retry
episodes with detected segments shaded, frame thumbnails at the start and end of
detected segments, and the filter summary.
"""
from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

TYPE_COLOURS = {"hesitation": "#f0a030", "retry": "#d03030"}


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img_tag(src: str, alt: str, cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="{src}">'


def _thumb(img: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "/"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def metrics_table(metrics: dict) -> str:
    """HTML table of bench's metrics.json: one row per (dataset, method), one column per metric."""
    from ..value.metrics import METRIC_LABEL, METRICS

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


def _curve_plot(frame_index, values, gt, segments, title: str, std=None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 2.8))
    for s in segments:
        ax.axvspan(s["start"], s["end"], color=TYPE_COLOURS.get(s["type"], "#999"), alpha=0.25,
                   label=f"detected {s['type']}")
    if gt is not None:
        ax.plot(np.arange(len(gt)), gt, "k--", lw=1.2, label="ground truth")
    ax.plot(frame_index, values, color="#2060d0", lw=1.6, label="WVM value")
    if std is not None and np.isfinite(std).any():
        ax.fill_between(frame_index, values - std, values + std, color="#2060d0", alpha=0.15)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("source frame")
    ax.set_ylabel("value")
    ax.set_title(title, fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper left")
    return _png(fig)


def _read(path: Path):
    import polars as pl

    return pl.read_parquet(path) if path.exists() else None


def build_report(quality_dir: str | Path, out: str | Path, *, metrics: dict | None = None,
                 annotations: str | Path | None = None, filter_report: dict | None = None,
                 ingest_dir: str | Path | None = None, samples_per_type: int = 2) -> Path:
    """Write the HTML report; returns its path."""
    import polars as pl

    from ..value.labels import gt_curve

    qd = Path(quality_dir)
    values = _read(qd / "values.parquet")
    episodes = _read(qd / "episodes.parquet")
    segments = _read(qd / "segments.parquet")
    if values is None or episodes is None:
        raise FileNotFoundError(f"{qd}: values.parquet and episodes.parquet are required (run curate score)")
    ann = None
    if annotations:
        from .bench import load_annotations

        ann, has_ds = load_annotations(annotations)
        if not has_ds:  # a single-dataset file: match on episode_index alone
            ann = [dict(a, dataset=None) for a in ann]
    catalog = None
    if ingest_dir and (Path(ingest_dir) / "episodes.parquet").exists():
        catalog = pl.read_parquet(Path(ingest_dir) / "episodes.parquet")

    parts = [f"<h1>curate report</h1><p class='src'>{html.escape(str(qd))}</p>"]
    if metrics:
        parts.append("<h2>Suboptimal-Value-Bench</h2>" + metrics_table(metrics))
        if metrics.get("note"):
            parts.append(f"<p class='note'>{html.escape(str(metrics['note']))}</p>")
    for ds in sorted(episodes["dataset"].unique().to_list()):
        e = episodes.filter(pl.col("dataset") == ds)
        parts.append(f"<section class='dataset'><h2>{html.escape(ds)}</h2>")
        parts.append(f"<p>{e.height} episodes, mean quality {e['quality'].mean():.3f}, "
                     f"{int(e['n_regressions'].sum())} regressions detected.</p>")
        parts.append(_img_tag(_quality_hist(e["quality"].to_numpy(), f"{ds}: episode quality"),
                              f"{ds} quality histogram"))
        chosen = _sample_episodes(e, ann, ds, samples_per_type)
        parts.append("<div class='curves'>")
        for typ, row in chosen:
            v = values.filter((pl.col("dataset") == ds) & (pl.col("episode_key") == row["episode_key"])).sort("frame_index")
            segs = [] if segments is None else segments.filter(
                (pl.col("dataset") == ds) & (pl.col("episode_key") == row["episode_key"])).to_dicts()
            gt = None
            if typ != "unlabelled":
                a = _annotation(ann, ds, row["episode_index"])
                if a is not None:
                    gt = gt_curve(a["type"], a["m"], a["n"], int(a["T"]))
            std = v["value_std"].to_numpy() if "value_std" in v.columns else None
            title = f"{typ} · episode {row['episode_index']} · quality {row['quality']:.2f}"
            parts.append("<figure class='curve'>" + _img_tag(
                _curve_plot(v["frame_index"].to_numpy(), v["value"].to_numpy(), gt, segs, title, std),
                f"value curve {typ} episode {row['episode_index']}"))
            if catalog is not None and segs and ingest_dir:
                parts.append(_thumbs(Path(ingest_dir), catalog, row["episode_key"], segs))
            parts.append("</figure>")
        parts.append("</div>")
        if filter_report and ds in filter_report.get("datasets", {}):
            fr = filter_report["datasets"][ds]
            parts.append("<h3>Filter</h3><table class='filter'>" + "".join(
                f"<tr><th>{html.escape(str(k))}</th><td>{_fmt(v)}</td></tr>" for k, v in fr.items()
                if not isinstance(v, (dict, list))) + "</table>")
        parts.append("</section>")
    if filter_report:
        top = {k: v for k, v in filter_report.items() if not isinstance(v, (dict, list))}
        parts.append("<h2>Filter summary</h2><table class='filter'>" + "".join(
            f"<tr><th>{html.escape(str(k))}</th><td>{_fmt(v)}</td></tr>" for k, v in top.items()) + "</table>")
    page = _PAGE.format(body="\n".join(parts))
    out = Path(out)
    from .. import atomic

    atomic.write_bytes(out, page.encode())
    return out


def _annotation(ann: list[dict] | None, ds: str, episode_index: int) -> dict | None:
    for a in ann or []:
        if int(a["episode_index"]) == int(episode_index) and a.get("dataset") in (None, ds):
            return a
    return None


def _sample_episodes(e, ann, ds: str, k: int) -> list[tuple[str, dict]]:
    """Up to k episodes of each annotated type (expert, hesitation, retry); else best/worst."""
    rows = e.sort("episode_index").to_dicts()
    if not ann:
        by_q = sorted(rows, key=lambda r: r["quality"])
        return [("unlabelled", r) for r in by_q[:k] + by_q[-k:]]
    out = []
    for typ in ("expert", "hesitation", "retry"):
        cand = [r for r in rows if (_annotation(ann, ds, r["episode_index"]) or {}).get("type") == typ]
        out += [(typ, r) for r in cand[:k]]
    return out


def _thumbs(ingest_dir: Path, catalog, episode_key: str, segs: list[dict]) -> str:
    """Frames at the start and end of each detected segment (nearest stored frame)."""
    import polars as pl

    from ..framestore import read_episode

    row = catalog.filter(pl.col("episode_key") == episode_key)
    if row.height == 0 or row["frames_shard"][0] is None:
        return ""
    meta, frames = read_episode(ingest_dir / "frames", row["frames_shard"][0], episode_key)
    src = np.asarray(meta["source_index"])
    cells = []
    for s in segs[:3]:
        for which in ("start", "end"):
            i = int(np.abs(src - s[which]).argmin())
            cells.append(f"<div class='thumb'>{_img_tag(_thumb(frames[i]), f'{s[which]}', 'thumb')}"
                         f"<span>{s['type']} {which} (frame {s[which]})</span></div>")
    return "<div class='thumbs'>" + "".join(cells) + "</div>"


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>curate report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 24px; color: #222; background: #fff; }}
h1 {{ margin-bottom: 0; }} .src {{ color: #777; margin-top: 4px; }}
table {{ border-collapse: collapse; margin: 8px 0 16px; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; font-size: 13px; text-align: right; }}
th {{ background: #f3f3f3; }}
.curves {{ display: flex; flex-wrap: wrap; gap: 12px; }}
figure.curve {{ margin: 0; border: 1px solid #eee; padding: 6px; }}
img.plot {{ max-width: 440px; display: block; }}
.thumbs {{ display: flex; flex-wrap: wrap; gap: 4px; max-width: 440px; }}
.thumb {{ font-size: 10px; text-align: center; }} img.thumb {{ width: 64px; height: 64px; display: block; }}
.note {{ color: #555; font-size: 13px; }}
</style></head><body>
{body}
</body></html>
"""
