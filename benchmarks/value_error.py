"""Where a checkpoint's value error comes from, on annotated held-out episodes (issue 5).

    PYTHONPATH=. python benchmarks/value_error.py CHECKPOINT DEMO_OUT [--dataset evalset] [--samples 4]

CHECKPOINT is a ``curate train`` model folder (``<output>/train/final``, encoders beside it);
DEMO_OUT a ``curate demo`` output (its ``ingest/`` and ``data/<dataset>/`` with the
generator's ``annotations.parquet`` and ``progress.parquet``). Every expert and hesitation
episode is scored twice with the scoring engine: chained (what ``curate score`` does) and
teacher-forced (each window's prefix is the true progress of frame t-h). Printed, per mode:

* expert: RMSE of the values against the true progress (absolute error, not ranks);
* hesitation: Hesitation-RMSE split as RMSE² = offset² + spread², where offset is the mean
  error over [m, n] (the level the values sit at) and spread the std of the error there
  (drift or wobble inside the pause), per generator variant (pause / micro-movement);
* the linear-in-time baseline's Hesitation-RMSE.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("demo_out")
    ap.add_argument("--dataset", default="evalset")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--max-episodes", type=int, default=None)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    import polars as pl
    import torch

    from curate.framestore import read_episode
    from curate.models.checkpoint import load_wvm
    from curate.textstore import load_text_encoder, load_vae, read_table
    from curate.value import metrics as M
    from curate.value.inference import EpisodeInput, InferenceConfig, score_episodes

    torch.set_num_threads(1)
    ck, out = Path(a.checkpoint), Path(a.demo_out)
    enc = ck.parent / "encoders"
    model = load_wvm(ck).eval()
    vae, _ = load_vae(enc / "vae")
    table, tenc = read_table(enc / "text"), load_text_encoder(enc / "text_encoder")[0]
    data = out / "data" / a.dataset
    ann = pl.read_parquet(data / "annotations.parquet").filter(pl.col("type").is_in(["expert", "hesitation"]))
    prog = pl.read_parquet(data / "progress.parquet")
    gts = {k[0]: g.sort("frame_index")["progress"].to_numpy() for k, g in prog.group_by("episode_index")}
    cat = {e["episode_index"]: e for e in pl.read_parquet(out / "ingest" / "episodes.parquet").to_dicts()
           if e["dataset"] == a.dataset and e["status"] == "ok"}
    rows = ann.to_dicts()[: a.max_episodes]
    t0 = time.time()
    res = []
    for r in rows:
        e, gt = cat[r["episode_index"]], gts[r["episode_index"]]
        _, frames = read_episode(out / "ingest" / "frames", e["frames_shard"], e["episode_key"])
        if len(frames) != len(gt):
            raise SystemExit(f"{e['episode_key']}: {len(frames)} frames at the scoring fps vs {len(gt)} labels; "
                             "ingest at the source fps")
        text = table.get(e["task_key"])
        if text is None:  # tasks the training text table has not seen: encode them as ingest does
            text = tenc.encode([e["task"]])[0].to(torch.bfloat16).float()
        row = {"type": r["type"], "variant": r.get("variant")}
        for mode in ("chained", "forced"):
            ep = EpisodeInput(e["episode_key"], np.asarray(frames, np.uint8), text,
                              prefix=gt if mode == "forced" else None)
            (sc,) = list(score_episodes(model, vae, [ep], InferenceConfig(samples=a.samples, batch_size=1)))
            err = sc.values - gt
            if r["type"] == "expert":
                row[mode] = {"rmse": float(np.sqrt(np.mean(err ** 2)))}
            else:
                d = err[int(r["m"]): int(r["n"]) + 1]
                row[mode] = {"rmse": float(np.sqrt(np.mean(d ** 2))), "offset": float(d.mean()),
                             "spread": float(d.std())}
        if r["type"] == "hesitation":
            T = len(gt)
            row["linear"] = M.hesitation_rmse(M.linear_baseline(T), int(r["m"]), int(r["n"]), T)
        res.append(row)

    def agg(sel, mode):
        xs = [x[mode] for x in sel]
        o = {"n": len(xs), "rmse": float(np.mean([x["rmse"] for x in xs]))}
        if xs and "offset" in xs[0]:
            o.update(abs_offset=float(np.mean([abs(x["offset"]) for x in xs])),
                     signed_offset=float(np.mean([x["offset"] for x in xs])),
                     spread=float(np.mean([x["spread"] for x in xs])))
        return o

    report = {"checkpoint": str(ck), "episodes": len(res), "seconds": round(time.time() - t0, 1)}
    for typ in ("expert", "hesitation"):
        sel = [x for x in res if x["type"] == typ]
        if not sel:
            continue
        report[typ] = {m: agg(sel, m) for m in ("chained", "forced")}
        if typ == "hesitation":
            report[typ]["linear_rmse"] = float(np.mean([x["linear"] for x in sel]))
            for v in sorted({x["variant"] for x in sel if x["variant"]}):
                sv = [x for x in sel if x["variant"] == v]
                report[typ][f"variant_{v}"] = {"chained": agg(sv, "chained"), "forced": agg(sv, "forced"),
                                               "linear_rmse": float(np.mean([x["linear"] for x in sv]))}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
