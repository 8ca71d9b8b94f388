"""WVM forward(+backward) timing and MFU.

CPU (small configs):  python benchmarks/model_forward.py --config wvm-small --backward
GPU (paper size):     python benchmarks/model_forward.py --config wvm-5b --device cuda \
                          --res 256 --batch 8 --bf16 [--backward]
A window is one training sample: 3 latent frames from a 9-frame clip (prefix latent dropped,
current latent = context, future latent = noised target) plus h+1 value tokens; text is the
full zero-padded ``text_len`` (512 at paper size). FLOPs are counted analytically (matmuls
only: 2 FLOPs per MAC; backward = 2x forward); MFU = achieved / ``--peak-tflops``.
"""
from __future__ import annotations

import argparse
import time

import torch

from curate.models.configs import get_wvm_config
from curate.models.wvm import WVM


def wvm_flops(cfg, lc: int, lf: int, text_len: int | None = None) -> float:
    """Forward FLOPs of one window (one batch element)."""
    v = cfg.video
    D, Fv, T = v.dim, v.ffn_dim, text_len or v.text_len
    Dv, Fw, A = cfg.value_dim, cfg.value_ffn_dim, v.dim
    lv = cfg.h + 1
    nv = lc + lf
    p = v.in_dim * v.patch_size[0] * v.patch_size[1] * v.patch_size[2]
    mac = 0
    # embeddings: patch, per-token time MLP + 6D projection, text MLP (per window)
    mac += nv * (p * D + v.freq_dim * D + D * D + 6 * D * D)
    mac += T * (v.text_dim * D + D * D)
    mac += lv * (cfg.value_freq_dim * Dv + Dv * Dv + 6 * Dv * Dv)
    mac += T * (v.text_dim * Dv + Dv * Dv)
    per_layer = 0
    # video: self q/k/v/o, cross q/o (+ k/v over the text), FFN, attention scores/values
    per_layer += nv * (4 * D * D + 2 * D * D + 2 * D * Fv) + T * 2 * D * D
    per_layer += 2 * D * (lc * lc + lf * (lc + lf)) + 2 * D * nv * T
    # value: MoT q/k/v/o in the video head space, own cross-attention and FFN
    per_layer += lv * (3 * Dv * A + A * Dv + 2 * Dv * Dv + 2 * Dv * Fw) + T * 2 * Dv * Dv
    per_layer += 2 * A * lv * (lc + lv) + 2 * Dv * lv * T
    mac += v.num_layers * per_layer
    mac += lf * D * p + lv * Dv * (1 if cfg.head == "flow" else cfg.n_bins)
    return 2.0 * mac


def build(cfg, device, dtype):
    if device.type == "cuda" or cfg.video.dim >= 1024:
        # paper size: allocate directly on the device, random N(0, .02) weights (timing only)
        with torch.device("meta"):
            m = WVM(cfg)
        m = m.to_empty(device=device).to(dtype)
        with torch.no_grad():
            for p in m.parameters():
                p.normal_(0, 0.02)
        return m
    return WVM(cfg).to(device=device, dtype=dtype)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="wvm-small")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--res", type=int, default=128, help="frame side in pixels (latent = res/16)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--backward", action="store_true")
    ap.add_argument("--grad-ckpt", action="store_true")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 peak (H100/H200 SXM)")
    ap.add_argument("--flops-only", action="store_true", help="print analytic FLOPs and exit")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    cfg = get_wvm_config(a.config, bf16=a.bf16, grad_checkpointing=a.grad_ckpt, video_init="scratch")
    hw = a.res // 16
    lc = lf = (hw // 2) ** 2
    fl = wvm_flops(cfg, lc, lf)
    print(f"{a.config}: {lc}+{lf} video tokens, {cfg.h + 1} value tokens, text_len {cfg.video.text_len}; "
          f"forward {fl / 1e9:.2f} GFLOP/window")
    if a.flops_only:
        return
    dtype = torch.bfloat16 if (a.bf16 and dev.type == "cuda") else torch.float32
    m = build(cfg, dev, dtype)
    m.train(a.backward)
    n = m.num_params()
    print(f"params: video {n['video']:,}  value {n['value']:,}")
    B = a.batch
    g = torch.Generator(device=dev).manual_seed(0)
    batch = dict(cur=torch.randn(B, 48, 1, hw, hw, device=dev, generator=g),
                 fut=torch.randn(B, 48, 1, hw, hw, device=dev, generator=g),
                 values=torch.rand(B, cfg.h + 1, device=dev, generator=g),
                 text=torch.randn(B, min(64, cfg.video.text_len), cfg.video.text_dim, device=dev, generator=g),
                 text_lens=torch.full((B,), min(64, cfg.video.text_len), device=dev))

    def step():
        if a.backward:
            out = m.training_loss(batch, generator=g)
            out["loss"].backward()
            m.zero_grad(set_to_none=True)
        else:
            with torch.no_grad():
                m.training_loss(batch, generator=g)

    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for _ in range(a.warmup):
        step()
    sync()
    times = []
    for _ in range(a.iters):
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    dt = sorted(times)[len(times) // 2]          # median: robust to a shared, busy CPU
    mult = 3.0 if a.backward else 1.0
    achieved = fl * mult * B / dt
    print(f"{'fwd+bwd' if a.backward else 'fwd'} batch {B}: {dt * 1e3:.1f} ms/batch (median of {a.iters}; min {min(times) * 1e3:.1f}), "
          f"{dt * 1e3 / B:.2f} ms/window, {achieved / 1e12:.3f} TFLOP/s, "
          f"MFU {100 * achieved / (a.peak_tflops * 1e12):.2f}% of {a.peak_tflops:.0f} TFLOP/s")
    if dev.type == "cuda":
        print(f"peak memory {torch.cuda.max_memory_allocated() / 2 ** 30:.1f} GiB")


if __name__ == "__main__":
    main()
