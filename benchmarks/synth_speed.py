"""Generation throughput of the embedded synthetic dataset (episodes/s).

    PYTHONPATH=. python benchmarks/synth_speed.py [--episodes 100] [--workers 1] [--res 128]
Target: 100 episodes at 128x128, 10 fps in <= 30 s on 2 cores.
"""
import argparse
import shutil
import tempfile
import time
from pathlib import Path

from curate.synth import run_synth


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--codec", default="libsvtav1")
    a = ap.parse_args()
    td = Path(tempfile.mkdtemp())
    try:
        t = time.perf_counter()
        s = run_synth(td / "ds", episodes=a.episodes, seed=0, resolution=(a.res, a.res), workers=a.workers,
                      codec=a.codec)
        dt = time.perf_counter() - t
        size = sum(p.stat().st_size for p in (td / "ds").rglob("*") if p.is_file())
        print(f"episodes={a.episodes} frames={s['frames']} res={a.res} workers={a.workers} codec={a.codec}")
        print(f"seconds={dt:.2f} episodes_per_s={a.episodes / dt:.2f} frames_per_s={s['frames'] / dt:.1f} "
              f"bytes={size} target_30s={'OK' if (dt <= 30 * a.episodes / 100) else 'SLOW'}")
    finally:
        shutil.rmtree(td, ignore_errors=True)


if __name__ == "__main__":
    main()
