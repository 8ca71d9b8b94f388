"""``curate fit``: a WVM for a user's own data in one command.

ingest → pretrain vae → pretrain encode → pretrain video → encode (value windows) → train,
leaving ``<output>/train/final`` ready for ``curate score``. What each source is for:
``sources[].role`` (pretrain | value | both) and ``sources[].value_episodes``
(:mod:`curate.value.roles`). On disk: ``<output>/ingest``, ``<output>/pretrain/vae/``,
``<output>/pretrain/encode``, ``<output>/pretrain/video/`` (Wan-format DiT),
``<output>/encode``, ``<output>/train`` — the value step names the pretrained pieces as
``model.vae_path`` / ``model.wan_dir`` (+ ``video_init: wan``), unless the recipe sets its
own, or ``pretrain.vae.enabled`` / ``pretrain.video.enabled`` is false.

Every step resumes (the stages' ledgers, the runs' checkpoints) and a rerun skips what is
done; ``fit.json`` records each step's status and wall time.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

from .. import atomic
from ..stage import StageError, run_stage
from .encode import EncodeStage, encode_out_dir
from .ingest import IngestStage, ingest_out_dir
from ..storage import is_remote, isfile, join, publishing, read_json
from .pretrain import (pretrain_encode_dir, pretrain_encode_recipe, pretrain_root, run_pretrain_vae, run_pretrain_video,
                       vae_config_of, video_config_of)
from .train import run_train, train_config, train_config_hash, train_out_dir


def value_recipe(recipe: dict) -> dict:
    """The recipe of the value step: the pretrained VAE and video stream where fit made them."""
    r = copy.deepcopy(recipe)
    m = r.setdefault("model", {})
    root = pretrain_root(recipe)
    if vae_config_of(recipe)["enabled"] and not m.get("vae_path"):
        m["vae_path"] = str(join(root, "vae"))
    if video_config_of(recipe)["enabled"] and not m.get("wan_dir"):
        m["wan_dir"] = str(join(root, "video"))
        m["video_init"] = "wan"
    return r


def _train_done(r: dict) -> bool:
    m = read_json(join(train_out_dir(r), "_manifest.json"))
    if not m or not isfile(join(train_out_dir(r), "final", "model.safetensors")):
        return False
    return (m.get("status") == "done" and m.get("config_hash") == train_config_hash(r)
            and (m.get("counts") or {}).get("steps") == int(train_config(r)["steps"]))


def run_fit(recipe: dict, opts, echo: Callable[[str], None] = print, overwrite: bool = False) -> dict:
    """Run (or resume) every step; returns {step: {status, seconds, ...}}. Raises StageError
    when a stage leaves failed units (its report is in the summary) or a step cannot run."""
    out = recipe["output"]  # a folder or an s3://… prefix: every step writes under it
    if not is_remote(out):
        Path(out).mkdir(parents=True, exist_ok=True)
    quiet = bool(getattr(opts, "quiet", False))
    vr = value_recipe(recipe)
    pre = pretrain_encode_recipe(vr)  # encodes with the pretrained VAE
    steps: dict[str, dict] = {}

    redone: set[str] = set()

    def stage(name: str, st) -> None:
        t = time.monotonic()
        echo(f"== fit: {name}")
        o = opts
        if _stale_vae(st.out_dir):  # encoded with an earlier pretrained VAE: encode again
            o = dataclasses.replace(opts, overwrite=True)
            redone.add(name)
        rep = run_stage(st, o)
        steps[name] = {"status": "done" if rep.exit_code == 0 else "failed", "seconds": round(time.monotonic() - t, 1),
                       "report": rep.line()}
        echo(f"   {rep.line()}")
        if rep.exit_code:
            _write(out, steps)
            raise StageError(f"fit: {name} left failed units ({rep.line()}); fix them and rerun `curate fit`")

    def run(name: str, enabled: bool, fn) -> None:
        if not enabled:
            steps[name] = {"status": "disabled"}
            return
        t = time.monotonic()
        echo(f"== fit: {name}")
        res = fn()
        steps[name] = {"status": "skipped (done)" if res.get("skipped") else "done",
                       "seconds": round(time.monotonic() - t, 1),
                       **{k: res[k] for k in ("steps", "final_loss") if k in res}}
        echo(f"   {name}: {steps[name]['status']}, {steps[name]['seconds']} s")

    # validate what each step needs before the first one starts
    enc_value = EncodeStage(encode_out_dir(vr), vr, ingest_out_dir(vr))
    m = recipe.get("model") or {}
    do_vae = bool(vae_config_of(recipe)["enabled"] and not m.get("vae_path"))  # the recipe's own VAE wins
    do_video = bool(video_config_of(recipe)["enabled"] and not m.get("wan_dir"))
    stage("ingest", IngestStage(ingest_out_dir(recipe), recipe))
    run("pretrain vae", do_vae, lambda: run_pretrain_vae(recipe, overwrite, quiet))
    if do_video:
        stage("pretrain encode", EncodeStage(pretrain_encode_dir(recipe), pre, ingest_out_dir(recipe)))
    run("pretrain video", do_video, 
        lambda: run_pretrain_video(pre, overwrite or "pretrain encode" in redone, quiet))
    stage("encode", enc_value)

    def train():
        if not overwrite and _train_done(vr):
            return {"skipped": True}
        return run_train(vr, overwrite=overwrite or "encode" in redone, quiet=quiet)

    run("train", True, train)
    steps["final"] = {"path": str(join(train_out_dir(vr), "final"))}
    _write(out, steps)
    return steps


def _stale_vae(enc_dir: Path) -> bool:
    """An encode folder whose VAE is a `curate pretrain vae` folder that has changed since."""
    p = enc_dir / "vae" / "config.json"
    if not p.exists():
        return False
    info = json.loads(p.read_text())
    src = Path(info.get("weights_path") or "")
    own = src.parent / "config.json"
    if not (src.name and own.exists() and src.exists()):
        return False
    pre = json.loads(own.read_text())
    return "provenance" in pre and pre.get("weights_sha256") != info.get("weights_sha256")


def _write(out, steps: dict) -> None:
    doc = {"steps": steps, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    with publishing(out, last=()) as d:
        atomic.write_json(d / "fit.json", doc)
