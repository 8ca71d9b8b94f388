"""Baselines on a generated Suboptimal-Value-Bench set (default 90 episodes, 30 per type).

    PYTHONPATH=. python benchmarks/synth_bench.py [--episodes 90] [--seed 0] [--out DIR] [--group-by dataset|family]
Prints the paper-layout tables for the linear-in-time and motion-energy baselines and the
generation/bench timings; with --out keeps the dataset and the bench outputs (plots) there.
"""
import argparse
import shutil
import tempfile
import time
from pathlib import Path

from curate.stages.bench import run_bench
from curate.synth import run_synth


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--out", default=None)
    ap.add_argument("--group-by", default="dataset")
    a = ap.parse_args()
    base = Path(a.out) if a.out else Path(tempfile.mkdtemp())
    try:
        ds = base / "synth"
        t = time.perf_counter()
        s = run_synth(ds, episodes=a.episodes, seed=a.seed, resolution=(a.res, a.res), overwrite=True)
        tg = time.perf_counter() - t
        t = time.perf_counter()
        run_bench(None, ds / "annotations.parquet", base / "bench", baselines=("linear", "motion"),
                  dataset_root=ds, group_by=a.group_by)
        tb = time.perf_counter() - t
        print(f"generated {s['episodes']} episodes ({s['types']}), {s['frames']} frames in {tg:.1f}s; bench {tb:.1f}s")
        if a.out:
            print(f"outputs in {base / 'bench'}")
    finally:
        if not a.out:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
