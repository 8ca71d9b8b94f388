"""Validation of ``curate train``: held-out episodes scored with the ``curate score`` code and
the bench metrics (with the linear baseline), appended to ``val.jsonl``."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..framestore import read_episode
from ..recipe import setting
from ..value import metrics as M
from .train_config import train_config

log = logging.getLogger("curate.stages.train")


def _ingest_dir(recipe: dict) -> Path:
    t = recipe.get("train") or {}
    return Path(t["ingest_dir"]) if t.get("ingest_dir") else Path(recipe["output"]) / "ingest"


def _annotations(recipe: dict) -> dict[tuple[str, int], dict]:
    """Bench annotations of every source that has them (``<source>/annotations.parquet``,
    the synthetic generator's convention): (dataset, episode_index) -> row."""
    import pyarrow.parquet as pq

    out = {}
    for s in recipe["sources"]:
        p = Path(s["path"]) / "annotations.parquet"
        if p.exists():
            for r in pq.read_table(p).to_pylist():
                out[(s["name"], int(r["episode_index"]))] = r
    return out


def validation_episodes(recipe: dict) -> list[dict]:
    import pyarrow.parquet as pq

    t = train_config(recipe)
    cat = pq.read_table(_ingest_dir(recipe) / "episodes.parquet").to_pylist()
    ok = [r for r in cat if r["status"] == "ok"]
    if t["val_episodes"]:
        want = set(t["val_episodes"])
        eps = [r for r in ok if r["episode_key"] in want]
    else:
        eps = [r for r in ok if r["pool"] == "eval"]
    return eps[: int(t["val_max_episodes"])] if t["val_max_episodes"] else eps


def run_validation(recipe: dict, model, out: Path, step: int, episodes: list[dict] | None = None,
                   stride: int | None = None) -> dict | None:
    """Score held-out episodes with :func:`curate.value.inference.score_episode` — the code
    ``curate score`` runs — using the encoders saved next to the checkpoints, and compute the
    bench metrics (``curate.value.metrics``) where annotations exist, with the linear-in-time
    baseline for reference. Returns {step, episodes, metrics, baseline, curves}."""
    import torch

    # why local: textstore and value.inference load torch, like the import above
    from ..textstore import load_vae, read_table
    from ..value.inference import score_episode

    eps = validation_episodes(recipe) if episodes is None else episodes
    if not eps:
        return None
    t = train_config(recipe)
    stride = int(stride or t.get("val_stride") or (recipe.get("score") or {}).get("stride") or 1)
    vae, _ = load_vae(out / "encoders" / "vae", device=next(model.parameters()).device)
    table = read_table(out / "encoders" / "text")
    ann = _annotations(recipe)
    was_training = model.training
    model.eval()
    per, curves = [], {}
    frames_dir = _ingest_dir(recipe) / "frames"
    try:
        for e in eps:
            meta, frames = read_episode(frames_dir, e["frames_shard"], e["episode_key"])
            vals, _ = score_episode(model, vae, frames, table[e["task_key"]], stride=stride,
                                    seed=int(setting(recipe, "seed")), episode_key=e["episode_key"])
            curves[e["episode_key"]] = vals.tolist()
            a = ann.get((e["dataset"], int(e["episode_index"])))
            if a is None or a["type"] not in M.METRIC_OF_TYPE:
                continue
            T = int(a["T"])
            src = np.asarray(meta["source_index"], np.float64)
            v_src = np.interp(np.arange(T), src, vals) if len(src) != T or src[-1] != T - 1 else vals
            m_, n_ = (None if a["m"] is None else int(a["m"])), (None if a["n"] is None else int(a["n"]))
            r = M.score_trajectory(a["type"], m_, n_, T, v_src)
            b = M.score_trajectory(a["type"], m_, n_, T, M.linear_baseline(T))
            per.append({"episode_key": e["episode_key"], "type": a["type"], "metric": r["metric"],
                        "value": r["value"], "linear": b["value"]})
    finally:
        model.train(was_training)
    summary, base = {}, {}
    for metric in M.METRICS:
        rows = [p for p in per if p["metric"] == metric]
        if rows:
            summary[metric] = M.summarize([p["value"] for p in rows])
            base[metric] = M.summarize([p["linear"] for p in rows])
    return {"step": step, "episodes": len(eps), "metrics": summary, "linear_baseline": base,
            "per_episode": per, "curves": curves}


def validate(recipe: dict, model, out: Path, step: int) -> dict | None:
    """The validation hook: :func:`run_validation`, appended to ``val.jsonl``."""
    res = run_validation(recipe, model, out, step)
    if res is not None:
        with open(out / "val.jsonl", "a") as f:
            f.write(json.dumps({k: v for k, v in res.items() if k != "curves"}, default=float) + "\n")
        if res["metrics"]:
            log.info("validation step %d: %s", step, {k: v["mean"] for k, v in res["metrics"].items()})
    return res


