"""Closed-loop policy improvement from WVM curation on suboptimal robosuite demonstrations
(paper §5.2, Appendix E), CPU-sized.

Pipeline per task (Lift, PickPlaceCan; Panda, OSC pose):
  1. scripted oracle -> expert set (trains the WVM) and suboptimal set (hesitation + retry),
     recorded as LeRobot v3.0 with curate's writer + annotations.jsonl;
  2. per-frame values of the suboptimal set: ``--value wvm`` (curate train + curate score)
     or ``--value oracle`` (annotation ground truth: a stand-in, labelled
     "oracle progress, not WVM" everywhere it appears);
  3. variants: vanilla | binary (Δ ≥ 0) | top 0.7 | awr (τ = 10, δ = 2), H = 10, each
     written as a LeRobot v3.0 dir + weights/progress sidecars (curate filter, or the
     stand-in filter that writes the same layout);
  4. a state MLP chunk policy (H = 10) trained identically on each variant's directory;
  5. ``--episodes`` rollouts per (variant, task, training seed) from fixed reset seeds;
     success rate, mean and 95 % t-interval over training seeds -> results.json, results.md,
     results.png.  Results are appended to runs.jsonl as they finish; a rerun with the same
     --out resumes (datasets and finished runs are reused).

Run with the simulator environment (robosuite==1.5.2, mujoco==3.3.7, torch) and
PYTHONPATH at the repo root:
  MUJOCO_GL=osmesa PYTHONPATH=. nice -n 19 .venv-sim/bin/python benchmarks/policy_improvement.py --quick
See docs/policy_improvement.md.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks.policy import bc, curation, evaluate, recorder, sim

ORACLE_LABEL = "oracle progress (annotation ground truth), not WVM"


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def measure_costs(task: str, n: int = 100) -> dict:
    env = sim.make_env(task)
    sim.reset_seeded(env, 0)
    for _ in range(5):
        env.step(np.zeros(7))
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(np.zeros(7))
    step_s = (time.perf_counter() - t0) / n
    r = sim.FastRenderer(env, 96, 96)
    r()
    t0 = time.perf_counter()
    for _ in range(n):
        r()
    render_s = (time.perf_counter() - t0) / n
    r.close()
    env.close()
    return {"task": task, "sim_steps_per_s": round(1 / step_s, 1), "render_96_per_s": round(1 / render_s, 1),
            "sim_timestep_s": sim.SIM_TIMESTEP, "control_hz": sim.CONTROL_FREQ}


def modes_for(n: int, kind: str) -> list[str]:
    if kind == "expert":
        return ["expert"] * n
    return ["hesitation" if i % 2 == 0 else "retry" for i in range(n)]


def build_data(out: Path, task: str, args, timings: dict) -> tuple[Path, Path, Path]:
    """(suboptimal set, expert set for the expert-only BC reference, expert set the WVM trains on)."""
    sub, exp = out / "data" / f"{task}_suboptimal", out / "data" / f"{task}_expert"
    wexp = out / "data" / f"{task}_wvm_expert"
    n_w = args.n_wvm_expert if args.value == "wvm" and not args.wvm_checkpoint else 0
    for root, kind, n, seed in ((sub, "suboptimal", args.n_sub, 1), (exp, "expert", args.n_expert, 2),
                                (wexp, "expert", n_w, 3)):
        if n == 0 or (root / "meta/info.json").exists() and recorder.annotations_path(root).exists():
            continue
        t0 = time.perf_counter()
        s = recorder.record(root, task, modes_for(n, kind), seed=seed)
        s["wall_s"] = round(time.perf_counter() - t0, 1)
        timings.setdefault("data", {})[root.name] = s
        log(f"{task}: recorded {kind} ({root.name}): {s}")
    return sub, exp, wexp


def get_values(task: str, sub: Path, wexp: Path, out: Path, args) -> tuple[np.ndarray, str]:
    if args.value == "oracle":
        return curation.oracle_values(sub), ORACLE_LABEL
    t0 = time.perf_counter()
    ck = args.wvm_checkpoint and args.wvm_checkpoint.replace("{task}", task)
    v, _ = curation.wvm_values(task, sub, wexp, out / "wvm" / task, vae_path=args.wvm_vae, steps=args.wvm_steps,
                                checkpoint=ck, log=log)
    log(f"{task}: WVM values in {time.perf_counter() - t0:.0f} s (curate ingest + train + ingest + score)")
    return v, f"WVM (curate train on {args.n_wvm_expert} expert demos, curate score)"


def value_bench(task: str, out: Path) -> dict | None:
    """Suboptimal-Value-Bench of the WVM values on the suboptimal set (``curate bench`` with
    the recorder's annotations, linear-in-time baseline): {metric: {"wvm": x, "linear": y}}."""
    quality = curation.wvm_quality_dir(out / "wvm" / task)
    if not (quality / "values.parquet").exists():
        return None
    dest = out / "wvm" / task / "bench"
    curation.curate_cli("bench", "--values", str(quality), "--annotations",
                        str(recorder.annotations_path(out / "data" / f"{task}_suboptimal")),
                        "--baseline", "linear", "--out", str(dest), "--overwrite")
    tables = json.loads((dest / "metrics.json").read_text())["tables"]
    return {m: {"wvm": t["model"]["Average"]["mean"], "linear": t["linear"]["Average"]["mean"]}
            for m, t in tables.items() if t["model"]["Average"]["n"]}


def seg_stats(sub: Path, values: np.ndarray) -> dict:
    """How the value source ranks the injected segments: mean Δ inside / outside them."""
    fr = curation.read_frames(sub)
    d = curation.frame_deltas(sub, values)
    anns = {a["episode_index"]: a for a in recorder.read_annotations(sub)}
    inside = np.zeros(len(d), bool)
    for i, (e, f) in enumerate(zip(fr["episode_index"], fr["frame_index"])):
        a = anns[int(e)]
        inside[i] = a["m"] is not None and a["m"] <= f <= a["n"]
    return {"delta_in_segments": float(d[inside].mean()), "delta_outside": float(d[~inside].mean()),
            "frac_frames_in_segments": float(inside.mean())}


def load_runs(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summarise(runs: list[dict], tasks, variants, value_label: str, out: Path, meta: dict) -> dict:
    table = []
    for task in tasks:
        for v in variants:
            rs = [r["success_rate"] for r in runs if r["task"] == task and r["variant"] == v]
            if not rs:
                continue
            m, lo, hi = evaluate.mean_ci(rs)
            ls = [r.get("mean_success_steps") for r in runs if r["task"] == task and r["variant"] == v]
            ls = [x for x in ls if x is not None]
            # paired by training seed (same seeds, same 50 initial states): variant - vanilla
            base = {r["seed"]: r["success_rate"] for r in runs if r["task"] == task and r["variant"] == "vanilla"}
            diffs = [r["success_rate"] - base[r["seed"]] for r in runs
                     if r["task"] == task and r["variant"] == v and r["seed"] in base]
            dm, dlo, dhi = evaluate.mean_ci(diffs) if diffs else (None, None, None)
            outc = {}
            for r in runs:
                if r["task"] == task and r["variant"] == v:
                    for k, n in (r.get("outcomes") or {}).items():
                        outc[k] = outc.get(k, 0) + n
            table.append({"task": task, "variant": v, "mean": m, "ci_lo": lo, "ci_hi": hi, "seeds": len(rs),
                          "per_seed": rs, "episodes_per_seed": runs[0]["episodes"],
                          "mean_success_steps": float(np.mean(ls)) if ls else None,
                          "diff_vs_vanilla": dm, "diff_ci": [dlo, dhi], "outcomes": outc})
    res = {"value_source": value_label, "table": table, "runs": runs, **meta}
    (out / "results.json").write_text(json.dumps(res, indent=1))
    names = {"vanilla": "Vanilla BC", "binary": "Filtered BC (binary, Δ≥0)", "top": "Filtered BC (top 70%)",
             "awr": "AWR (τ=10, δ=2)", "expert": "Expert-only BC (reference)"}
    lines = [f"Value source: **{value_label}**", "",
             "| task | variant | success (mean) | 95% CI (t, over seeds) | seeds | per seed | Δ vs vanilla (paired, 95% CI) | steps to success | failures: reach/lift/carry |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        steps = "-" if r["mean_success_steps"] is None else f"{r['mean_success_steps']:.1f}"
        per = ", ".join(f"{x:.2f}" for x in r["per_seed"])
        dv = "-" if r["variant"] == "vanilla" or r["diff_vs_vanilla"] is None else \
            f"{r['diff_vs_vanilla']:+.3f} [{r['diff_ci'][0]:+.3f}, {r['diff_ci'][1]:+.3f}]"
        o = r["outcomes"]
        fails = "-" if not o else f"{o.get('reach', 0)}/{o.get('lift', 0)}/{o.get('carry', 0)}"
        lines.append(f"| {r['task']} | {names[r['variant']]} | {r['mean']:.3f} | [{max(0, r['ci_lo']):.3f}, "
                     f"{min(1, r['ci_hi']):.3f}] | {r['seeds']} | {per} | {dv} | {steps} | {fails} |")
    vb = meta.get("value_bench") or {}
    if any(vb.values()):
        lines += ["", "Value quality on the suboptimal set (`curate bench`, Suboptimal-Value-Bench):", "",
                  "| task | metric | WVM | linear in time |", "|---|---|---|---|"]
        for task, ms in vb.items():
            for m, d in (ms or {}).items():
                lines.append(f"| {task} | {m} | {d['wvm']:.3f} | {d['linear']:.3f} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    plot(table, tasks, variants, value_label, out / "results.png", names)
    return res


def plot(table, tasks, variants, value_label, path, names):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2.2 + 2.2 * len(tasks), 3.4))
    width = 0.8 / len(variants)
    colors = {"vanilla": "#9e9e9e", "binary": "#64b5f6", "top": "#1e88e5", "awr": "#e53935", "expert": "#43a047"}
    for j, v in enumerate(variants):
        xs, ms, err = [], [], [[], []]
        for i, task in enumerate(tasks):
            r = next((r for r in table if r["task"] == task and r["variant"] == v), None)
            if r is None:
                continue
            xs.append(i + (j - (len(variants) - 1) / 2) * width)
            ms.append(100 * r["mean"])
            err[0].append(100 * (r["mean"] - max(0, r["ci_lo"])))
            err[1].append(100 * (min(1, r["ci_hi"]) - r["mean"]))
        ax.bar(xs, ms, width, yerr=err, capsize=3, label=names[v], color=colors[v])
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title(f"BC on suboptimal demos -- values: {value_label}", fontsize=7)
    ax.legend(fontsize=6, loc="upper center", ncols=len(variants), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/policy_improvement")
    p.add_argument("--tasks", nargs="+", default=["Lift", "PickPlaceCan"], choices=list(sim.TASKS))
    p.add_argument("--variants", nargs="+", default=list(curation.VARIANTS), choices=list(curation.VARIANTS) + ["expert"],
                   help="'expert' = BC on the expert set (a reference for what removing every suboptimal "
                        "segment could give; not a curation method)")
    p.add_argument("--value", choices=["wvm", "oracle"], default="wvm",
                   help="value source; 'oracle' = annotation ground truth, a development stand-in")
    p.add_argument("--n-sub", type=int, default=20, help="suboptimal demos per task (half hesitation, half retry)")
    p.add_argument("--n-expert", type=int, default=10, help="expert demos per task (WVM training set)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per variant")
    p.add_argument("--episodes", type=int, default=50, help="evaluation rollouts per (task, variant, seed)")
    p.add_argument("--steps", type=int, default=2000, help="BC gradient steps (same for every variant)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--exec-steps", type=int, default=5, help="actions of each H=10 chunk executed open loop")
    p.add_argument("--filter", choices=["curate", "standin"], default="curate",
                   help="curate: curate ingest + curate filter (real CLI); standin: benchmarks/policy/curation.py writes the same layout")
    p.add_argument("--curate-cli", default=os.environ.get("CURATE_CLI", "curate"),
                   help="how to call the curate CLI (an environment with curate's dependencies), "
                        "e.g. '.venv/bin/python -m curate.cli'")
    p.add_argument("--n-wvm-expert", type=int, default=100,
                   help="--value wvm: expert demos per task that the WVM trains on (a separate set, seed 3)")
    p.add_argument("--wvm-steps", type=int, default=8000, help="--value wvm: curate train steps")
    p.add_argument("--wvm-vae", default=str(curation.WVM_VAE), help="--value wvm: vae-small weights")
    p.add_argument("--wvm-checkpoint", default=None,
                   help="--value wvm: skip training, score with this checkpoint ({task} is replaced)")
    p.add_argument("--summarise-only", action="store_true", help="only rebuild the table/plot from runs.jsonl")
    p.add_argument("--quick", action="store_true", help="smoke run: 6 demos, 2 experts, 1 seed, 3 episodes, 200 steps")
    args = p.parse_args(argv)
    if args.quick:
        args.n_sub, args.n_expert, args.seeds, args.episodes, args.steps = 6, 2, 1, 3, 200
        args.n_wvm_expert, args.wvm_steps = 4, 50
    import shlex

    curation.CURATE = shlex.split(args.curate_cli)
    if args.summarise_only:   # rebuild results.{md,json,png} from runs.jsonl
        out = Path(args.out)
        old = json.loads((out / "results.json").read_text()) if (out / "results.json").exists() else {}
        runs = [r for r in load_runs(out / "runs.jsonl") if r["task"] in args.tasks and r["variant"] in args.variants]
        meta = {k: v for k, v in old.items() if k not in ("value_source", "table", "runs")}
        if not meta.get("value_bench"):  # older results: run the bench once, then it is stored
            meta["value_bench"] = {t: value_bench(t, out) for t in args.tasks}
        summarise(runs, args.tasks, args.variants, runs[0]["value_source"], out, meta)
        print((out / "results.md").read_text())
        return 0

    import torch
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    tpath = out / "timings.json"
    timings = json.loads(tpath.read_text()) if tpath.exists() else {}
    timings.setdefault("costs", {})
    for task in args.tasks:
        if task not in timings["costs"]:
            timings["costs"][task] = measure_costs(task)
            log(f"cost probe: {timings['costs'][task]}")
    runs_path = out / "runs.jsonl"
    runs = load_runs(runs_path)
    value_label, seg, vbench = None, {}, {}
    for task in args.tasks:
        sub, exp, wexp = build_data(out, task, args, timings)
        tpath.write_text(json.dumps(timings, indent=1))
        values, value_label = get_values(task, sub, wexp, out, args)
        seg[task] = seg_stats(sub, values)
        if args.value == "wvm":
            vbench[task] = value_bench(task, out)
            log(f"{task}: value bench {vbench[task]}")
        log(f"{task}: values from {value_label}; {seg[task]}")
        dirs = {}
        quality = None
        t0 = time.perf_counter()
        if args.filter == "curate":
            work = out / "curate" / task
            curation.ingest(sub, work, log=log)
            if args.value == "oracle":   # stand-in tables in curate score's schema
                quality = curation.write_quality(sub, values, work, value_label)
            else:
                quality = curation.wvm_quality_dir(out / "wvm" / task)
        for v in args.variants:
            if v == "expert":
                dirs[v] = exp
                continue
            dest = out / "curated" / f"{task}_{v}"
            s = curation.curate_variant(sub, dest, values, v, quality=quality)
            dirs[v] = Path(s["path"])
            log(f"{task}/{v}: {s}")
        timings.setdefault("curation_s", {})[task] = round(time.perf_counter() - t0, 1)
        env = sim.make_env(task, horizon=evaluate.EVAL_HORIZON[task] + 20)
        for seed in range(args.seeds):
            for v in args.variants:
                if any(r["task"] == task and r["variant"] == v and r["seed"] == seed for r in runs):
                    continue
                data = bc.load_chunks(dirs[v], H=curation.H)
                cfg = bc.TrainConfig(H=curation.H, steps=args.steps, batch=args.batch, seed=seed,
                                     renormalise=(v == "awr"))
                model, tinfo = bc.train_bc(data, cfg)
                ev = evaluate.evaluate(env, task, model, args.episodes, exec_steps=args.exec_steps)
                row = {"task": task, "variant": v, "seed": seed, **ev, **tinfo, "value_source": value_label}
                runs.append(row)
                with runs_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                log(f"{task}/{v}/seed{seed}: success {ev['success_rate']:.2f} "
                    f"(train {tinfo['train_s']}s, eval {ev['eval_s']}s, {ev['steps_per_s']} steps/s)")
        env.close()
    runs = [r for r in runs if r["task"] in args.tasks and r["variant"] in args.variants]
    timings["total_wall_s_this_invocation"] = round(time.perf_counter() - t_all, 1)
    tpath.write_text(json.dumps(timings, indent=1))
    meta = {"config": {k: v for k, v in vars(args).items()}, "segment_deltas": seg, "value_bench": vbench,
            "timings": timings,
            "H": curation.H, "tau": curation.TAU, "clip": curation.CLIP, "top": curation.TOP}
    res = summarise(runs, args.tasks, args.variants, value_label, out, meta)
    log("results:\n" + (out / "results.md").read_text())
    return 0 if res["table"] else 1


if __name__ == "__main__":
    sys.exit(main())
