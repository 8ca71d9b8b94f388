"""The ``curate`` commands that make and verify datasets: ``ingest`` (catalog, frame store, pre-encode),
``synth`` (the embedded robot dataset), ``check`` (verify a filtered dataset against its sidecars) and
``cache`` (the object-store download cache).
They register on ``curate.cli.main``.
"""
from __future__ import annotations

import json
import sys

import click

from .cli import (Globals, _run, command, finish, load_recipe, recipe_argument, run_options, schema_option, set_option,
                  start_ray, typed_overrides)
from .stage import check_output
from .storage import cache_entries, cache_root, prune_cache



@command("ingest")
@recipe_argument
@click.option("--source", "sources", multiple=True, metavar="FORMAT:PATH",
              help="Add a source without a recipe: lerobot|egodex|roboreward|videofolder:PATH.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Target fps of every source.")
@click.option("--resolution", nargs=2, type=click.IntRange(16, 4096), default=None, metavar="W H")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output root (recipe 'output').")
@click.option("--encode/--no-encode", "encode", default=None,
              help="Pre-encode value windows + text into training shards after ingesting "
                   "(default: recipe encode.enabled, true, when model.vae_path names VAE weights; "
                   "--encode without them encodes with a random VAE, for tests).")
@schema_option("--vae-mode", key="encode.vae_mode", type=click.Choice(["window", "episode"]),
               help="VAE encoding: every window separately (paper) or one causal pass per episode.")
@schema_option("--window-stride", key="encode.window_stride", type=click.IntRange(1),
               help="Anchor stride (encode.window_stride).")
@set_option
def ingest_cmd(g: Globals, recipe, sources, fps, resolution, out, encode, vae_mode, window_stride, overrides):
    """Catalog sources, resample to the target fps, store frames, and pre-encode windows
    (RECIPE: a YAML recipe).

    \b
    Example: curate ingest --source lerobot:/data/my_dataset --fps 2 --out out
    """
    # why local: loads numpy/pyarrow; imported when the command runs (`curate --help` stays light)
    from .stages.encode import NO_VAE_LINE, EncodeStage, encode_out_dir, random_vae_line, vae_configured
    from .stages.ingest import IngestStage, check_sources, ingest_out_dir

    extra = typed_overrides({"encode.vae_mode": vae_mode, "encode.window_stride": window_stride})  # after --set
    r = load_recipe(recipe, list(overrides) + extra, out=out, sources=sources, fps=fps, resolution=resolution)
    do_encode = r["encode"].get("enabled", True) if encode is None else encode
    # no VAE weights: stop after the frame store (unless --encode asks for a random VAE)
    no_vae = do_encode and encode is None and not vae_configured(r)
    do_encode = do_encode and not no_vae
    enc_stage = EncodeStage(encode_out_dir(r), r, ingest_out_dir(r)) if do_encode else None  # validates first
    for line in check_sources(r):  # before Ray starts: exit 2 when nothing can be read
        click.echo(line, err=True)
    ing_stage = IngestStage(ingest_out_dir(r), r)
    check_output(ing_stage, run_options(g))  # output folders checked before Ray starts (nothing is written)
    if enc_stage is not None:  # its config hash depends on the ingest run about to happen
        check_output(enc_stage, run_options(g), config=False)
    start_ray(g)
    rep = _run(ing_stage, g)
    if enc_stage is None or (rep.stopped_early and g.strict):
        if no_vae:
            click.echo(rep.line(), err=True)
            click.echo(NO_VAE_LINE, err=True)
            sys.exit(rep.exit_code)
        finish(rep)
        return
    click.echo(rep.line(), err=True)
    if not vae_configured(r):
        click.echo(random_vae_line(r), err=True)
    rep2 = _run(enc_stage, g)
    click.echo(rep2.line(), err=True)
    code = max(rep.exit_code, rep2.exit_code)
    if code:
        sys.exit(code)


@command("synth")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Dataset folder to create.")
@click.option("--episodes", type=click.IntRange(1), default=30, show_default=True)
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True)
@click.option("--fps", type=click.IntRange(1, 120), default=10, show_default=True)
@click.option("--resolution", nargs=2, type=click.IntRange(16, 1024), default=(128, 128), show_default=True,
              metavar="W H")
@click.option("--types", default="expert,hesitation,retry", show_default=True,
              help="Comma list of behaviours: expert, hesitation, retry, failure.")
@click.option("--families", default="pick_place,push,stack", show_default=True, help="Comma list of task families.")
@click.option("--codec", type=click.Choice(["libsvtav1", "h264"]), default="libsvtav1", show_default=True)
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True)
def synth_cmd(g: Globals, out, episodes, seed, fps, resolution, types, families, codec, workers):
    """Render the embedded robot dataset (LeRobot v3.0 + annotations.parquet + progress.parquet).

    \b
    Example: curate synth --out data/synth --episodes 30 --codec h264
    """
    # why local: loads OpenCV + PyAV: the video extra, which requires checks first
    from .synth import run_synth

    w, h = resolution
    summary = run_synth(out, episodes=episodes, seed=seed, fps=fps, resolution=(h, w),
                        types=tuple(t for t in types.split(",") if t),
                        families=tuple(f for f in families.split(",") if f), codec=codec, workers=workers,
                        overwrite=g.overwrite)
    click.echo(f"synth: {summary.get('episodes')} episodes, {summary.get('frames')} frames -> {out}", err=True)


@command("check")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--source", "source_roots", multiple=True, metavar="[NAME=]PATH",
              help="Also check every frame against its source (the lineage's source dataset NAME, or the only one).")
@click.option("--trace", is_flag=True, help="Check against the source roots the lineage recorded at filtering.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
def check_cmd(g: Globals, dataset, source_roots, trace, as_json):
    """Verify a filtered LeRobot dataset (or a `curate filter` output folder) against its sidecars —
    row counts, total_frames, fingerprint of meta/episodes + data files, index/episode/frame columns —
    and optionally against its source; names every mismatch, exit 1 if any.

    \b
    Example: curate check out/filtered --trace
    """
    # why local: loads numpy/pyarrow; imported when the command runs (`curate --help` stays light)
    from .stages.check import run_check

    srcs = None
    if source_roots or trace:
        srcs = {}
        for s in source_roots:
            k, v = s.split("=", 1) if "=" in s else ("", s)
            srcs[k] = v
    res = run_check(dataset, srcs)
    if as_json:
        click.echo(json.dumps(res, indent=2))
    for root, d in res["datasets"].items():
        if d["problems"]:
            click.echo(f"check: {root}: {len(d['problems'])} mismatches", err=True)
            for p in d["problems"]:
                click.echo(f"  - {p}", err=True)
        else:
            click.echo(f"check: {root}: ok ({d['total_frames']:,} frames, sidecars {', '.join(d['sidecars'])}"
                       + (", source checked" if srcs is not None else "") + ")", err=True)
        for n in d.get("notes") or []:
            click.echo(f"  note: {n}", err=True)
    if not res["ok"]:
        sys.exit(1)


@command("cache")
@click.option("--prune", is_flag=True, help="Delete entries (least recently used first); with no limit, all of them.")
@click.option("--max-gb", type=click.FloatRange(min=0), default=None, help="With --prune: keep at most this much.")
@click.option("--older-than-days", type=click.FloatRange(min=0), default=None,
              help="With --prune: delete entries unused for longer than this.")
@click.option("--dry-run", is_flag=True, help="With --prune: list what would be deleted, delete nothing.")
def cache_cmd(g: Globals, prune, max_gb, older_than_days, dry_run):
    """The download cache of object-store inputs ($CURATE_CACHE, default ~/.cache/curate/objects):
    its size, or --prune it. Prune between runs: an entry a running stage still reads must stay.

    \b
    Example: curate cache --prune --max-gb 50
    """
    if not prune and (max_gb is not None or older_than_days is not None or dry_run):
        raise click.UsageError("--max-gb, --older-than-days and --dry-run go with --prune")
    entries = cache_entries()
    total = sum(e["bytes"] for e in entries)
    click.echo(f"cache: {cache_root()}: {len(entries)} entries, {total / 1e9:.3f} GB", err=True)
    if not prune:
        return
    gone = prune_cache(None if max_gb is None else int(max_gb * 1e9),
                       None if older_than_days is None else older_than_days * 86400, dry_run=dry_run)
    for e in gone:
        if g.verbosity > 0 or dry_run:
            click.echo(f"  {'would delete' if dry_run else 'deleted'} {e['path'].name} ({e['bytes']:,} bytes: "
                       f"{', '.join(e['names'])})", err=True)
    freed = sum(e["bytes"] for e in gone)
    click.echo(f"cache: {'would delete' if dry_run else 'deleted'} {len(gone)} entries, {freed / 1e9:.3f} GB; "
               f"{(total - freed) / 1e9:.3f} GB left", err=True)
