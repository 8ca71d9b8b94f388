"""Pretrain the small Wan-structured VAE (``vae-small``) as an autoencoder on embedded frames.

The paper's value model reads latents of a *pretrained* video VAE (Wan2.2). On CPU the
project uses the same architecture at dim 16; with random weights its latents keep too little
of the scene (arm, gripper, object poses) to tell progress. Measured with an MLP probe
(latent of a 5-frame window → progress, 300 training scenes, 60 held-out scenes, 64 px,
constant predictor 0.298 RMSE): random ``vae-small`` 0.196, 16×16 raw pixels 0.141, this
autoencoder after ~9 CPU minutes 0.131. This module is the CPU-sized stand-in for that
pretraining; the demo ships its result (``curate/assets/demo_model/``) with the command
that made it.

Training: clips of h+1 = 5 frames (the value window's prefix + current frames, so the
temporal path that makes the "current" latent is trained too) from expert episodes of the
generator, random 32-px crops on the 16-px latent grid (the network is convolutional; crops
are 4× cheaper per step than whole 64-px frames), loss L1 + MSE of the reconstruction from the
latent plus N(0, 0.1²) noise, and a 1e-3 penalty on the latent's second moment that keeps it
near unit scale (what the DiTs expect of normalised latents). AdamW, linear warm-up, cosine
decay to 0.1×. Deterministic for (seed, steps) on one thread count.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import atomic
from ..models.configs import get_vae_config
from ..models.wan_vae import WanVAE
from .generator import FAMILIES, episode_specs, render_episode

CLIP = 5  # h + 1 frames: one 1-frame latent + one 4-frame latent


def _clips(frames: list[np.ndarray], rng: np.random.Generator, batch: int, crop: int) -> torch.Tensor:
    """[batch, 3, CLIP, crop, crop] in [-1, 1] from random episodes, times and 16-px-aligned crops."""
    out = []
    for _ in range(batch):
        f = frames[int(rng.integers(len(frames)))]
        t = int(rng.integers(0, len(f) - CLIP + 1))
        y0 = int(rng.integers(0, (f.shape[1] - crop) // 16 + 1)) * 16
        x0 = int(rng.integers(0, (f.shape[2] - crop) // 16 + 1)) * 16
        out.append(f[t:t + CLIP, y0:y0 + crop, x0:x0 + crop])
    return torch.from_numpy(np.stack(out)).permute(0, 4, 1, 2, 3).float().div(127.5).sub(1.0)


def motion_weights(x: torch.Tensor, weight: float) -> torch.Tensor:
    """Per-pixel loss weights [B, 1, T, H, W] for clips x [B, 3, T, H, W]: 1 + ``weight`` ×
    the pixel's deviation from the clip's temporal mean (0 where nothing moves)."""
    return 1.0 + weight * (x - x.mean(2, keepdim=True)).abs().mean(1, keepdim=True)


def pretrain_vae(out: str | Path, *, episodes: int = 400, seed: int = 11, resolution: int = 64, steps: int = 1000,
                 batch: int = 16, crop: int = 32, lr: float = 3e-3, warmup: int = 50, threads: int | None = None,
                 motion_weight: float = 0.0, log: Callable[[str], None] = print) -> Path:
    """Train ``vae-small`` on ``episodes`` expert episodes rendered for ``seed``; write
    ``out`` (safetensors, bf16) and ``out`` + ``.json`` (provenance and the loss curve)."""
    from safetensors.torch import save_file

    if crop % 16 or crop > resolution:
        raise ValueError(f"crop must be a multiple of 16 and <= resolution, got {crop}")
    if threads:
        torch.set_num_threads(int(threads))
    t0 = time.monotonic()
    specs = episode_specs(episodes, ["expert"], FAMILIES, seed)
    frames = [render_episode(seed, sp, resolution, resolution)["frames"] for sp in specs]
    log(f"vae-pretrain: rendered {sum(len(f) for f in frames)} frames of {episodes} episodes "
        f"in {time.monotonic() - t0:.0f} s")
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 7])
    model = WanVAE(get_vae_config("vae-small")).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warmup) * (
        0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, s / max(1, steps))))))
    curve, t1 = [], time.monotonic()
    for step in range(1, steps + 1):
        x = _clips(frames, rng, batch, crop)
        z = model.encode(x)
        rec = model.decode(z + 0.1 * torch.randn_like(z))
        err = (rec - x).abs() + (rec - x).pow(2)
        loss_rec = (err * motion_weights(x, motion_weight)).mean() if motion_weight else err.mean()
        loss = loss_rec + 1e-3 * z.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        curve.append(round(loss_rec.item(), 5))
        if step % 50 == 0 or step == steps:
            rate = step / (time.monotonic() - t1)
            log(f"vae-pretrain: step {step}/{steps} reconstruction {np.mean(curve[-50:]):.4f} "
                f"({rate:.2f} steps/s, ETA {(steps - step) / rate:.0f} s)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to(torch.bfloat16).contiguous() for k, v in model.state_dict().items()}
    with atomic.atomic_path(out) as tmp:
        save_file(sd, str(tmp), metadata={"preset": "vae-small", "trained_on": "curate.synth expert frames"})
    atomic.write_json(out.with_suffix(".json"), {
        "preset": "vae-small", "episodes": episodes, "seed": seed, "resolution": resolution, "steps": steps,
        "batch": batch, "crop": crop, "lr": lr, "warmup": warmup, "motion_weight": motion_weight, "seconds": round(time.monotonic() - t0, 1),
        "torch": torch.__version__, "final_reconstruction": float(np.mean(curve[-50:])), "curve": curve})
    return out


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="weights file (.safetensors)")
    for k, v in (("episodes", 400), ("seed", 11), ("resolution", 64), ("steps", 1000), ("batch", 16), ("crop", 32),
                 ("threads", 2)):
        ap.add_argument(f"--{k}", type=int, default=v)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--motion-weight", type=float, default=0.0,
                    help="extra reconstruction weight on pixels that move within the clip")
    a = ap.parse_args(argv)
    pretrain_vae(a.out, episodes=a.episodes, seed=a.seed, resolution=a.resolution, steps=a.steps, batch=a.batch,
                 crop=a.crop, lr=a.lr, threads=a.threads, motion_weight=a.motion_weight,
                 log=lambda s: print(s, flush=True))


if __name__ == "__main__":  # pragma: no cover
    main()
