"""Embedded synthetic robot data: procedural pick-and-place / push / stack episodes with exact
progress labels and the Suboptimal-Value-Bench behaviours (expert, hesitation, retry, failure).

Every episode follows a task *plan*: a polyline of waypoints (fingertip x, fingertip y, gripper
opening g in [0, 1]).  Its normalised path length s in [0, 1] (xy distance + 0.15 * |dg|) is the
state-based progress.  A behaviour is a curve s(t):

* expert      s(t) = t / (T-1)
* hesitation  the paper's ground truth: a plateau on [m, n]; the arm pauses or makes small
              task-irrelevant movements (a zero-ended sinusoidal offset) there
* retry       the paper's ground truth: s rises to v_m, then the arm runs the plan *backwards*
              on [m, n] (release + retract, progress falls to v_n), then re-attempts.  The first
              attempt fails: either the gripper is misaligned and closes on nothing ("miss"), or
              the object slips out of the lifted gripper at m and falls back ("drop")
* failure     two failed attempts, never completes (success = False)

So progress.parquet equals gt_curve(type, m, n, T) for expert/hesitation/retry, by construction,
and the frames show it (arm, gripper and object poses are rendered from the same state).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import outputs
from ..lerobot.writer import LeRobotV3Writer
from ..value.labels import gt_curve
from .scene import Scene, random_scene

GRIP_W = 0.15        # weight of gripper opening change in the path length
FAMILIES = ("pick_place", "push", "stack")
TYPES = ("expert", "hesitation", "retry", "failure")
VIDEO_KEY = "observation.images.front"
STATE_NAMES = ["q_shoulder", "q_elbow", "q_wrist", "gripper_open", "object_x", "object_y", "object_angle",
               "ee_x", "ee_y"]
ACTION_NAMES = ["dq_shoulder", "dq_elbow", "dq_wrist", "dee_x", "dee_y", "dgripper", "gripper_cmd"]


@dataclass
class Plan:
    pts: np.ndarray          # [K, 3] (x, y, g)
    cum: np.ndarray          # [K] normalised path length at each waypoint
    keys: dict               # named s values

    def at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, 1.0))
        return np.array([np.interp(s, self.cum, self.pts[:, j]) for j in range(3)])


def _plan(points: list[tuple[float, float, float]], names: list[str | None]) -> Plan:
    pts = np.array(points, np.float64)
    d = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1])) + GRIP_W * np.abs(np.diff(pts[:, 2]))
    cum = np.concatenate([[0.0], np.cumsum(d)])
    cum /= cum[-1]
    keys = {nm: float(cum[i]) for i, nm in enumerate(names) if nm}
    return Plan(pts, cum, keys)


def make_plan(sc: Scene, family: str, info: dict) -> Plan:
    side = info["side"]               # +1: the arm works left -> right
    ox, w, h = info["ox"], sc.obj_w, sc.obj_h
    home = (sc.base_x + side * 0.2, 0.40, 1.0)
    hover = max(h + 0.14, 0.22)
    if family in ("pick_place", "stack"):
        top = sc.goal_h  # 0 for a patch, block height for stacking
        carry = max(hover, top + h + 0.12)
        gy = h * 0.5
        gx = sc.goal_x
        pts = [home, (ox, hover, 1.0), (ox, gy, 1.0), (ox, gy, 0.0), (ox, carry, 0.0), (gx, carry, 0.0),
               (gx, top + gy, 0.0), (gx, top + gy, 1.0), (gx, carry, 1.0),
               (0.5 * (gx + home[0]), 0.40, 1.0)]
        names = ["home", "above", "touch", "closed", "lifted", "over_goal", "placed", "opened", "up", "end"]
    elif family == "push":
        clear = w / 2 + 0.03
        cx0 = ox - side * clear
        cx1 = sc.goal_x - side * clear
        py = min(h * 0.45, 0.05)
        pts = [home, (cx0, hover, 1.0), (cx0, hover, 0.0), (cx0, py, 0.0), (cx1, py, 0.0),
               (cx1, hover, 0.0), (0.5 * (cx1 + home[0]), 0.40, 0.3)]
        names = ["home", "above", "closed", "contact", "pushed", "up", "end"]
    else:
        raise ValueError(f"unknown task family {family!r}")
    return _plan(pts, names)


def instruction(family: str, info: dict, rng: np.random.Generator) -> str:
    oc, gc, shp = info["object_color"], info["goal_color"], info["shape"]
    if family == "pick_place":
        verb = ["put", "place", "move"][int(rng.integers(3))]
        return f"{verb} the {oc} {shp} on the {gc} square"
    if family == "push":
        return f"push the {oc} {shp} to the {gc} square"
    return f"stack the {oc} block on the {gc} block"


# --------------------------------------------------------------------------- behaviours
def _grasp_window(plan: Plan, family: str) -> tuple[float, float, float]:
    """(s_engage, lo, hi): where the object gets engaged, and the window for v_m of a failed attempt."""
    k = plan.keys
    if family == "push":
        return k["contact"], k["contact"] + 0.02, k["contact"] + 0.55 * (k["pushed"] - k["contact"])
    return k["touch"], k["closed"] + 0.015, k["lifted"]


def sample_timing(rng: np.random.Generator, type_: str, plan: Plan, family: str,
                  t_range=(30, 80)) -> tuple[int, int | None, int | None]:
    lo_T, hi_T = t_range
    if type_ == "expert":
        return int(rng.integers(lo_T, min(hi_T, 60) + 1)), None, None
    for _ in range(500):
        if type_ == "hesitation":
            x = int(rng.integers(5, 21))
            Teff = int(rng.integers(max(lo_T - 1 - x, 25), max(min(60, hi_T - 1 - x), 26) + 1))
            T = Teff + 1 + x
            v = rng.uniform(0.12, 0.85)
            m = int(round(v * (T - 1 - x)))
            n = m + x
            if 0 < m < n <= T - 3 and lo_T <= T <= hi_T:
                return T, m, n
        else:  # retry / failure
            s_eng, lo, hi = _grasp_window(plan, family)
            x = int(rng.integers(5, 17))
            Tp = int(rng.integers(max(30, lo_T - 2 * x), max(31, min(56, hi_T - 2 * x + 1))))
            T = Tp + 2 * x
            if not lo_T <= T <= hi_T:
                continue
            v = rng.uniform(lo, hi)
            m = int(round(v * Tp))
            n = m + x
            vm = m / Tp
            vn = max(0.0, (m - x) / Tp)
            if type_ == "failure":
                return T, m, n
            if 0 < m < n <= T - 3 and lo <= vm <= hi and vn < s_eng - 0.03:
                return T, m, n
    raise RuntimeError(f"could not sample a {type_} timing")


def progress_curve(type_: str, m, n, T: int, rng: np.random.Generator) -> np.ndarray:
    if type_ in ("expert", "hesitation", "retry"):
        return gt_curve(type_, m, n, T)
    # failure: rise to v_m, fall to v_n on [m, n], rise again to v_m, fall again, never complete
    Tp = T - 2 * (n - m)
    vm, vn = m / Tp, max(0.0, (m - (n - m)) / Tp)
    k = min(T - 2, n + (m - 0))
    k = max(k, n + 1)
    xs = [0, m, n, k, T - 1]
    ys = [0, vm, vn, vm, max(0.0, vm - (T - 1 - k) / Tp)]
    return np.interp(np.arange(T), xs, ys)


@dataclass
class EpisodeSpec:
    index: int
    type: str
    family: str


def render_episode(seed: int, spec: EpisodeSpec, H: int, W: int, t_range=(30, 80)) -> dict:
    """Render one episode; pure function of (seed, spec, H, W)."""
    rng = np.random.default_rng([int(seed), int(spec.index), 7919])
    sc, info = random_scene(rng, H, W, spec.family)
    plan = make_plan(sc, spec.family, info)
    task = instruction(spec.family, info, rng)
    T, m, n = sample_timing(rng, spec.type, plan, spec.family, t_range)
    s = progress_curve(spec.type, m, n, T, rng)
    side = info["side"]
    k = plan.keys
    fam = spec.family
    failing = spec.type in ("retry", "failure")
    variant = None
    if spec.type == "hesitation":
        variant = "pause" if rng.random() < 0.4 else "micro"
    elif failing:
        variant = "miss" if (fam == "push" or rng.random() < 0.5) else "drop"
    amp = rng.uniform(0.012, 0.03)
    freq = int(rng.integers(1, 4))
    hdir = rng.normal(size=2)
    hdir /= np.linalg.norm(hdir) + 1e-9
    miss_dx = -side * sc.obj_w * rng.uniform(1.05, 1.3)   # misalignment of a failed grasp
    engage = k["touch"] if fam != "push" else k["contact"]
    # failed attempts: all of a failure episode; up to n for retry
    fail_until = T if spec.type == "failure" else (n if spec.type == "retry" else -1)
    frames = np.empty((T, H, W, 3), np.uint8)
    state = np.zeros((T, 9), np.float32)
    grip_cmd = np.zeros(T, np.float32)
    obj = np.array([info["ox"], 0.0])
    goal_top = sc.goal_h
    drop_from = None
    for t in range(T):
        st = s[t]
        ex, ey, g = plan.at(st)
        failed_attempt = t <= fail_until
        # task-irrelevant micro-movement while hesitating
        if spec.type == "hesitation" and variant == "micro" and m <= t <= n:
            a = amp * np.sin(np.pi * freq * (t - m) / (n - m))
            ex, ey = ex + a * hdir[0], ey + abs(a * hdir[1])
        # misaligned attempt (miss): offset ramps in on the way to the object, out on the re-approach
        if failing and variant == "miss" and fam != "push":
            ramp = min(1.0, st / max(k["above"], 1e-6))
            if failed_attempt:
                ex += miss_dx * ramp
            else:
                vn = s[n]
                f = np.clip((engage - st) / max(engage - vn, 1e-6), 0.0, 1.0)
                ex += miss_dx * ramp * f
        # object
        behind = False
        if fam in ("pick_place", "stack"):
            miss = failed_attempt and variant == "miss"
            if failed_attempt and variant == "drop" and t >= m:
                if drop_from is None:
                    drop_from = obj.copy()
                fall = min(1.0, ((t - m + 1) / 3.0) ** 2)   # falls back to the table in ~3 frames
                obj = np.array([drop_from[0], drop_from[1] * (1 - fall)])
            elif k["closed"] <= st < k["placed"] and not miss:
                obj = np.array([ex, ey - sc.obj_h * 0.5])
            elif st >= k["placed"] and not failed_attempt:
                obj = np.array([sc.goal_x, goal_top])
            else:
                obj = np.array([info["ox"] if drop_from is None else drop_from[0], 0.0])
        else:  # push
            clear = sc.obj_w / 2 + 0.03
            if failed_attempt:
                behind = k["contact"] <= st + 1e-9 <= k["pushed"] + 1e-9
            elif st >= k["contact"]:
                px = min(st, k["pushed"])
                obj = np.array([plan.at(px)[0] + side * clear, 0.0])
            else:
                obj = np.array([info["ox"], 0.0])
        # gripper opening: 1 open; clamp at the object's width when it is between the fingers
        open_sep, shut_sep = sc.obj_w * 1.6, 0.008
        sep = shut_sep + g * (open_sep - shut_sep)
        tip_lo, tip_hi = ey, ey + sc.finger
        between = abs(ex - obj[0]) < sc.obj_w * 0.5 and tip_lo < obj[1] + sc.obj_h and tip_hi > obj[1] and not behind
        if between and fam != "push":
            sep = max(sep, sc.obj_w * (0.94 + 0.08 * g))   # fingers press in as the grip tightens
        q = sc.ik(ex, ey)
        frames[t] = sc.render(q, sep, (obj[0], obj[1]), arm_behind_object=behind)
        state[t] = (q[0], q[1], q[2], g, obj[0], obj[1], 0.0, ex, ey)
        nxt = plan.at(s[min(t + 1, T - 1)])[2]
        grip_cmd[t] = 1.0 if nxt < 0.5 else -1.0
    action = np.zeros((T, 7), np.float32)
    d = np.diff(state, axis=0)
    action[:-1, 0:3] = d[:, 0:3]
    action[:-1, 3:5] = d[:, 7:9]
    action[:-1, 5] = d[:, 3]
    action[:, 6] = grip_cmd
    return {"index": spec.index, "type": spec.type, "family": fam, "variant": variant, "task": task,
            "T": T, "m": m, "n": n, "success": spec.type != "failure", "progress": s.astype(np.float64),
            "frames": frames, "state": state, "action": action}


def episode_specs(episodes: int, types, families, seed: int) -> list[EpisodeSpec]:
    """Types cycle in the given order (so 90 episodes over 3 types = 30 each); families are drawn."""
    types = tuple(types)
    for t in types:
        if t not in TYPES:
            raise ValueError(f"unknown behaviour type {t!r}; choose from {TYPES}")
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"unknown task family {f!r}; choose from {FAMILIES}")
    rng = np.random.default_rng([int(seed), 104729])
    fams = rng.integers(0, len(families), size=episodes)
    return [EpisodeSpec(i, types[i % len(types)], families[int(fams[i])]) for i in range(episodes)]


def _render_star(args):
    return render_episode(*args)


def run_synth(out: str | os.PathLike, episodes: int = 30, seed: int = 0, fps: int = 10,
              resolution: tuple[int, int] = (128, 128), types=("expert", "hesitation", "retry"),
              families=FAMILIES, codec: str = "libsvtav1", gop: int = 2, workers: int = 1,
              overwrite: bool = False, length_range: tuple[int, int] = (30, 80),
              data_files_size_in_mb: float = 100, video_files_size_in_mb: float = 200) -> dict:
    """Generate ``episodes`` synthetic episodes into a LeRobot v3.0 dataset at ``out``.

    Besides the dataset, ``out`` holds ``annotations.parquet`` (episode_index, type, m, n, T,
    success, task, family, variant) and ``progress.parquet`` (index, episode_index, frame_index,
    progress; ``index`` is the dataset's global frame index).  Episode lengths T lie in
    ``length_range`` (frames at ``fps``; the behaviour timings are sampled in frame units).  ``resolution`` is (height, width).  Deterministic for a seed.  Returns a summary.
    """
    t0 = time.perf_counter()
    if overwrite:  # the writer replaces the folder whole: only an earlier synth output, nothing else in it
        outputs.check_replaceable(Path(out), "synth")
    H, W = int(resolution[0]), int(resolution[1])
    specs = episode_specs(int(episodes), types, tuple(families), seed)
    w = LeRobotV3Writer(out, fps=fps, robot_type="synth_arm",
                        features={"observation.state": {"dtype": "float32", "shape": [9], "names": STATE_NAMES},
                                  "action": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES}},
                        video_keys={VIDEO_KEY: (H, W)}, codec=codec, gop=gop, overwrite=overwrite,
                        data_files_size_in_mb=data_files_size_in_mb, video_files_size_in_mb=video_files_size_in_mb)
    ann, prog = [], {"index": [], "episode_index": [], "frame_index": [], "progress": []}
    try:
        args = [(seed, sp, H, W, tuple(length_range)) for sp in specs]
        if workers and workers > 1:
            import multiprocessing as mp
            ctx = mp.get_context("fork")
            pool = ctx.Pool(int(workers))
            it = pool.imap(_render_star, args, chunksize=2)
        else:
            pool = None
            it = map(_render_star, args)
        for ep in it:
            w.add_episode(ep["task"], {"observation.state": ep["state"], "action": ep["action"]},
                          {VIDEO_KEY: ep["frames"]})
            ann.append({k: ep[k] for k in ("index", "type", "m", "n", "T", "success", "task", "family", "variant")})
            prog["index"] += list(range(len(prog["index"]), len(prog["index"]) + ep["T"]))
            prog["episode_index"] += [ep["index"]] * ep["T"]
            prog["frame_index"] += list(range(ep["T"]))
            prog["progress"] += ep["progress"].tolist()
        if pool is not None:
            pool.close()
            pool.join()
        at = pa.table({
            "episode_index": pa.array([a["index"] for a in ann], pa.int64()),
            "type": pa.array([a["type"] for a in ann], pa.string()),
            "m": pa.array([a["m"] for a in ann], pa.int64()),
            "n": pa.array([a["n"] for a in ann], pa.int64()),
            "T": pa.array([a["T"] for a in ann], pa.int64()),
            "success": pa.array([a["success"] for a in ann], pa.bool_()),
            "task": pa.array([a["task"] for a in ann], pa.string()),
            "family": pa.array([a["family"] for a in ann], pa.string()),
            "variant": pa.array([a["variant"] for a in ann], pa.string()),
        })
        pq.write_table(at, w.staging_dir / "annotations.parquet")
        pt = pa.table({"index": pa.array(prog["index"], pa.int64()),
                       "episode_index": pa.array(prog["episode_index"], pa.int64()),
                       "frame_index": pa.array(prog["frame_index"], pa.int64()),
                       "progress": pa.array(prog["progress"], pa.float64())})
        pq.write_table(pt, w.staging_dir / "progress.parquet")
    except BaseException:
        w.abort()
        raise
    summary = w.finalize()
    outputs.write_listing_manifest(Path(out), {"stage": "synth"})  # what a later --overwrite may replace
    summary.update({"seconds": time.perf_counter() - t0, "annotations": str(Path(out) / "annotations.parquet"),
                    "progress": str(Path(out) / "progress.parquet"),
                    "types": {t: sum(1 for a in ann if a["type"] == t) for t in types}})
    return summary
