"""Scoring throughput on CPU: continuous batching vs one episode at a time, and scaling.

    PYTHONPATH=. python benchmarks/score_batching.py [--config wvm-small] [--episodes 8] [--frames 24]

Prints windows/s for
  * one-at-a-time: one episode, one window per model call (batch 1, block 1) — the naive loop;
  * exact:   continuous batching, batch-invariant calls (per-episode blocks of windows);
  * fast:    continuous batching, cross-episode concatenated calls;
each with the VAE window encoding included ("full") and with pre-encoded latents ("model":
the WVM only, as when the window latents come from the encode stage), then the time of
the fast engine for 3 episode counts (linear scaling check). Ratios are against the
one-at-a-time run in the same process.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from curate.models.configs import get_vae_config, get_wvm_config
from curate.models.wan_vae import WanVAE
from curate.models.wvm import WVM
from curate.value.inference import EpisodeInput, InferenceConfig, ScoringEngine, _default_encode_windows


def make_episodes(n, T, res, text_dim, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        Ti = int(T + rng.integers(-T // 4, T // 4 + 1))
        fr = rng.integers(0, 255, (Ti, res, res, 3), dtype=np.uint8)
        eps.append(EpisodeInput(f"ep{i:05d}", fr, torch.randn(8, text_dim, generator=torch.Generator().manual_seed(i))))
    return eps


class LatentLookup:
    """encode_windows stand-in: pre-encoded current latents per (episode frames id, anchor).
    ``random=True``: random latents of the right shape (the WVM's cost does not depend on them)."""

    def __init__(self, vae, eps, h=4, random=False):
        self.lat = {}
        with torch.no_grad():
            for e in eps:
                T = len(e.frames)
                if random:
                    s = e.frames.shape[1] // 16
                    z = torch.randn(T, 48, 1, s, s, generator=torch.Generator().manual_seed(T))
                else:
                    z = _default_encode_windows(vae, e.frames, np.arange(T), h)
                self.lat[id(e.frames)] = z

    def __call__(self, vae, frames, anchors, h, device=None):
        return self.lat[id(frames)][torch.as_tensor(np.asarray(anchors))]


def run(model, vae, eps, cfg, encode=None, repeats=1):
    """(windows/s, seconds, windows): the fastest of ``repeats`` runs (the box is shared)."""
    best = None
    for _ in range(repeats):
        eng = ScoringEngine(model, vae, cfg, encode_windows=encode)
        t0 = time.perf_counter()
        for _ in eng.run(eps):
            pass
        dt = time.perf_counter() - t0
        best = dt if best is None else min(best, dt)
    return eng.stats.windows / best, best, eng.stats.windows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="wvm-small")
    ap.add_argument("--res", type=int, default=64, help="frame size (VAE input); latents res/16")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--block", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scaling", type=int, nargs=3, default=[4, 8, 16])
    ap.add_argument("--repeats", type=int, default=3, help="model-only runs: best of N")
    ap.add_argument("--skip-full", action="store_true", help="only the model-only comparison")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = WVM(get_wvm_config(a.config, video_init="scratch")).eval()
    vae = WanVAE(get_vae_config("vae-small")).eval()
    eps = make_episodes(a.episodes, a.frames, a.res, model.cfg.video.text_dim)
    lookup = LatentLookup(vae, eps)
    out = {"config": a.config, "res": a.res, "episodes": a.episodes, "frames": a.frames, "threads": a.threads}
    modes = {"one_at_a_time": InferenceConfig(batch_size=1, block=1, exact=True),
             "exact": InferenceConfig(batch_size=a.batch_size, block=a.block, exact=True),
             "fast": InferenceConfig(batch_size=a.batch_size, block=a.block, exact=False)}
    run(model, vae, eps[:1], modes["fast"])  # warm-up
    for part, enc in (("model", lookup),) + ((("full", None),) if not a.skip_full else ()):
        for name, cfg in modes.items():
            wps, dt, n = run(model, vae, eps, cfg, enc, repeats=a.repeats if part == "model" else 1)
            out[f"{part}/{name}"] = {"windows_per_s": round(wps, 2), "seconds": round(dt, 3), "windows": n}
        base = out[f"{part}/one_at_a_time"]["windows_per_s"]
        for name in ("exact", "fast"):
            out[f"{part}/{name}"]["speedup"] = round(out[f"{part}/{name}"]["windows_per_s"] / base, 2)
    scale = {}
    for n in a.scaling:
        e = make_episodes(n, a.frames, a.res, model.cfg.video.text_dim, seed=1)
        lk = LatentLookup(vae, e, random=True)
        wps, dt, nw = run(model, vae, e, modes["fast"], lk, repeats=a.repeats)
        scale[n] = {"seconds": round(dt, 3), "windows": nw, "ms_per_window": round(1e3 * dt / nw, 3),
                    "seconds_per_episode": round(dt / n, 4)}
    out["scaling_model_fast"] = scale
    ms = [v["ms_per_window"] for v in scale.values()]
    out["scaling_ms_per_window_max_over_min"] = round(max(ms) / min(ms), 2)
    for k, v in out.items():
        print(f"{k:24s} {v}")
    if a.json:
        open(a.json, "w").write(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
