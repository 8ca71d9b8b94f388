"""Scoring throughput of the WVM at paper size on one GPU: windows/s and MFU.

    # on a GPU machine (random weights: throughput does not need the real ones)
    PYTHONPATH=. python benchmarks/score_gpu.py --config wvm-5b --device cuda --bf16 \
        --vae-preset wan2.2-vae --res 256 --episodes 64 --frames 48 --batch-size 32 --block 8
    # smoke test on a CPU
    PYTHONPATH=. python benchmarks/score_gpu.py --config wvm-tiny --vae-preset vae-small --res 64 \
        --device cpu --episodes 3 --frames 8 --batch-size 2

Runs the continuous-batching engine (``curate.value.inference.ScoringEngine``) over
synthetic episodes, twice: ``model`` (pre-encoded window latents: the WVM alone) and
``full`` (the VAE window encoding included, as ``curate score`` runs). FLOPs per window
are counted once with ``torch.utils.flop_counter.FlopCounterMode`` on one episode (matmuls,
attention, convolutions); ``--flops-only`` counts the WVM alone on a CPU (wvm-5b: 1185
GFLOPs/window for the video stream at 256x256, about half of it the text cross-attention
keys/values recomputed for every window). MFU = FLOPs/window × windows/s / peak (``--peak-tflops``; default
989 for H100/H200 bf16 dense, none on CPU). Prints one json object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from curate.models.configs import get_vae_config, get_wvm_config  # noqa: E402
from curate.models.wan_vae import WanVAE  # noqa: E402
from curate.models.wvm import WVM  # noqa: E402
from curate.value.inference import EpisodeInput, InferenceConfig, ScoringEngine, _default_encode_windows  # noqa: E402

PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0}


def peak_for(device, given):
    if given:
        return given
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        for k, v in PEAK_TFLOPS.items():
            if k in name:
                return v
    return None


class Lookup:
    def __init__(self, encode, vae, eps, h, device):
        self.lat = {}
        with torch.no_grad():
            for e in eps:
                chunks = [encode(vae, e.frames, np.arange(i, min(i + 8, len(e.frames))), h, device=device)
                          for i in range(0, len(e.frames), 8)]
                self.lat[e.key] = torch.cat(chunks)
        self.by_id = {id(e.frames): e.key for e in eps}

    def __call__(self, vae, frames, anchors, h, device=None):
        return self.lat[self.by_id[id(frames)]][torch.as_tensor(np.asarray(anchors), device=self.lat[self.by_id[id(frames)]].device)]


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(model, vae, eps, cfg, device, encode):
    eng = ScoringEngine(model, vae, cfg, device=device, encode_windows=encode)
    sync(device)
    t0 = time.perf_counter()
    for _ in eng.run(eps):
        pass
    sync(device)
    return eng.stats.windows, time.perf_counter() - t0


def count_flops(model, vae, ep, cfg, device, encode):
    from torch.utils.flop_counter import FlopCounterMode

    eng = ScoringEngine(model, vae, cfg, device=device, encode_windows=encode)
    with FlopCounterMode(display=False) as fc:
        for _ in eng.run([ep]):
            pass
    return fc.get_total_flops() / max(eng.stats.windows, 1)


def flops_only(a) -> dict:
    """WVM FLOPs per window at full width without building all layers: count 1- and 2-layer
    models on the CPU and extrapolate linearly to the preset's depth (no VAE)."""
    import dataclasses

    from curate.value.inference import predict_chunks

    base = get_wvm_config(a.config, video_init="scratch")
    side = a.res // 16
    res = {}
    for L in (1, 2):
        cfg = dataclasses.replace(base, video=dataclasses.replace(base.video, num_layers=L))
        m = WVM(cfg).eval()
        cur = torch.randn(1, 48, 1, side, side)
        text = torch.randn(1, cfg.video.text_len, cfg.video.text_dim)
        with torch.no_grad():
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as fc:
                c = m.build_cache(cur, text, torch.full((1,), a.text_len))
            video = fc.get_total_flops()
            with FlopCounterMode(display=False) as fc:
                predict_chunks(m, c, torch.zeros(1), torch.randn(1, 1, cfg.h), 1)
            res[L] = (video, fc.get_total_flops())
        del m
    n = base.video.num_layers
    v = res[1][0] + (n - 1) * (res[2][0] - res[1][0])
    q = res[1][1] + (n - 1) * (res[2][1] - res[1][1])
    return {"config": a.config, "res": a.res, "layers": n, "video_stream_gflops_per_window": round(v / 1e9, 2),
            "value_stream_gflops_per_step_sample": round(q / 1e9, 3)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="wvm-5b")
    ap.add_argument("--vae-preset", default="wan2.2-vae")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--bf16", action="store_true", help="bf16 weights + autocast (GPU)")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--block", type=int, default=8)
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1)
    ap.add_argument("--exact", action="store_true", help="batch-invariant calls (default: fast)")
    ap.add_argument("--modes", default="model,full")
    ap.add_argument("--peak-tflops", type=float, default=None)
    ap.add_argument("--text-len", type=int, default=32, help="true text length of the synthetic instructions")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--flops-only", action="store_true",
                    help="only count WVM FLOPs/window (CPU, 1+2 layers extrapolated); no timing")
    a = ap.parse_args()
    if a.flops_only:
        print(json.dumps(flops_only(a), indent=2))
        return
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    dtype = torch.bfloat16 if a.bf16 else torch.float32
    torch.manual_seed(0)
    t0 = time.perf_counter()
    with torch.device(device):
        model = WVM(get_wvm_config(a.config, video_init="scratch", bf16=a.bf16)).eval()
        vae = WanVAE(get_vae_config(a.vae_preset)).eval()
    model.to(dtype)
    vae.to(dtype)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    eps = [EpisodeInput(f"ep{i:05d}", rng.integers(0, 255, (a.frames, a.res, a.res, 3), dtype=np.uint8),
                        torch.randn(a.text_len, model.cfg.video.text_dim)) for i in range(a.episodes)]
    cfg = InferenceConfig(batch_size=a.batch_size, block=a.block, samples=a.samples, steps=a.steps, exact=a.exact)
    h = model.cfg.h
    out = {"config": a.config, "vae": a.vae_preset, "device": str(device),
           "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "dtype": str(dtype), "res": a.res, "episodes": a.episodes, "frames": a.frames,
           "batch_size": a.batch_size, "block": a.block, "samples": a.samples, "steps": a.steps,
           "exact": a.exact, "params": model.num_params(), "build_s": round(build_s, 2)}
    peak = peak_for(device, a.peak_tflops)
    with torch.no_grad():
        lookup = Lookup(_default_encode_windows, vae, eps, h, device) if "model" in a.modes else None
        for mode in a.modes.split(","):
            enc = lookup if mode == "model" else None
            timed(model, vae, eps[:2], InferenceConfig(batch_size=2, block=a.block, exact=a.exact), device, enc)  # warm-up
            fpw = count_flops(model, vae, eps[0], cfg, device, enc)
            n, dt = timed(model, vae, eps, cfg, device, enc)
            r = {"windows": n, "seconds": round(dt, 3), "windows_per_s": round(n / dt, 2),
                 "gflops_per_window": round(fpw / 1e9, 3), "achieved_tflops": round(fpw * n / dt / 1e12, 3)}
            if peak:
                r["mfu"] = round(fpw * n / dt / (peak * 1e12), 4)
            if device.type == "cuda":
                r["max_memory_gib"] = round(torch.cuda.max_memory_allocated(device) / 2 ** 30, 2)
            out[mode] = r
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
