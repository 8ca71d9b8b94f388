"""World-prior benchmark (issue 16, paper Table 4 shape) on the robosuite oracle data of
``benchmarks/robosuite_data.py``: which parts of the WVM's world model matter for values on
data it was not tuned on, against a value model with no world model at all.

Columns (``--columns``; each trains one value model per (seed, K) through the real CLI):

=============  ===============================================================================
linear         linear-in-time progress (no training; ``curate bench --baseline linear``)
cnn            the no-world-model reference: ``model.preset: cnn-baseline`` (frames, no VAE)
wvm-demo       the project's best CPU WVM today: the ``model`` / ``train`` sections of
               recipes/demo_model.yaml (synthetic-frame VAE, video stream from scratch, λ = 0)
scratch        domain VAE (``curate pretrain vae``), video stream from scratch, λ = 1 (paper "scratch")
pixels         scratch + the anchor frame's pixels as value tokens (``model.arch.value_pixels``; not in
               the paper; its windows store their frames: an encode of their own under ``_domain_pix/``)
pixels-vdrop   pixels + ``value_video_dropout: 0.25`` (a quarter of the training windows' value
               tokens read no video token)
pretrained     video stream from ``curate pretrain video`` on the unlabeled pool, λ = 1, p = 0.5
no-video-loss  pretrained, λ = 0 (paper "w/o L_video")
frozen         pretrained, video stream frozen (paper "frozen")
p0 / p1        pretrained, λ = 1, prefix_p 0 / 1
hl-gauss       pretrained, λ = 1, the HL-Gauss value head
=============  ===============================================================================

The pretrained columns (and ``scratch``, which shares their domain VAE) need ``curate pretrain vae`` +
``curate pretrain video`` (issue 16 items 1-2); where the CLI has no ``pretrain`` command they are
skipped with a message, not faked. Their world model is pretrained on the ``pretrain`` pool plus
the value pool (no labels) into ``<out>/pretrain/s<seed>`` with the ``pretrain`` section of
recipes/own_data.yaml (steps from ``--vae-steps`` / ``--video-steps``), once per seed (or once for
all seeds with ``--pretrain-seed``), and shared by every such column. Those columns also share one
ingest + encode of the value episodes per (seed, setting) under ``<out>/runs/_domain/`` (the same
VAE and encode settings give the same windows), read through ``train.encode_dir``.

Steps per (column, seed, K) in ``<out>/runs/<column>/k<K>_s<seed>/``: ``recipe.yaml`` →
``curate ingest`` (value pool, the first K experts of each task; ``--no-encode`` for cnn) →
``curate train`` → ``curate score`` on the shared evaluation ingest (``<out>/eval_ingest``,
the held-out scenes of every task) → ``curate bench`` (baseline linear: paired model-minus-linear
bootstrap CIs) → ``bench/``. Every step resumes (a finished step is skipped). Results:
``<out>/results.json`` (every run: metrics per task, paired CIs, wall-clock per step) and
``<out>/results.md``: per column the mean over seeds of the Average row (and per task),
paired differences against ``cnn`` and ``linear`` (bootstrap over the evaluation trajectories,
pooled over seeds and tasks, :func:`curate.value.metrics.paired_difference`), and each
column's wall-clock budget and measured time.

Transfer (``--transfer``): value-train on two tasks (K experts each) and evaluate on the
third with 0 and 10 of its experts added (``<out>/runs/<column>/xfer_<task>_n<0|10>_s<seed>``).

Usage (from the repository root, curate's own environment)::

    PYTHONPATH=. nice -n 10 .venv/bin/python benchmarks/world_prior.py --data out/robosuite \
        --out out/world_prior --columns linear cnn wvm-demo --seeds 0 --k 30
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import re
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
TASKS = ("Lift", "PickPlaceCan", "Stack")
METRICS = ("hesitation_rmse", "retry_voc", "expert_voc")
LABEL = {"hesitation_rmse": "Hesitation-RMSE ↓", "retry_voc": "Retry-VOC ↑", "expert_voc": "Expert-VOC ↑"}
PRETRAINED = ("pretrained", "no-video-loss", "frozen", "p0", "p1", "hl-gauss")
PIXELS = ("pixels", "pixels-vdrop")          # + the anchor frame as value tokens; their windows store it
SCRATCH = ("scratch",) + PIXELS              # video stream from random weights: no `curate pretrain video`
DOMAIN = SCRATCH + PRETRAINED                 # the columns on the domain VAE of `curate pretrain vae`
COLUMNS = ("linear", "cnn", "wvm-demo") + DOMAIN

# wall-clock budget of the value step per column (minutes, 2 shared CPU cores); steps are set to fit
BUDGET_MIN = {"cnn": 15, "wvm-demo": 15, "scratch": 15, **{c: 15 for c in PIXELS + PRETRAINED}}
CNN_STEPS = 1500
WVM_STEPS = 4000
# the pretraining budget (separate from the value step), per pretraining seed
VAE_STEPS, VIDEO_STEPS = 1500, 3000
# --vae-motion-weight: the domain VAE's reconstruction weight on what moves (None = recipes/own_data.yaml's)
VAE_MOTION_WEIGHT: float | None = None
# --vae-dim: the domain VAE's encoder and decoder base width (None = the preset's: vae-small 16)
VAE_DIM: int | None = None
# value-window density of the WVM columns (--window-stride, --copies): {} = the demo recipe's encode
ENCODE_OVERRIDES: dict = {}
# frame size of every recipe (--res; the data must be generated at it: robosuite_data.py --res)
RES = 64


def pretrain_section() -> dict:
    """recipes/own_data.yaml's ``pretrain`` section (the shipped `curate fit` configuration) with
    the benchmark's step budgets."""
    pre = copy.deepcopy(yaml.safe_load((REPO / "recipes" / "own_data.yaml").read_text())["pretrain"])
    pre["vae"]["steps"], pre["video"]["steps"] = VAE_STEPS, VIDEO_STEPS
    if VAE_MOTION_WEIGHT is not None:
        pre["vae"]["motion_weight"] = VAE_MOTION_WEIGHT
    if VAE_DIM is not None:
        pre["vae"]["arch"] = {"dim": VAE_DIM, "dec_dim": VAE_DIM}
    return pre


def demo_model_sections() -> tuple[dict, dict, dict]:
    """(model, train, encode) of recipes/demo_model.yaml: the best CPU WVM configuration."""
    r = yaml.safe_load((REPO / "recipes" / "demo_model.yaml").read_text())
    model = copy.deepcopy(r["model"])
    model["vae_path"] = str(REPO / model["vae_path"])
    return model, dict(r["train"]), dict(r["encode"])


def column_sections(col: str, seed: int, out: Path) -> tuple[dict, dict, dict]:
    """(model, train, encode) recipe sections of a column."""
    model, train, encode = demo_model_sections()
    # compile off: its one-off 1-2 min (far more on a loaded box) is a large share of a short budget; same math
    train = {**train, "steps": WVM_STEPS, "checkpoint_every": 500, "val_every": 0, "compile": False}
    if col == "cnn":
        return ({"preset": "cnn-baseline", "text": model["text"]},
                {"steps": CNN_STEPS, "batch_size": 16, "lr": 1e-3, "warmup_steps": 100, "checkpoint_every": 500,
                 "threads": 2, "weight_decay": 1e-4, "ema_decay": 0.999},
                {k: encode[k] for k in ("rewind_ratio", "plateau_ratio")})
    encode = {**encode, **ENCODE_OVERRIDES}
    if col == "wvm-demo":
        return model, train, encode
    pre = out / "pretrain" / f"s{seed}" / "pretrain"
    if col in SCRATCH:
        model = {**model, "vae_path": str(pre / "vae"), "lam": 1.0}
        if col in PIXELS:  # + the anchor frame's pixels as value tokens (model.arch.value_pixels)
            model["arch"] = {**(model.get("arch") or {}), "value_pixels": True,
                             **({"value_video_dropout": 0.25} if col == "pixels-vdrop" else {})}
        return model, train, encode
    model = {**model, "vae_path": str(pre / "vae"), "wan_dir": str(pre / "video"), "video_init": "wan", "lam": 1.0,
             "prefix_p": 0.5}
    if col == "no-video-loss":
        model["lam"] = 0.0
    elif col == "frozen":
        model["freeze_video"] = True
    elif col == "p0":
        model["prefix_p"] = 0.0
    elif col == "p1":
        model["prefix_p"] = 1.0
    elif col == "hl-gauss":
        model["head"] = "hlgauss"
    return model, train, encode


def source(data: Path, pool: str, task: str, max_episodes: int | None = None) -> dict:
    s = {"name": f"{pool}_{task}", "format": "lerobot", "path": str(data / pool / task), "fps": 10,
         "embodiment": "panda", "action_chunk": 10, "holdout": {"rule": "none"}}
    if max_episodes:
        s["max_episodes"] = int(max_episodes)
    return s


# ----------------------------------------------------------------------------- CLI driving
class Runner:
    def __init__(self, cli: str, log_path: Path, dry: bool = False):
        self.cli, self.log_path, self.dry = shlex.split(cli), log_path, dry

    def has(self, *words: str) -> bool:
        p = subprocess.run(self.cli + list(words) + ["--help"], capture_output=True, text=True)
        return p.returncode == 0

    def __call__(self, *args: str, done: Path | None = None) -> dict:
        """Run one curate command (skipped when ``done`` exists) → {wall_s, cpu_s} (cpu_s: user +
        system time of the command and its children, e.g. Ray workers it waited for)."""
        if done is not None and done.exists():
            return {"wall_s": 0.0, "cpu_s": 0.0, "skipped": True}
        cmd = self.cli + [str(a) for a in args]
        line = " ".join(shlex.quote(c) for c in cmd)
        print(f"$ {line}", file=sys.stderr, flush=True)
        if self.dry:
            return {"wall_s": 0.0, "cpu_s": 0.0}
        t0, r0 = time.monotonic(), resource.getrusage(resource.RUSAGE_CHILDREN)
        with open(self.log_path, "a") as f:
            f.write(f"\n$ {line}\n")
            f.flush()
            p = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
        if p.returncode:
            raise RuntimeError(f"failed ({p.returncode}): {line}; log {self.log_path}")
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        return {"wall_s": round(time.monotonic() - t0, 1),
                "cpu_s": round(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime, 1)}


def write_recipe(path: Path, recipe: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    return path


def eval_annotations(data: Path, tasks, out: Path) -> Path:
    """One annotations file for the evaluation sources (dataset = source name)."""
    rows = []
    for t in tasks:
        rows += [json.loads(x) for x in (data / "eval" / f"{t}.annotations.jsonl").read_text().splitlines() if x]
    p = out / f"eval_{'_'.join(tasks)}.annotations.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return p


def eval_ingest(run: Runner, data: Path, out: Path, tasks) -> Path:
    """The shared evaluation ingest (every task's held-out episodes, frames only)."""
    d = out / f"eval_ingest_{'_'.join(tasks)}"
    r = {"output": str(d), "seed": 0, "resolution": [RES, RES], "sources": [source(data, "eval", t) for t in tasks]}
    rp = write_recipe(d / "recipe.yaml", r)
    run("ingest", rp, "--no-encode", done=d / "ingest" / "episodes.parquet")
    return d / "ingest"


def pretrain(run: Runner, data: Path, out: Path, seed: int, k: int, tasks, video: bool = True) -> dict:
    """World-model pretraining (VAE, then video stream unless ``video`` is false: ``scratch`` needs
    only the VAE) on the unlabeled pool + the value pool, once per seed; {'seconds': {...}} or
    {'skipped': reason}."""
    if not run.has("pretrain", "video"):
        return {"skipped": "this curate has no `curate pretrain` (issue 16 items 1-2 not merged yet)"}
    d = out / "pretrain" / f"s{seed}"
    model, train, encode = demo_model_sections()
    model = {k_: v for k_, v in model.items() if k_ not in ("vae_path",)}
    srcs = [{**source(data, "pretrain", t), "role": "pretrain"} for t in tasks]
    srcs += [{**source(data, "value", t, k), "role": "pretrain"} for t in tasks]
    r = {"output": str(d), "seed": seed, "resolution": [RES, RES], "sources": srcs, "encode": encode,
         "model": {**model, "lam": 1.0}, "train": train, "pretrain": pretrain_section()}
    rp = write_recipe(d / "recipe.yaml", r)
    secs = {"ingest": run("ingest", rp, "--no-encode", done=d / "ingest" / "episodes.parquet")}
    secs["pretrain_vae"] = run("pretrain", "vae", rp, done=d / "pretrain" / "vae" / "config.json")
    if video:
        secs["pretrain_video"] = run("pretrain", "video", rp, done=d / "pretrain" / "video" / "config.json")
    return {"seconds": secs, "dir": str(d / "pretrain")}


def value_run(run: Runner, col: str, name: str, data: Path, out: Path, seed: int, value_sources: list[dict],
              eval_ing: Path, ann: Path, held: str | None = None, pre_seed: int | None = None) -> dict:
    d = out / "runs" / col / name
    model, train, encode = column_sections(col, seed if pre_seed is None else pre_seed, out)
    r = {"output": str(d), "seed": seed, "resolution": [RES, RES], "sources": value_sources,
         "encode": encode, "model": model, "train": train,
         "score": {"checkpoint": str(d / "train" / "final"), "ingest": str(eval_ing),
                   **({"datasets": [f"eval_{held}"]} if held else {})}}
    secs = {}
    if col in DOMAIN:  # one ingest + encode per (seed, setting) for every column on the domain VAE
        # windows that store their anchor frame (the pixels column) are another encode
        shared = out / "runs" / ("_domain_pix" if col in PIXELS else "_domain") / name
        rs = write_recipe(shared / "recipe.yaml", {**r, "output": str(shared), "score": {}})
        secs["ingest"] = run("ingest", rs, done=shared / "encode" / "_manifest.json")
        r["train"] = {**train, "encode_dir": str(shared / "encode"), "ingest_dir": str(shared / "ingest")}
        rp = write_recipe(d / "recipe.yaml", r)
    else:
        rp = write_recipe(d / "recipe.yaml", r)
        ing = ["ingest", rp] + (["--no-encode"] if col == "cnn" else [])
        secs["ingest"] = run(*ing, done=d / ("ingest" if col == "cnn" else "encode") / "_manifest.json")
    secs["train"] = run("train", rp, done=d / "train" / "final" / "model.safetensors")
    secs["score"] = run("score", rp, done=d / "quality" / "values.parquet")
    secs["bench"] = run("bench", "--values", d / "quality" / "values.parquet", "--annotations", ann,
                        "--baseline", "linear", "--out", d / "bench", done=d / "bench" / "metrics.json")
    return {"dir": str(d), "seconds": secs, **train_time(d)}


def train_time(d: Path) -> dict:
    """Measured value-step time from the training log (the last row's elapsed_s)."""
    p = d / "train" / "log.jsonl"
    if not p.exists():
        return {}
    rows = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
    return {"train_steps": rows[-1]["step"], "train_elapsed_s": rows[-1]["elapsed_s"]} if rows else {}


# ----------------------------------------------------------------------------- results
def per_trajectory(d: Path, method: str = "model") -> dict:
    """{(dataset, episode_index, metric): value} of one bench folder."""
    import pyarrow.parquet as pq

    t = pq.read_table(Path(d) / "bench" / "per_trajectory.parquet").to_pylist()
    return {(x["dataset"], x["episode_index"], x["metric"]): (math.nan if x["value"] is None else x["value"])
            for x in t if x["method"] == method}


def paired(a: dict, b: dict) -> dict:
    """Model a minus model b per metric over the shared (run, trajectory) keys, bootstrap CI."""
    from curate.value.metrics import LOWER_IS_BETTER, paired_difference

    out = {}
    for m in METRICS:
        keys = sorted(k for k in a if k[-1] == m and k in b)
        if keys:
            out[m] = paired_difference([a[k] for k in keys], [b[k] for k in keys], m in LOWER_IS_BETTER)
    return out


def base_setting(setting: str) -> str:
    """The setting without the WVM window-density suffix (_w<stride>, _c<copies>): the cnn runs once per base."""
    return re.sub(r"(_w\d+)?(_c\d+)?$", "", setting)


def summarize_runs(runs: list[dict]) -> dict:
    """Per (column, setting): mean/std over seeds of each metric's Average and per task, and the
    pooled per-trajectory scores (keyed by seed) for pairing."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["column"], r["setting"]), []).append(r)
    out = {}
    for (col, setting), rs in groups.items():
        cell = {"seeds": [r["seed"] for r in rs], "metrics": {}, "per_task": {},
                "train_elapsed_s": [r.get("train_elapsed_s") for r in rs], "train_steps": [r.get("train_steps") for r in rs],
                "train_cpu_s": [(r.get("seconds") or {}).get("train", {}).get("cpu_s") for r in rs]}
        for m in METRICS:
            xs = [r["metrics"][m]["Average"] for r in rs if r["metrics"].get(m)]
            xs = [x for x in xs if x is not None]
            cell["metrics"][m] = {"mean": float(np.mean(xs)) if xs else None,
                                  "std": float(np.std(xs, ddof=1)) if len(xs) > 1 else None, "n_seeds": len(xs)}
            tasks = sorted({t for r in rs for t in r["metrics"].get(m, {}) if t != "Average"})
            cell["per_task"][m] = {t: float(np.mean([r["metrics"][m][t] for r in rs if r["metrics"][m].get(t) is not None]))
                                   for t in tasks}
        out[f"{col}|{setting}"] = cell
    return out


def bench_metrics(d: Path, method: str = "model") -> dict:
    rep = json.loads((Path(d) / "bench" / "metrics.json").read_text())
    return {m: {ds: c["mean"] for ds, c in rep["tables"][m][method].items()} for m in METRICS if m in rep["tables"]}


def fmt(x, d=3, sign=False):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:+.{d}f}" if sign else f"{x:.{d}f}"


def render(results: dict) -> str:
    lines = ["| column | setting | seeds | " + " | ".join(LABEL[m] for m in METRICS)
             + " | value-step budget | measured train time |", "|---" * 8 + "|"]
    for key, c in results["summary"].items():
        col, setting = key.split("|")
        cells = []
        for m in METRICS:
            s = c["metrics"][m]
            cells.append(fmt(s["mean"]) + (f" ± {s['std']:.3f}" if s["std"] is not None else ""))
        t = [x for x in c["train_elapsed_s"] if x]
        cpu = [x for x in c.get("train_cpu_s", []) if x]
        tt = (f"{np.mean(t) / 60:.1f} min wall" + (f", {np.mean(cpu) / 60:.1f} min CPU" if cpu else "")
              + f" ({c['train_steps'][0]} steps)") if t else "–"
        budget = f"≤ {BUDGET_MIN[col]} min" if col in BUDGET_MIN else "none"
        lines.append(f"| {col} | {setting} | {','.join(map(str, c['seeds']))} | " + " | ".join(cells)
                     + f" | {budget} | {tt} |")
    lines += ["", "Per task (mean over seeds):", "",
              "| column | setting | metric | " + " | ".join(TASKS) + " |", "|---" * (3 + len(TASKS)) + "|"]
    for key, c in results["summary"].items():
        col, setting = key.split("|")
        for m in METRICS:
            pt = {t.split("_", 1)[-1]: v for t, v in c["per_task"][m].items()}
            lines.append(f"| {col} | {setting} | {LABEL[m]} | " + " | ".join(fmt(pt.get(t)) for t in TASKS) + " |")
    lines += ["", "Paired differences (column minus reference, mean over the evaluation trajectories pooled "
              "over seeds and tasks, 95 % bootstrap CI; wins = trajectories where the column is better):", "",
              "| column | setting | vs | " + " | ".join(LABEL[m] for m in METRICS) + " |", "|---" * 6 + "|"]
    for p in results["paired"]:
        cells = []
        for m in METRICS:
            s = p["diff"].get(m)
            if not s or s["mean"] is None:
                cells.append("–")
                continue
            within = s["lo"] <= 0 <= s["hi"]
            cells.append(f"{s['mean']:+.3f} [{s['lo']:+.3f}, {s['hi']:+.3f}] ({s['wins']}/{s['n']})"
                         + (" *within noise*" if within else ""))
        lines.append(f"| {p['column']} | {p['setting']} | {p['vs']} | " + " | ".join(cells) + " |")
    if results.get("skipped"):
        lines += ["", "Skipped:"] + [f"* {k}: {v}" for k, v in results["skipped"].items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    global CNN_STEPS, WVM_STEPS, VAE_STEPS, VIDEO_STEPS, RES, VAE_MOTION_WEIGHT, VAE_DIM
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("out/robosuite"))
    ap.add_argument("--out", type=Path, default=REPO / "out" / "world_prior")
    ap.add_argument("--columns", nargs="+", default=list(COLUMNS), choices=COLUMNS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--k", nargs="+", type=int, default=[30], help="value-training experts per task")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--transfer", action="store_true", help="also the cross-task transfer runs (0 and 10 experts)")
    ap.add_argument("--transfer-held", nargs="+", default=None, choices=TASKS,
                    help="the held-out tasks of the transfer runs (default every task of --tasks)")
    ap.add_argument("--no-k-runs", action="store_true", help="only the transfer runs (with --transfer)")
    ap.add_argument("--cnn-steps", type=int, default=None, help=f"cnn-baseline steps (default {CNN_STEPS})")
    ap.add_argument("--wvm-steps", type=int, default=None, help=f"WVM steps (default {WVM_STEPS})")
    ap.add_argument("--vae-steps", type=int, default=VAE_STEPS, help="curate pretrain vae steps")
    ap.add_argument("--video-steps", type=int, default=VIDEO_STEPS, help="curate pretrain video steps")
    ap.add_argument("--vae-motion-weight", type=float, default=None,
                    help="the domain VAE's motion_weight (0 = plain reconstruction; default own_data.yaml's)")
    ap.add_argument("--vae-dim", type=int, default=None,
                    help="the domain VAE's base width, encoder and decoder (default the preset's; cost ~ width^2)")
    ap.add_argument("--pretrain-seed", type=int, default=None,
                    help="pretrain the world model once with this seed and share it across value seeds "
                         "(default: once per value seed)")
    ap.add_argument("--window-stride", type=int, default=None,
                    help="encode.window_stride of the WVM columns (default: the demo recipe's); names the setting")
    ap.add_argument("--copies", type=int, default=None,
                    help="encode.copies of the WVM columns (augmented passes, encode.shift px); names the setting")
    ap.add_argument("--res", type=int, default=RES,
                    help="frame size in px (the data's: robosuite_data.py --res); other than 64 names the setting")
    ap.add_argument("--curate-cli", default=f"{sys.executable} -m curate.cli")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--no-report", action="store_true",
                    help="run and record, no tables (for several harness processes on one --out; a last run "
                         "without it, all steps done, writes results.md)")
    a = ap.parse_args(argv)
    RES = a.res
    pools = a.data / "pools.json"
    if pools.exists():  # robosuite_data.py records the frame size it rendered at
        data_res = {v["sizes"]["res"] for v in json.loads(pools.read_text()).values()}
        if data_res != {RES}:
            ap.error(f"--res {RES} but {pools} was rendered at {sorted(data_res)} px")
    suffix = f"_r{RES}" if RES != 64 else ""
    if a.window_stride:
        ENCODE_OVERRIDES["window_stride"], suffix = a.window_stride, f"_w{a.window_stride}"
    if a.copies:
        ENCODE_OVERRIDES["copies"], suffix = a.copies, suffix + f"_c{a.copies}"
    CNN_STEPS, WVM_STEPS = a.cnn_steps or CNN_STEPS, a.wvm_steps or WVM_STEPS
    VAE_STEPS, VIDEO_STEPS, VAE_MOTION_WEIGHT, VAE_DIM = a.vae_steps, a.video_steps, a.vae_motion_weight, a.vae_dim
    a.out.mkdir(parents=True, exist_ok=True)
    run = Runner(a.curate_cli, a.out / "commands.log", a.dry_run)
    res_path = a.out / "results.json"
    prev = json.loads(res_path.read_text()) if res_path.exists() else {"runs": []}
    runs = {(r["column"], r["setting"], r["seed"]): r for r in prev["runs"] if r.get("method") != "linear"}
    skipped: dict = dict(prev.get("skipped") or {})
    eval_ing = eval_ingest(run, a.data, a.out, a.tasks)
    ann_all = eval_annotations(a.data, a.tasks, a.out)
    settings = [] if a.no_k_runs else [(f"k{k}{suffix}", [source(a.data, "value", t, k) for t in a.tasks], ann_all, None)
                                       for k in a.k]
    if a.transfer:
        for held in a.transfer_held or a.tasks:
            others = [t for t in a.tasks if t != held]
            ann = eval_annotations(a.data, [held], a.out)
            for n in (0, 10):
                srcs = [source(a.data, "value", t, a.k[0]) for t in others] + (
                    [source(a.data, "value", held, n)] if n else [])
                settings.append((f"xfer_{held}_k{a.k[0]}_n{n}{suffix}", srcs, ann, held))
    for col in a.columns:
        for seed in a.seeds:
            for setting, srcs, ann, held in settings:
                if col == "cnn":  # no VAE windows: one run per base setting
                    setting = base_setting(setting)
                key = (col, setting, seed)
                name = f"{setting}_s{seed}"
                if col in DOMAIN:
                    pre = pretrain(run, a.data, a.out, seed if a.pretrain_seed is None else a.pretrain_seed,
                                   a.k[0], a.tasks, video=col not in SCRATCH)
                    if "skipped" in pre:
                        skipped[col] = pre["skipped"]
                        print(f"[world_prior] {col}: skipped: {pre['skipped']}", file=sys.stderr)
                        break
                if col == "linear":
                    # the linear baseline is scored by every bench; its own row comes from the cnn/wvm benches
                    continue
                t0 = time.monotonic()
                info = value_run(run, col, name, a.data, a.out, seed, srcs, eval_ing, ann, held, a.pretrain_seed)
                if a.dry_run:
                    continue
                d = Path(info["dir"])
                # re-read: another harness process (other columns, same --out) may have added runs
                cur = json.loads(res_path.read_text()) if res_path.exists() else {"runs": []}
                runs.update({(r["column"], r["setting"], r["seed"]): r for r in cur["runs"] if r.get("method") != "linear"})
                old = runs.get(key)
                if old and all(v.get("skipped") for v in info["seconds"].values()):
                    info["seconds"] = old.get("seconds", info["seconds"])  # nothing reran: keep the measured times
                runs[key] = {"column": col, "setting": setting, "seed": seed, **info,
                             "metrics": bench_metrics(d), "linear": bench_metrics(d, "linear"),
                             "wall_s": old.get("wall_s") if old and "wall_s" in old and all(
                                 v.get("skipped") for v in info["seconds"].values()) else round(time.monotonic() - t0, 1)}
                res_path.write_text(json.dumps({"runs": [r for r in runs.values() if r.get("method") != "linear"],
                                                "skipped": skipped}, indent=1, default=str))
    if a.dry_run or a.no_report:
        return 0
    cur = json.loads(res_path.read_text()) if res_path.exists() else {"runs": []}
    runs.update({(r["column"], r["setting"], r["seed"]): r for r in cur["runs"] if r.get("method") != "linear"})
    all_runs = list(runs.values())
    if "linear" in a.columns:  # the linear rows: from any bench of the same setting (same trajectories)
        for r in list(all_runs):
            lk = ("linear", r["setting"], r["seed"])
            if lk not in runs:
                runs[lk] = {"column": "linear", "setting": r["setting"], "seed": r["seed"], "dir": r["dir"],
                            "metrics": r["linear"], "method": "linear"}
        all_runs = list(runs.values())
    pairs = []
    for key, r in runs.items():
        col, setting, _ = key
        if col == "linear":
            continue
        for vs in ("cnn", "linear"):
            if vs == col:
                continue
            a_sc, b_sc = {}, {}
            for (c2, s2, sd), r2 in runs.items():
                if c2 == col and s2 == setting:
                    ref = runs.get((vs, base_setting(setting), sd)) if vs == "cnn" else r2
                    if ref is None:
                        continue
                    a_sc.update({(sd, *k): v for k, v in per_trajectory(Path(r2["dir"])).items()})
                    b_sc.update({(sd, *k): v for k, v in per_trajectory(
                        Path(ref["dir"]), "model" if vs == "cnn" else "linear").items()})
            if a_sc and b_sc:
                pairs.append({"column": col, "setting": setting, "vs": vs, "diff": paired(a_sc, b_sc)})
    uniq = {(p["column"], p["setting"], p["vs"]): p for p in pairs}
    results = {"runs": all_runs, "summary": summarize_runs(all_runs), "paired": list(uniq.values()),
               "skipped": skipped, "budgets_min": BUDGET_MIN, "cnn_steps": CNN_STEPS, "wvm_steps": WVM_STEPS,
               "pretrain": pretrain_section(), "pretrain_seed": a.pretrain_seed, "data": str(a.data)}
    res_path.write_text(json.dumps(results, indent=1, default=str))
    md = render(results)
    (a.out / "results.md").write_text("# World-prior benchmark\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
