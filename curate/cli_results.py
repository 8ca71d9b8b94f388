"""The ``curate`` commands that use scored values: ``filter`` (curated LeRobot datasets), ``bench``
(Suboptimal-Value-Bench metrics), ``report`` (the report folder) and ``demo`` (the whole path on the
embedded data). They register on ``curate.cli.main``.
"""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import click

from . import recipe as rcp
from .cli import Globals, PathOrURI, command, run_options, schema_option, set_option, start_ray
from .stage import EXIT_PARTIAL, EXIT_USAGE, StageError
from .storage import is_remote, local_copy, publishing, read_json, subfolders
from .storage import isfile as storage_isfile
from .bucket import filter_anywhere



@command("filter")
@click.argument("quality_dir", type=PathOrURI(exists=True, file_okay=False))
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder (default: QUALITY_DIR/../filtered): one LeRobot v3.0 dataset per source "
                   "dataset + filter_report.json.")
@schema_option("--top", key="filter.top", type=click.FloatRange(0, 1, min_open=True),
               help="Keep chunks whose advantage is in the top fraction over all datasets; "
                    "with --episodes: the top fraction of episodes by quality.")
@click.option("--binary", is_flag=True, help="Keep chunks with advantage >= 0 (kappa = 0).")
@click.option("--awr", is_flag=True, help="AWR weights w = min(exp(tau*delta), clip) (implies --mode weights).")
@schema_option("--tau", key="filter.tau", type=float, help="AWR temperature (paper: 10 RoboSuite, 2 AgileX).")
@schema_option("--clip", key="filter.clip", type=click.FloatRange(0, min_open=True), help="AWR weight ceiling.")
@click.option("--episodes", "episodes_rule", is_flag=True, help="Keep or drop whole episodes by their quality score.")
@schema_option("--min-quality", key="filter.min_quality", type=float,
               help="With --episodes: keep episodes with quality >= this (instead of a top fraction).")
@schema_option("--mode", key="filter.mode", type=click.Choice(["cut", "weights"]),
               help="cut: kept runs become episodes (default; weights for --awr); weights: the whole source, "
                    "files linked, with weight/progress sidecars.")
@schema_option("--min-run", key="filter.min_run", type=click.IntRange(1),
               help="Drop kept runs shorter than this (frames; default: the dataset's action chunk H, recipe / "
                    "catalog action_chunk), so every kept episode gives a chunked policy full action chunks.")
@schema_option("--merge-gap", key="filter.merge_gap", type=click.IntRange(0),
               help="Bridge gaps of fewer than this many dropped frames between kept runs of one episode "
                    "(bridged frames: weight 0 in the sidecars; 0: off).")
@schema_option("--extend", key="filter.extend", type=click.IntRange(0),
               help="Append this many following source frames to each kept run (weight 0 in sample_weights and, "
                    "for RA-BC, in sarm_progress; trained at full weight without RA-BC, and the filter says so; "
                    "e.g. H-1 so the last kept chunks keep their actions).")
@click.option("--dataset", "datasets", multiple=True, metavar="NAME", help="Only these datasets (repeatable).")
@click.option("--catalog", type=PathOrURI(exists=True), default=None,
              help="The ingest catalog (folder or episodes.parquet); default: QUALITY_DIR/_manifest.json "
                   "inputs.catalog / inputs.ingest (what curate score records), else "
                   "QUALITY_DIR/../ingest/episodes.parquet.")
@click.option("--source", "source_roots", multiple=True, metavar="NAME=PATH",
              help="Source root of a dataset (overrides the ingest manifest / recipe).")
@click.option("--recipe", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Recipe: its 'filter' section gives defaults, its 'sources' the roots.")
@click.option("--copy", "copy_files", is_flag=True, help="Copy video/data files instead of hard-linking them.")
@click.option("--merge", "merge_name", default=None, metavar="NAME",
              help="Write ONE dataset DIR/NAME from all datasets (same fps, features and video keys).")
@click.option("--allow-missing", is_flag=True,
              help="Tolerate catalog episodes without quality rows (they are left out of cut output).")
@click.option("--compact", is_flag=True,
              help="Cut mode: write the kept runs into new video files by packet copy (no re-encode; keyframe "
                   "slack reported) so the output holds only what it keeps, instead of linking whole source files.")
@click.option("--repo-id", "repo_ids", multiple=True, metavar="[DATASET=]ORG/NAME",
              help="Also place the output dataset under $HF_LEROBOT_HOME/ORG/NAME (data/videos hard-linked), so "
                   "lerobot opens it by repo id (lerobot-train --dataset.repo_id=ORG/NAME) without a root.")
def filter_cmd(g: Globals, quality_dir, out, top, binary, awr, tau, clip, episodes_rule, min_quality, mode, min_run,
               merge_gap, extend, datasets, catalog, source_roots, recipe, copy_files, merge_name, allow_missing,
               compact, repo_ids):
    """Filter / weight the scored datasets into LeRobot v3.0 datasets without re-encoding (QUALITY_DIR:
    the quality/ folder `curate score` wrote; what is dropped and why: OUT/dropped.parquet).

    Options not given take the --recipe's `filter:` value, else the recipe schema's default (shown).

    \b
    Example: curate filter out/quality --top 0.5 --out out/filtered
    """
    # why local: loads numpy/pyarrow; imported when run (`curate --help` light; tests swap run_filter)
    from .stages.filter import FilterConfig, run_filter

    rules = [n for n, on in (("binary", binary), ("awr", awr), ("episodes", episodes_rule)) if on]
    if len(rules) > 1:
        raise StageError(f"choose one of --binary, --awr, --episodes (got {', '.join('--' + r for r in rules)})")
    r = None
    fsec: dict = {}
    if recipe:
        r = rcp.load(recipe)
        fsec = dict(r.get("filter") or {})
    srcs = {}
    for s in source_roots:
        if "=" not in s:
            raise StageError(f"--source {s!r}: expected NAME=PATH")
        k, v = s.split("=", 1)
        if v.startswith("lerobot:"):
            # why local: hub loads numpy/pyarrow; only for a lerobot:ORG/NAME source
            from .lerobot import hub

            v = hub.resolve(v)
        srcs[k] = v

    # the options given, over the recipe's filter section, over the schema defaults (FilterConfig)
    given = {"rule": rules[0] if rules else None, "top": top, "tau": tau, "clip": clip, "min_quality": min_quality,
             "mode": mode, "min_run": min_run, "merge_gap": merge_gap, "extend": extend, "merge": merge_name or None,
             "hardlink": False if copy_files else None, "allow_missing": True if allow_missing else None,
             "compact": True if compact else None}
    cfg = FilterConfig.from_section({**fsec, **{k: v for k, v in given.items() if v is not None}},
                                    datasets=tuple(datasets))

    out = out or (str(quality_dir).rstrip("/").rsplit("/", 1)[0] + "/filtered" if is_remote(quality_dir)
                  else str(Path(quality_dir).resolve().parent / "filtered"))
    rep = filter_anywhere(run_filter, quality_dir, out, cfg, catalog=catalog, sources=srcs, recipe=r,
                          overwrite=g.overwrite, echo=lambda s: click.echo(s, err=True))
    k = rep.get("kappa")
    head = f"filter: {rep['rule']} ({rep['mode']})"
    if k is not None:
        head += f", kappa={k:.6g}"
    if rep.get("kept_fraction") is not None:
        head += f", kept {rep['chunks_kept']:,}/{rep['chunks_finite']:,} chunks ({rep['kept_fraction']:.1%})"
    tot = rep["totals"]
    click.echo(f"{head}; {tot['frames_out']:,} frames in {tot['episodes_out']:,} episodes written to {out} "
               f"({tot['bytes_linked']:,} bytes linked, {tot['bytes_copied']:,} copied, 0 re-encoded)"
               + (" [already done]" if rep.get("already_done") else ""), err=True)
    for spec in repo_ids:
        # why local: hub loads numpy/pyarrow; only for --repo-id
        from .lerobot import hub

        name, rid = spec.split("=", 1) if "=" in spec else (None, spec)
        outs = list(rep["datasets"])
        if name is None and len(outs) != 1:
            raise StageError(f"--repo-id {spec}: the output holds {len(outs)} datasets ({', '.join(outs)}); "
                             "name one: --repo-id DATASET=ORG/NAME")
        name = name or outs[0]
        if name not in rep["datasets"]:
            raise StageError(f"--repo-id {spec}: no output dataset {name!r} (have {', '.join(outs)})")
        rel = rep["datasets"][name]["output"]
        # an output in a bucket: placed from its cached copy (this node's lerobot home gets the files)
        dst = hub.publish(local_copy(f"{str(out).rstrip('/')}/{rel}") if is_remote(out) else Path(out) / rel, rid,
                          overwrite=g.overwrite)
        click.echo(f"filter: {name} -> repo id {rid} ({dst}): lerobot-train --dataset.repo_id={rid}", err=True)
    for name, d in rep["datasets"].items():
        if (d.get("honoured_by") or {}).get("warning"):
            click.echo(f"filter: warning: {name}: {d['honoured_by']['warning']}", err=True)
        if d.get("compact"):
            c = d["compact"]
            click.echo(f"filter: {name}: --compact: videos {c['bytes_before']:,} -> {c['bytes_after']:,} bytes by packet "
                       f"copy (0 re-encoded), keyframe slack {c['slack_frames']} frames ({c['slack_fraction']:.1%})",
                       err=True)
    ac = rep.get("action_chunk") or {}
    if ac.get("full_chunk_fraction_out") is not None:
        click.echo(f"filter: frames with a full action chunk (H={','.join(map(str, ac['H']))}): "
                   f"{ac['full_chunk_fraction_source']:.1%} of the source, {ac['full_chunk_fraction_out']:.1%} "
                   "of the output", err=True)
    if rep.get("errors"):  # the other datasets are complete; one line per dataset left out, then exit 3
        for e in rep["errors"]:
            click.echo(f"filter: error: {e['message']}", err=True)
        click.echo(f"filter: {len(rep['errors'])} of {len(rep['errors']) + len(rep['datasets'])} datasets could not "
                   f"be written (see {out}/errors.parquet); the others are complete — fix the input and rerun to "
                   "redo them", err=True)
        sys.exit(EXIT_PARTIAL)


@command("bench")
@click.option("--values", type=PathOrURI(exists=True), default=None,
              help="values.parquet from curate score (or a quality folder); a local path or s3://….")
@click.option("--annotations", type=PathOrURI(exists=True, dir_okay=False), required=True,
              help="annotations.parquet or .jsonl: episode_index, type, m, n, T[, dataset].")
@click.option("--baseline", "baselines", multiple=True, type=click.Choice(["linear", "motion"]),
              help="Baselines scored through the same metrics (repeatable; default linear).")
@click.option("--segments", type=PathOrURI(exists=True, dir_okay=False), default=None,
              help="segments.parquet: detection precision/recall/IoU (default: next to --values).")
@click.option("--dataset-root", type=click.Path(exists=True, file_okay=False), default=None,
              help="Source dataset, for the motion baseline.")
@click.option("--group-by", default="dataset", show_default=True, help="Annotation column of the table rows.")
@click.option("--out", type=PathOrURI(file_okay=False), default=None,
              help="Write metrics.json/md, plots here (a folder or s3://…: published with metrics.json last).")
def bench_cmd(g: Globals, values, annotations, baselines, segments, dataset_root, group_by, out):
    """Suboptimal-Value-Bench: Hesitation-RMSE, Retry-VOC, Expert-VOC.

    \b
    Example: curate bench --values out/quality --annotations data/synth/annotations.parquet --out out/bench
    """
    # why local: loads numpy/pyarrow; imported when the command runs (`curate --help` stays light)
    from .stages.bench import run_bench

    if values and is_remote(values):  # inputs in a bucket: read-only cached copies
        values = _bench_copy(values)
    annotations, segments = [_bench_copy(x) if x and is_remote(x) else x for x in (annotations, segments)]
    if values and Path(values).is_dir():
        qd = Path(values)
        values = qd / "values.parquet"
        if segments is None and (qd / "segments.parquet").exists():
            segments = qd / "segments.parquet"
    if segments is None and values and (Path(values).parent / "segments.parquet").exists():
        segments = Path(values).parent / "segments.parquet"
    if not baselines and values is None:
        baselines = ("linear",)
    with publishing(out, last=("metrics.json",)) if out else contextlib.nullcontext() as dest:
        try:
            run_bench(values, annotations, out=dest, baselines=baselines, dataset_root=dataset_root,
                      segments=segments, group_by=group_by, verbose=g.verbosity >= 0)
        except (ValueError, KeyError) as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_USAGE)


def _bench_copy(uri: str) -> Path:
    """A bench input in a bucket: a file, or a quality folder's values and segments tables."""
    if str(uri).endswith((".parquet", ".jsonl", ".json")):
        return local_copy(uri)
    return local_copy(uri, include=("values.parquet", "segments.parquet"))


@command("report")
@click.argument("quality_dir", type=PathOrURI(exists=True, file_okay=False))
@click.option("--bench", "bench_dir", type=PathOrURI(exists=True, file_okay=False), default=None,
              help="Folder with metrics.json from curate bench (default: <output>/bench).")
@click.option("--annotations", type=PathOrURI(exists=True, dir_okay=False), default=None,
              help="Ground-truth annotations, for the value-vs-truth curves and the detection check.")
@click.option("--filter-report", type=PathOrURI(exists=True, dir_okay=False), default=None,
              help="filter_report.json from curate filter (default: one beside QUALITY_DIR made from it).")
@click.option("--ingest", "ingest_dir", type=PathOrURI(exists=True, file_okay=False), default=None,
              help="Ingest folder (catalog + source roots), for the videos (default: <output>/ingest).")
@click.option("--source", "source_roots", multiple=True, metavar="NAME=PATH",
              help="Source root of dataset NAME, where it moved since ingest (repeatable).")
@click.option("--videos", type=click.Choice(["link", "copy", "none"]), default="link", show_default=True,
              help="Source mp4 files into the report folder: hard link (else copy), copy, or none.")
@click.option("--out", type=PathOrURI(), default=None,
              help="Report folder (default: QUALITY_DIR/../report; s3://…: published with index.html last); "
                   "open OUT/index.html.")
def report_cmd(g: Globals, quality_dir, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos,
               out):
    """A self-contained report folder of a scored run (page, data and source videos).

    \b
    Example: curate report out/quality --annotations data/synth/annotations.parquet
    """
    if is_remote(quality_dir):  # a run in a bucket: its tables from cached copies, the report published
        _report_from_bucket(quality_dir, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos, out)
    else:
        _report(quality_dir, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos, out)


def _report(quality_dir, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos, out) -> None:
    import json

    # why local: loads numpy/pyarrow; imported when the command runs (`curate --help` stays light)
    from .stages.report import build_report, find_filter_report

    qd = Path(quality_dir)
    root = qd.parent
    if out and Path(out).suffix == ".html":
        click.echo(f"error: --out is the report folder now (OUT/index.html), not an HTML file: {out}", err=True)
        sys.exit(EXIT_USAGE)
    sources = {}
    for s in source_roots:
        name, sep, path = s.partition("=")
        if not sep or not name or not path:
            click.echo(f"error: --source {s!r}: expected NAME=PATH", err=True)
            sys.exit(EXIT_USAGE)
        sources[name] = path
    bench_dir = Path(bench_dir) if bench_dir else root / "bench"
    metrics = json.loads((bench_dir / "metrics.json").read_text()) if (bench_dir / "metrics.json").exists() else None
    fr_path = Path(filter_report) if filter_report else find_filter_report(qd)
    fr = json.loads(fr_path.read_text()) if fr_path else None
    ingest_dir = Path(ingest_dir) if ingest_dir else (root / "ingest" if (root / "ingest").is_dir() else None)
    try:
        page = build_report(qd, Path(out) if out else root / "report", metrics=metrics, annotations=annotations,
                            filter_report=fr, ingest_dir=ingest_dir, sources=sources, videos=videos)
    except (FileExistsError, FileNotFoundError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
    if fr_path:
        click.echo(f"filter run: {fr_path}", err=True)
    click.echo(f"report: {page}", err=True)


def _report_from_bucket(quality_dir, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos,
                        out) -> None:
    """``curate report`` of a quality folder in a bucket: the quality tables, bench metrics, filter report
    and catalog from cached copies (the defaults beside QUALITY_DIR, as locally), the source videos by
    their keys, and the report folder written locally, then published (``index.html`` last) when ``out``
    is a URI. A local ``out`` (default: a folder ``report`` here) stays local."""
    root = str(quality_dir).rstrip("/").rsplit("/", 1)[0]
    bench_dir, annotations, filter_report, ingest_dir = [
        local_copy(x) if x and is_remote(x) else x for x in (bench_dir, annotations, filter_report, ingest_dir)]
    if bench_dir is None and storage_isfile(f"{root}/bench/metrics.json"):
        bench_dir = local_copy(f"{root}/bench", include=("metrics.json",))
    if filter_report is None:  # as locally: a filter run one folder beside QUALITY_DIR that read it
        quri = str(quality_dir).rstrip("/")
        filter_report = next((local_copy(f"{root}/{d}/filter_report.json") for d in subfolders(root)
                              if ((read_json(f"{root}/{d}/filter_report.json") or {}).get("inputs") or {})
                              .get("quality") == quri), None)
    if ingest_dir is None and storage_isfile(f"{root}/ingest/_manifest.json"):
        ingest_dir = local_copy(f"{root}/ingest", include=("episodes.parquet", "_manifest.json"))
    qd = local_copy(quality_dir)
    with publishing(out or "report", last=("index.html",)) as dest:
        _report(qd, bench_dir, annotations, filter_report, ingest_dir, source_roots, videos, dest)
    if is_remote(out):
        click.echo(f"report: published to {out}/index.html", err=True)


@command("demo")
@click.option("--out", type=click.Path(file_okay=False), default="out/demo", show_default=True,
              help="Everything the demo writes goes here.")
@click.option("--quick", is_flag=True, help="A third of the episodes (a smoke run; metrics are noisier).")
@click.option("--train/--shipped", "train", default=None,
              help="Train the WVM in the run on the expert set, or score with the checkpoint shipped in "
                   "curate/assets/demo_model (default: recipe demo.model, 'shipped').")
@set_option
def demo_cmd(g: Globals, out, quick, train, overrides):
    """The whole path on the embedded data: synth -> ingest [-> encode -> train] -> score -> bench -> filter -> report.

    \b
    Example: curate demo --out out/demo --quick
    """
    # why local: loads torch: the model extra, which requires checks first
    from .stages.demo import format_summary, run_demo

    start_ray(g)
    summary = run_demo(Path(out), opts=run_options(g), overrides=list(overrides), quick=quick, train=train,
                       echo=(lambda s: None) if g.verbosity < 0 else (lambda s: click.echo(s, err=True)))
    click.echo(format_summary(summary))
