"""Quality bar of a small WVM trained on CPU on the embedded synthetic data (issue 5).

    PYTHONPATH=. python benchmarks/train_quality.py [RECIPE] [--steps N] [--skip-train] [--set k=v ...]

1. generates the data the recipe points at if missing (``curate.synth.run_synth``): expert
   episodes only for training (source 0) and expert/hesitation/retry episodes, all held out
   (``pool == 'eval'``), for evaluation (source 1);
2. runs ``curate ingest`` (ingest + pre-encoding) and ``curate train`` in-process;
3. scores every held-out episode with the scoring engine (``curate.value.inference``, via the
   training validation hook) and prints Hesitation-RMSE / Retry-VOC / Expert-VOC next to the
   linear-in-time baseline and the paired WVM − linear difference per metric (bootstrap 95 %
   CI over episodes), with wall times, as JSON (also ``<output>/train/quality.json``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("recipe", nargs="?", default=str(REPO / "recipes" / "demo.yaml"))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--num-cpus", type=int, default=2)
    ap.add_argument("--train-episodes", type=int, default=48, help="expert episodes generated for source 0")
    ap.add_argument("--eval-episodes", type=int, default=24, help="expert/hesitation/retry episodes for source 1")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    import torch

    from curate import recipe as rcp
    from curate.models.checkpoint import load_wvm
    from curate.raycluster import init_ray
    from curate.stage import RunOptions, run_stage
    from curate.stages.encode import EncodeStage, encode_out_dir
    from curate.stages.ingest import IngestStage, ingest_out_dir
    from curate.stages.train import run_train, run_validation, train_config, train_out_dir, validation_episodes
    from curate.synth.generator import run_synth

    ov = list(a.overrides) + ([f"train.steps={a.steps}"] if a.steps else [])
    r = rcp.load(a.recipe, ov)
    times = {}
    for i, src in enumerate(r["sources"][:2]):
        p = Path(src["path"])
        if not (p / "meta" / "info.json").exists():
            t0 = time.time()
            run_synth(p, episodes=a.train_episodes if i == 0 else a.eval_episodes, seed=i, fps=int(src["fps"]),
                      resolution=tuple(r["resolution"][::-1]),
                      types=("expert",) if i == 0 else ("expert", "hesitation", "retry"), codec="libx264")
            times[f"synth_{src['name']}_s"] = round(time.time() - t0, 1)
    windows = None
    if not r["train"].get("encode_dir"):  # else: reuse shards encoded by another run (train.encode_dir/ingest_dir)
        init_ray(num_cpus=a.num_cpus)
        t0 = time.time()
        rep = run_stage(IngestStage(ingest_out_dir(r), r), RunOptions(quiet=True))
        rep2 = run_stage(EncodeStage(encode_out_dir(r), r, ingest_out_dir(r)), RunOptions(quiet=True))
        times["ingest_encode_s"] = round(time.time() - t0, 1)
        windows = rep2.summary.get("windows")
        print(rep.line(), "\n" + rep2.line(), file=sys.stderr)
    out = train_out_dir(r)
    if not a.skip_train:
        t0 = time.time()
        s = run_train(r, overwrite=True)
        times["train_s"] = round(time.time() - t0, 1)
        print(json.dumps(s), file=sys.stderr)
    torch.set_num_threads(int(train_config(r)["threads"] or 1))
    model = load_wvm(out / "final").eval()
    eps = validation_episodes({**r, "train": {**r["train"], "val_max_episodes": 0}})
    t0 = time.time()
    res = run_validation(r, model, out, -1, episodes=eps, stride=a.stride)
    times["eval_s"] = round(time.time() - t0, 1)
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    from curate.value.metrics import LOWER_IS_BETTER, paired_difference

    paired = {}
    for met in res["metrics"]:
        per = [p for p in res["per_episode"] if p["metric"] == met]
        paired[met] = paired_difference([p["value"] for p in per], [p["linear"] for p in per], met in LOWER_IS_BETTER)
    report = {"metrics": res["metrics"], "linear_baseline": res["linear_baseline"], "paired_vs_linear": paired,
              "times": times,
              "train_steps": rows[-1]["step"], "final_loss": rows[-1]["loss"],
              "final_value_loss_avg_last100": sum(x["value_loss"] for x in rows[-100:]) / len(rows[-100:]),
              "windows": windows, "plot": str(out / "loss.png"),
              "model": r["model"], "train": r["train"], "encode": r["encode"], "resolution": r["resolution"],
              "eval_stride": a.stride, "per_episode": res["per_episode"]}
    (out / "quality.json").write_text(json.dumps({**report, "curves": res["curves"]}, indent=1, default=float))
    print(json.dumps({k: v for k, v in report.items() if k != "per_episode"}, indent=1, default=float))


if __name__ == "__main__":
    main()
