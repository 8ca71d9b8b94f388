"""The ``curate`` commands that make and apply the value model: ``train``, ``pretrain vae`` /
``pretrain video``, ``fit`` (the whole training path) and ``score``. They register on ``curate.cli.main``.
"""
from __future__ import annotations

import sys

import click

from .cli import (Globals, PathOrURI, _run, command, finish, load_recipe, main, recipe_argument, run_options,
                  schema_option, set_option, start_ray, typed_overrides)
from .recipe import RecipeError, setting
from .stage import EXIT_PARTIAL, check_output
from .storage import isfile, join



@command("train")
@recipe_argument
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output root (recipe 'output').")
@schema_option("--steps", key="train.steps", type=click.IntRange(1), help="Optimizer steps (train.steps).")
@schema_option("--workers", key="train.workers", type=click.IntRange(1),
               help="Data-parallel Ray Train workers (train.workers; 1 = a single process).")
@schema_option("--batch-size", key="train.batch_size", type=click.IntRange(1),
               help="Per-worker micro batch (train.batch_size).")
@schema_option("--lr", key="train.lr", type=click.FloatRange(min=0, min_open=True),
               help="Peak learning rate (train.lr).")
@set_option
def train_cmd(g: Globals, recipe, out, steps, workers, batch_size, lr, overrides):
    """Train the WVM on the shards written by `curate ingest` (resumes from the last checkpoint).

    \b
    Example: curate train recipe.yaml --steps 2000 --lr 1e-4
    """
    # why local: loads numpy; imported when run (`curate --help` stays light; tests swap run_train)
    from .stages.train import run_train, train_out_dir

    # the named options after --set: they win
    extra = typed_overrides({"train.steps": steps, "train.workers": workers, "train.batch_size": batch_size,
                             "train.lr": lr})
    if recipe is None:
        raise RecipeError("train needs a recipe file")
    r = load_recipe(recipe, list(overrides) + extra, out=out)
    if int(setting(r, "train.workers")) > 1:
        start_ray(g)
    summary = run_train(r, overwrite=g.overwrite, quiet=g.verbosity < 0)
    where = train_out_dir(r)
    click.echo(f"train: {summary.get('steps')} steps, final loss {summary.get('final_loss')}, "
               f"curves {where}/log.jsonl, plot {summary.get('plot')}", err=True)
    if summary.get("shards_skipped"):
        click.echo(f"train: {summary['shards_skipped']} unreadable shard(s) left out: see {where}/errors.parquet",
                   err=True)
        sys.exit(EXIT_PARTIAL)


@command("score")
@recipe_argument
@click.option("--checkpoint", type=PathOrURI(exists=True, file_okay=False), default=None,
              help="WVM checkpoint folder (recipe score.checkpoint).")
@click.option("--ingest", "ingest_dir", type=PathOrURI(exists=True, file_okay=False), default=None,
              help="Ingest output folder (default <output>/ingest).")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output root (recipe 'output'); tables go to <out>/quality.")
@schema_option("--stride", key="score.stride", type=click.IntRange(1, 4), help="Window anchor stride (< h+1).")
@schema_option("--steps", key="score.steps", type=click.IntRange(1), help="Euler steps from noise (paper: 1).")
@schema_option("--samples", key="score.samples", type=click.IntRange(1),
               help="Noise samples per window, reusing the cached video keys/values (value_std).")
@schema_option("--seed", key="score.seed", type=click.IntRange(0), help="Noise seed (default: the recipe seed).")
@schema_option("--batch-size", key="score.batch_size", type=click.IntRange(1), help="Episodes in flight per actor.")
@schema_option("--block", key="score.block", type=click.IntRange(1),
               help="Windows per episode encoded + video-cached at once.")
@schema_option("--exact/--fast", key="score.exact",
               help="Batch-invariant model calls (bit-identical for any batch size; default on CPU) or "
                    "cross-episode concatenated calls (default on GPU).")
@schema_option("--episodes-per-unit", key="score.episodes_per_unit", type=click.IntRange(1),
               help="Episodes per work unit.")
@schema_option("--gpus-per-actor", key="score.gpus_per_actor", type=click.FloatRange(0),
               help="GPUs per scoring actor (0: CPU).")
@schema_option("--max-actors", key="score.max_actors", type=click.IntRange(1), help="At most this many scoring actors.")
@schema_option("--device", key="score.device", help="auto | cpu | cuda | cuda:N.")
@set_option
def score_cmd(g: Globals, recipe, checkpoint, ingest_dir, out, stride, steps, samples, seed, batch_size, block, exact,
              episodes_per_unit, gpus_per_actor, max_actors, device, overrides):
    """Per-frame values for every trajectory -> <output>/quality/{values,chunks,episodes,segments}.parquet.

    Options not given take the recipe's `score:` value, else the recipe schema's default (shown).

    \b
    Example: curate score recipe.yaml --checkpoint out/train/final --stride 2
    """
    # why local: loads torch: the model extra, which requires checks first
    from .stages.score import ScoreStage, quality_out_dir

    named = {"checkpoint": checkpoint, "ingest": ingest_dir, "stride": stride, "steps": steps, "samples": samples,
             "seed": seed, "batch_size": batch_size, "block": block, "exact": exact,
             "episodes_per_unit": episodes_per_unit, "gpus_per_actor": gpus_per_actor, "max_actors": max_actors,
             "device": device}
    typed = typed_overrides({f"score.{k}": v for k, v in named.items()})
    r = load_recipe(recipe, typed + list(overrides), out=out)  # --set after the named options: --set wins
    stage = ScoreStage(quality_out_dir(r), r)
    check_output(stage, run_options(g))
    start_ray(g)
    finish(_run(stage, g))


@main.group("pretrain")
def pretrain_group():
    """World-model pretraining on ingested data, no value labels needed: vae, video.

    \b
    Example: curate pretrain vae recipe.yaml && curate pretrain video recipe.yaml
    """


def _pretrain_options(which: str):
    def deco(f):
        for opt in (set_option,
                    schema_option("--steps", key=f"pretrain.{which}.steps", type=click.IntRange(1),
                                  help=f"Optimizer steps (pretrain.{which}.steps)."),
                    click.option("--out", type=click.Path(file_okay=False), default=None,
                                 help="Output root (recipe 'output')."),
                    recipe_argument):
            f = opt(f)
        return f
    return deco


def _pretrain_recipe(recipe, out, steps, overrides, which):
    if recipe is None:
        raise RecipeError(f"pretrain {which} needs a recipe file")
    extra = typed_overrides({f"pretrain.{which}.steps": steps})
    return load_recipe(recipe, list(overrides) + extra, out=out)


@command("vae", group=pretrain_group)
@_pretrain_options("vae")
def pretrain_vae_cmd(g: Globals, recipe, out, steps, overrides):
    """Train the Wan2.2-architecture VAE as an autoencoder on the ingested frames
    (-> <output>/pretrain/vae; resumes after a kill).

    \b
    Example: curate pretrain vae recipe.yaml --steps 500
    """
    # why local: loads torch: the model extra, which requires checks first
    from .stages.pretrain import run_pretrain_vae

    r = _pretrain_recipe(recipe, out, steps, overrides, "vae")
    s = run_pretrain_vae(r, overwrite=g.overwrite, quiet=g.verbosity < 0)
    click.echo(f"pretrain vae: {'already done' if s.get('skipped') else 'done'}, {s.get('steps')} steps, "
               f"-> {s['out']} (set model.vae_path to it); plot {s.get('plot')}", err=True)


@command("video", group=pretrain_group)
@_pretrain_options("video")
def pretrain_video_cmd(g: Globals, recipe, out, steps, overrides):
    """Train the video stream alone with L_video on windows of every ingested episode
    (encodes them first into <output>/pretrain/encode; -> the Wan-format <output>/pretrain/video).

    \b
    Example: curate pretrain video recipe.yaml --steps 500
    """
    # why local: fit / pretrain load torch: the model extra, which requires checks first
    from .stages.encode import EncodeStage
    from .stages.fit import value_recipe
    from .stages.ingest import ingest_out_dir
    from .stages.pretrain import pretrain_encode_dir, pretrain_encode_recipe, pretrain_root, run_pretrain_video

    r = _pretrain_recipe(recipe, out, steps, overrides, "video")
    # the pretrained VAE where `curate pretrain vae` made one (as curate fit does)
    pr = pretrain_encode_recipe(value_recipe(r) if isfile(join(pretrain_root(r), "vae", "config.json"))
                                and not r["model"].get("vae_path") else r)
    start_ray(g)
    rep = _run(EncodeStage(pretrain_encode_dir(r), pr, ingest_out_dir(r)), g)
    click.echo(rep.line(), err=True)
    if rep.exit_code:
        sys.exit(rep.exit_code)
    s = run_pretrain_video(pr, overwrite=g.overwrite, quiet=g.verbosity < 0)
    click.echo(f"pretrain video: {'already done' if s.get('skipped') else 'done'}, {s.get('steps')} steps, "
               f"-> {s['out']} (set model.wan_dir to it, video_init: wan); plot {s.get('plot')}", err=True)


@command("fit")
@recipe_argument
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output root (recipe 'output').")
@set_option
def fit_cmd(g: Globals, recipe, out, overrides):
    """ingest -> pretrain vae -> pretrain video -> encode -> train for the recipe's sources,
    leaving <output>/train/final for `curate score` (every step resumes; a rerun skips what is done).

    \b
    Example: curate fit recipe.yaml --out out
    """
    # why local: loads torch: the model extra, which requires checks first
    from .stages.fit import run_fit

    if recipe is None:
        raise RecipeError("fit needs a recipe file")
    r = load_recipe(recipe, list(overrides), out=out)
    start_ray(g)
    echo = (lambda s: None) if g.verbosity < 0 else (lambda s: click.echo(s, err=True))
    steps = run_fit(r, run_options(g), echo=echo, overwrite=g.overwrite)
    for name, st in steps.items():
        if name != "final":
            click.echo(f"{name:16s} {st.get('status')}  {st.get('seconds', '')} s", err=True)
    click.echo(f"fit: value model ready: {steps['final']['path']} (curate score RECIPE --checkpoint ...)", err=True)
