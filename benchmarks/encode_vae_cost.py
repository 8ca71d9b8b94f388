"""VAE cost of the two window-encoding modes on the same data (CPU, small VAE).

    PYTHONPATH=. python benchmarks/encode_vae_cost.py [--size 64] [--episodes 4] [--stride 1]

Prints windows/s and latents/s of ``encode_windows`` in 'window' (paper: every window its own
9-frame clip) and 'episode' mode (one causal pass per phase/direction), the frame-count
(= FLOP, the encoder is linear in frames) ratio, and how far episode-mode latents drift from
window-mode ones. Uses synthetic episodes from ``curate.synth`` rendered in memory.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--vae", default="vae-small")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rewind", type=float, default=0.5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from curate.models.configs import get_vae_config
    from curate.models.wan_vae import WanVAE
    from curate.synth.generator import episode_specs, render_episode
    from curate.value.augment import choose_pattern
    from curate.value.encoding import encode_windows, vae_frames_cost
    from curate.value.windows import train_anchors

    torch.manual_seed(0)
    vae = WanVAE(get_vae_config(a.vae)).eval()
    specs = episode_specs(a.episodes, ("expert",), ("pick_place", "push", "stack"), 0)
    eps = [render_episode(0, sp, a.size, a.size)["frames"] for sp in specs]
    rng = np.random.default_rng(0)
    jobs = []
    for fr in eps:
        an = train_anchors(len(fr), a.stride)
        jobs.append((fr, an, [choose_pattern(rng, a.rewind, 0.1) for _ in an]))
    encode_windows(vae, eps[0][:9], [4], ["rising"])  # warm-up
    res = {}
    lat = {}
    for mode in ("window", "episode"):
        t0 = time.perf_counter()
        out = [encode_windows(vae, fr, an, pa, mode) for fr, an, pa in jobs]
        dt = time.perf_counter() - t0
        n = sum(len(an) for _, an, _ in jobs)
        frames = sum(vae_frames_cost(len(fr), an, pa, mode) for fr, an, pa in jobs)
        lat[mode] = out
        res[mode] = {"seconds": round(dt, 3), "windows": n, "windows_per_s": round(n / dt, 2),
                     "latents_per_s": round(2 * n / dt, 2), "vae_frames": frames}
    diff = torch.cat([(c1 - c2).flatten() for (c1, _), (c2, _) in zip(lat["window"], lat["episode"])])
    scale = torch.cat([c.flatten() for c, _ in lat["window"]]).std()
    res["flop_ratio_window_over_episode"] = round(res["window"]["vae_frames"] / res["episode"]["vae_frames"], 3)
    res["speedup_episode"] = round(res["window"]["seconds"] / res["episode"]["seconds"], 3)
    res["episode_vs_window_latent_rel_rmse"] = round(float(diff.pow(2).mean().sqrt() / scale), 4)
    res["setup"] = {"size": a.size, "episodes": a.episodes, "stride": a.stride, "vae": a.vae,
                    "threads": a.threads, "rewind": a.rewind,
                    "frames": int(sum(len(f) for f in eps))}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
