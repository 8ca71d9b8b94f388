"""What a checkpoint values a pause at, by where in the episode it starts (issue 16, stop 26).

    PYTHONPATH=. python benchmarks/still_start.py CHECKPOINT INGEST ANNOTATIONS [--episodes 12] [--hold 12]

CHECKPOINT is a ``curate train`` model folder (``<output>/train/final``, encoders beside it);
INGEST an ingest folder and ANNOTATIONS its ``curate bench`` annotations (JSON lines with
dataset, episode_index, type): its expert episodes are used (progress t/(T-1)). For every held
frame a in 0, 1, 2, 3, 6 and each of the first ``--episodes`` episodes, frame a repeated
``--hold`` times is scored as an episode of its own: a pause from the start, whose true value
is a/(T-1) throughout. Printed per a: the mean value over the held frames, that truth, and the
RMSE. A model whose training windows never had frames 0..h-2 as their anchor frame
(``encode.start_windows: false``) reads the first frames held still as a finished task.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
HELD = (0, 1, 2, 3, 6)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("ingest")
    ap.add_argument("annotations")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--hold", type=int, default=12)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    import json

    import pyarrow.parquet as pq
    import torch

    from curate.framestore import iter_catalog_episodes
    from curate.models.checkpoint import load_wvm
    from curate.textstore import load_vae, read_table
    from curate.value.inference import EpisodeInput, InferenceConfig, score_episodes

    torch.set_num_threads(1)
    ck, ing = Path(a.checkpoint), Path(a.ingest)
    model = load_wvm(ck).eval()
    vae, _ = load_vae(ck.parent / "encoders" / "vae")
    table = read_table(ck.parent / "encoders" / "text")
    ann = [json.loads(line) for line in Path(a.annotations).read_text().splitlines() if line.strip()]
    experts = {(r["dataset"], r["episode_index"]) for r in ann if r.get("type") == "expert"}
    rows = [r for r in pq.read_table(ing / "episodes.parquet").to_pylist()
            if r["status"] == "ok" and (r["dataset"], r["episode_index"]) in experts]
    rows = [r for i, r in enumerate(rows) if i % max(1, len(rows) // a.episodes) == 0][: a.episodes]  # spread over tasks
    eps, truth = [], {}
    for r, frames in iter_catalog_episodes(ing, rows):
        for t in HELD:
            key = f"{r['episode_key']}/{t}"
            eps.append(EpisodeInput(key, np.repeat(frames[t:t + 1], a.hold, 0), table[r["task_key"]]))
            truth[key] = (t, t / (len(frames) - 1))
    got = {t: [] for t in HELD}
    for s in score_episodes(model, vae, eps, InferenceConfig()):
        t, v = truth[s.key]
        got[t].append((float(np.mean(s.values)), v, float(np.sqrt(np.mean((s.values - v) ** 2)))))
    print(f"{ck}: {len(rows)} expert episodes, each frame a held {a.hold} frames")
    print("held frame a | mean value | true value | RMSE")
    for t in HELD:
        m = np.array(got[t])
        print(f"{t:12d} | {m[:, 0].mean():10.3f} | {m[:, 1].mean():10.3f} | {m[:, 2].mean():.3f}")


if __name__ == "__main__":
    main()
