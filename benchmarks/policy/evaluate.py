"""Closed-loop evaluation of a chunk policy in robosuite: fixed reset seeds (the same initial
states for every variant and training seed), the policy predicts H actions and executes the
first ``exec_steps`` open loop, success = ``env._check_success()`` at any step within the
horizon.  No rendering."""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from . import sim

EVAL_HORIZON = {"Lift": 150, "PickPlaceCan": 300}
EVAL_SEED0 = 1_000_000


def rollout(env, task: str, policy, seed: int, horizon: int, exec_steps: int = 5,
            diag: dict | None = None) -> tuple[bool, int]:
    """One episode; ``diag`` (if given) receives the failure mode: reach (eef never within
    3 cm of the object), lift (reached, object never raised 1 cm), carry (raised but not
    solved in time), and the number of gripper open/close switches."""
    obs = sim.reset_seeded(env, seed)
    goal = sim.goal_position(env, task)
    z0 = sim.object_pose(obs, task)[0][2]
    min_d, max_lift, switches, last_g = np.inf, 0.0, 0, None
    t, ok = 0, False
    while t < horizon and not ok:
        chunk = policy.act_chunk(sim.state_vector(obs, task, goal))
        for a in chunk[:exec_steps]:
            a = np.clip(a, -1, 1)
            a[6] = 1.0 if a[6] > 0 else -1.0
            switches += int(last_g is not None and a[6] != last_g)
            last_g = a[6]
            obs, _, _, _ = env.step(a)
            t += 1
            op = sim.object_pose(obs, task)[0]
            min_d = min(min_d, float(np.linalg.norm(op - obs["robot0_eef_pos"])))
            max_lift = max(max_lift, float(op[2] - z0))
            if env._check_success():
                ok = True
                break
            if t >= horizon:
                break
    if diag is not None:
        diag["mode"] = "success" if ok else ("reach" if min_d > 0.03 else ("lift" if max_lift < 0.01 else "carry"))
        diag["gripper_switches"] = switches
    return ok, t


def evaluate(env, task: str, policy, episodes: int, exec_steps: int = 5, horizon: int | None = None) -> dict:
    torch.set_num_threads(1)
    horizon = horizon or EVAL_HORIZON[task]
    t0 = time.perf_counter()
    succ, steps, lens, modes, sw = [], 0, [], {}, []
    for i in range(episodes):
        diag = {}
        ok, n = rollout(env, task, policy, EVAL_SEED0 + i, horizon, exec_steps, diag)
        modes[diag["mode"]] = modes.get(diag["mode"], 0) + 1
        sw.append(diag["gripper_switches"])
        succ.append(ok)
        steps += n
        if ok:
            lens.append(n)
    dt = time.perf_counter() - t0
    return {"success_rate": float(np.mean(succ)), "successes": int(np.sum(succ)), "episodes": episodes,
            "mean_success_steps": float(np.mean(lens)) if lens else None, "horizon": horizon,
            "outcomes": modes, "mean_gripper_switches": float(np.mean(sw)),
            "steps": int(steps), "eval_s": round(dt, 2), "steps_per_s": round(steps / max(dt, 1e-9), 1)}


def mean_ci(xs, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and a Student-t confidence interval over training seeds."""
    xs = np.asarray(xs, np.float64)
    m = float(xs.mean())
    if len(xs) < 2:
        return m, m, m
    tcrit = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}.get(len(xs), 1.96)
    half = tcrit * xs.std(ddof=1) / math.sqrt(len(xs))
    return m, m - half, m + half
