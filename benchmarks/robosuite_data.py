"""Robosuite data for the world-prior benchmark (issue 16): the project's scripted oracle
(benchmarks/policy: oracle.py, sim.py) on Panda Lift / PickPlaceCan / Stack, recorded at
10 fps (every other 20 Hz control step) with curate's LeRobot v3.0 writer, and exact
Suboptimal-Value-Bench annotations beside each dataset.

Pools (every seed is a function of (pool, task, episode number), fixed here before any sweep;
``pools.json`` in the output lists each episode's reset seed, behaviour and retry kind):

* ``pretrain/<task>``  unlabeled pretraining pool: expert, hesitation and retry episodes
  (retries alternate missed / dropped grasps); scenes 1_000_000 + ...;
* ``value/<task>``     value-training experts, episodes 0 … K-1 (K ≤ ``--k``); the K ∈ {10, 30, 100}
  subsets are prefixes (episode_index < K); scenes 2_000_000 + ...;
* ``eval/<task>``      held-out evaluation: ``--n-eval`` each of expert, hesitation, retry
  (half missed, half dropped) on new scenes 3_000_000 + ...;
* ``confirm/<task>``   a second evaluation set like ``eval`` on scenes 4_000_000 + ..., made after a
  sweep has chosen a configuration on ``eval``: the figure for the chosen one is measured here;
* ``final/<task>``     a third set like ``eval`` on scenes 5_000_000 + ..., made (2026-12-25) after
  ``confirm`` too had been used to choose a setting: each model scored on it once.

Each dataset folder ``<pool>/<task>`` is a LeRobot v3.0 dataset (``observation.images.agentview``
AV1 video at ``--res`` px, ``observation.state``, ``action`` at 10 fps) with
``<pool>/<task>.annotations.jsonl`` beside it: ``dataset`` (= ``<pool>_<task>``, the source name the
benchmark's recipes use), ``episode_index, type, m, n, T`` (10 fps frames, inclusive [m, n]),
``success, task, retry_kind, scene_seed``. The annotation of a recorded 20 Hz segment [m, n] is
[m // 2, n // 2] on the 10 fps grid, T = the recorded frame count.

Run with robosuite's environment (``.venv-sim``; docs/policy_improvement.md)::

    MUJOCO_GL=osmesa PYTHONPATH=. nice -n 10 .venv-sim/bin/python benchmarks/robosuite_data.py \
        --out out/robosuite --tasks Lift PickPlaceCan Stack
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

TASKS = ("Lift", "PickPlaceCan", "Stack")
POOLS = ("eval", "value", "pretrain", "confirm", "final")  # append only: the index seeds the oracle
EVAL_POOLS = ("eval", "confirm", "final")  # held-out sets: expert, hesitation and retry episodes alike
SCENE_BASE = {"pretrain": 1_000_000, "value": 2_000_000, "eval": 3_000_000, "confirm": 4_000_000,
              "final": 5_000_000}
SUBSAMPLE = 2  # 20 Hz control → 10 fps frames


def plan(pool: str, task: str, k: int, n_eval: int, n_pretrain: int) -> list[dict]:
    """The episode list of one (pool, task): behaviour, retry kind, scene seed, oracle rng seed."""
    if pool == "value":
        modes = [("expert", None)] * k
    elif pool in EVAL_POOLS:
        modes = ([("expert", None)] * n_eval + [("hesitation", None)] * n_eval
                 + [("retry", "missed" if i % 2 == 0 else "dropped") for i in range(n_eval)])
    else:  # pretrain: a third each, retries alternating
        n3 = n_pretrain // 3
        modes = ([("expert", None)] * (n_pretrain - 2 * n3) + [("hesitation", None)] * n3
                 + [("retry", "missed" if i % 2 == 0 else "dropped") for i in range(n3)])
    ti = TASKS.index(task)
    return [{"i": i, "mode": m, "retry_kind": rk, "scene_seed": SCENE_BASE[pool] + 10_000 * ti + 10 * i,
             "rng": [POOLS.index(pool), ti, i]} for i, (m, rk) in enumerate(modes)]


def normal_scheduling() -> None:
    """libsvtav1 switches the encoding thread to SCHED_FIFO (priority 99) when it runs as root,
    which starves every other process on a shared box: put this process back to SCHED_OTHER."""
    import os

    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def run_episode(env, task: str, spec: dict, render, try_: int):
    """One oracle episode at 20 Hz, frames rendered only on the 10 fps grid."""
    from benchmarks.policy import oracle as oracle_mod
    from benchmarks.policy import recorder, sim

    obs = sim.reset_seeded(env, spec["scene_seed"] + try_)
    goal = sim.goal_position(env, task)
    rng = np.random.default_rng(spec["rng"] + [try_])
    orc = oracle_mod.Oracle(task, spec["mode"], rng, goal=goal)
    if spec["retry_kind"] is not None:
        orc.retry_kind = spec["retry_kind"]
    states, actions, frames, held = [], [], [], 0
    for t in range(recorder.ORACLE_HORIZON[task]):
        if t % SUBSAMPLE == 0:
            states.append(sim.state_vector(obs, task, goal))
            frames.append(render())
        a = orc.act(obs)
        if t % SUBSAMPLE == 0:
            actions.append(a.astype(np.float32))
        obs, _, _, _ = env.step(a)
        held = held + 1 if env._check_success() else 0
        if held >= recorder.HOLD_STEPS and orc.phase == "done":
            break
    m, n = orc.segment()
    T = len(frames)
    ok = held >= recorder.HOLD_STEPS
    if spec["mode"] != "expert":
        ok = ok and m is not None and n is not None
        if ok:
            m, n = m // SUBSAMPLE, n // SUBSAMPLE
            ok = 0 < m < n < T - 1
    return ok, {"states": np.stack(states), "actions": np.stack(actions), "frames": np.stack(frames),
                "m": m, "n": n, "T": T, "retry_kind": orc.retry_kind if spec["mode"] == "retry" else None}


def record(out: Path, pool: str, task: str, specs: list[dict], res: int, log=print) -> dict:
    from benchmarks.policy import recorder, sim
    from curate.lerobot.writer import LeRobotV3Writer

    root = out / pool / task
    done = out / pool / f"{task}.done.json"
    if done.exists():
        return json.loads(done.read_text())
    env = sim.make_env(task, horizon=recorder.ORACLE_HORIZON[task] + 10)
    render = sim.FastRenderer(env, res, res)
    writer = LeRobotV3Writer(root, fps=sim.CONTROL_FREQ // SUBSAMPLE, features=recorder.features(),
                             video_keys={recorder.VIDEO_KEY: (res, res)}, robot_type="panda", codec="libsvtav1",
                             overwrite=True)
    instr = sim.TASKS[task][2]
    anns, failed, t0, frames = [], 0, time.perf_counter(), 0
    for spec in specs:
        for try_ in range(5):
            ok, ep = run_episode(env, task, spec, render, try_)
            if ok:
                break
            failed += 1
        else:
            log(f"[{pool}/{task}] episode {spec['i']} ({spec['mode']}): oracle failed 5 times, skipped")
            continue
        writer.add_episode(task=instr, data={"observation.state": ep["states"], "action": ep["actions"]},
                           videos={recorder.VIDEO_KEY: ep["frames"]})
        normal_scheduling()
        frames += ep["T"]
        anns.append({"dataset": f"{pool}_{task}", "episode_index": len(anns), "type": spec["mode"],
                     "m": None if spec["mode"] == "expert" else int(ep["m"]),
                     "n": None if spec["mode"] == "expert" else int(ep["n"]), "T": int(ep["T"]),
                     "success": True, "task": instr, "retry_kind": ep["retry_kind"],
                     "scene_seed": spec["scene_seed"] + try_})
        if len(anns) % 10 == 0:
            log(f"[{pool}/{task}] {len(anns)}/{len(specs)} episodes, {time.perf_counter() - t0:.0f} s")
    writer.finalize()
    normal_scheduling()
    (out / pool / f"{task}.annotations.jsonl").write_text("".join(json.dumps(a) + "\n" for a in anns))
    render.close()
    env.close()
    summary = {"pool": pool, "task": task, "episodes": len(anns), "frames": frames, "oracle_failures": failed,
               "seconds": round(time.perf_counter() - t0, 1), "res": res, "fps": sim.CONTROL_FREQ // SUBSAMPLE,
               "types": {t: sum(a["type"] == t for a in anns) for t in ("expert", "hesitation", "retry")}}
    done.write_text(json.dumps(summary, indent=2))
    log(f"[{pool}/{task}] done: {summary}")
    return summary


def note_pool(doc_path: Path, key: str, entry: dict) -> None:
    """Add one (pool, task) to ``pools.json``: read just before the write, and replaced whole, so runs
    for other pools at the same time keep their entries."""
    from curate import atomic

    doc = json.loads(doc_path.read_text()) if doc_path.exists() else {}
    atomic.write_json(doc_path, {**doc, key: entry})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/robosuite"))
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--pools", nargs="+", default=list(POOLS[:3]), choices=POOLS)
    ap.add_argument("--k", type=int, default=100, help="value-training experts per task")
    ap.add_argument("--n-eval", type=int, default=20, help="evaluation episodes per type per task")
    ap.add_argument("--n-pretrain", type=int, default=60, help="pretraining episodes per task")
    ap.add_argument("--res", type=int, default=64)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    sizes = {"k": a.k, "n_eval": a.n_eval, "n_pretrain": a.n_pretrain, "res": a.res}
    for pool in a.pools:
        for task in a.tasks:
            specs = plan(pool, task, a.k, a.n_eval, a.n_pretrain)
            note_pool(a.out / "pools.json", f"{pool}/{task}", {"sizes": sizes, "episodes": specs})
            record(a.out, pool, task, specs, a.res, log=lambda s: print(s, file=sys.stderr, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
