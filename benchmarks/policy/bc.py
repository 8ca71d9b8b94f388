"""State-based behaviour cloning with action chunks (H = 10), trained from a LeRobot v3.0
directory exactly as a trainer would see ``curate filter``'s output: the data parquet files
plus the optional ``sample_weights.parquet`` sidecar (``index, weight``) joined on the global
``index`` (frames without a weight row get 1.0).

Loss (paper Appendix E): per-sample chunk MSE ℓ_i (padded steps past the episode end are
masked), L = Σ w_i ℓ_i / (Σ w_i + ε); with ``renormalise`` (AWR) the batch weights are first
scaled to mean 1 -- ``curate.value.advantage.weighted_bc_loss``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import nn

from curate.value.advantage import weighted_bc_loss

from .curation import read_frames


SIDECARS = ("sample_weights.parquet", "weights.parquet")  # curate filter's name first, the blueprint's older name second


@dataclass
class ChunkData:
    states: np.ndarray    # [N, S]
    chunks: np.ndarray    # [N, H, A]
    mask: np.ndarray      # [N, H] 1 = real step, 0 = padded past the episode end
    weights: np.ndarray   # [N]
    episodes: int
    has_sidecar: bool


def load_chunks(root: str | Path, H: int = 10) -> ChunkData:
    root = Path(root)
    fr = read_frames(root)
    n = len(fr["index"])
    w = np.ones(n, np.float32)
    side = next((root / n for n in SIDECARS if (root / n).exists()), root / SIDECARS[0])
    if side.exists():
        t = pq.read_table(side).to_pydict()
        lut = dict(zip(t["index"], t["weight"]))
        w = np.array([lut.get(int(i), 1.0) for i in fr["index"]], np.float32)
    S, A = fr["observation.state"].astype(np.float32), fr["action"].astype(np.float32)
    chunks = np.zeros((n, H, A.shape[1]), np.float32)
    mask = np.zeros((n, H), np.float32)
    for e in np.unique(fr["episode_index"]):
        sel = np.nonzero(fr["episode_index"] == e)[0]
        sel = sel[np.argsort(fr["frame_index"][sel])]
        T = len(sel)
        for j in range(H):
            src = np.minimum(np.arange(T) + j, T - 1)
            chunks[sel, j] = A[sel[src]]
            mask[sel, j] = (np.arange(T) + j < T)
    return ChunkData(S, chunks, mask, w, int(len(np.unique(fr["episode_index"]))), side.exists())


class ChunkMLP(nn.Module):
    def __init__(self, sdim: int, adim: int, H: int, hidden: int = 256, depth: int = 3):
        super().__init__()
        layers, d = [], sdim
        for _ in range(depth):
            layers += [nn.Linear(d, hidden), nn.GELU()]
            d = hidden
        layers.append(nn.Linear(d, H * adim))
        self.net = nn.Sequential(*layers)
        self.H, self.adim = H, adim
        self.register_buffer("s_mean", torch.zeros(sdim))
        self.register_buffer("s_std", torch.ones(sdim))
        self.register_buffer("a_mean", torch.zeros(adim))
        self.register_buffer("a_std", torch.ones(adim))

    def forward(self, s):  # normalised in, normalised chunk out
        return self.net(s).view(-1, self.H, self.adim)

    @torch.no_grad()
    def act_chunk(self, state: np.ndarray) -> np.ndarray:
        s = (torch.as_tensor(state, dtype=torch.float32)[None] - self.s_mean) / self.s_std
        a = self(s)[0] * self.a_std + self.a_mean
        return a.numpy()


@dataclass
class TrainConfig:
    H: int = 10
    steps: int = 3000
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 256
    depth: int = 3
    obs_noise: float = 0.05   # Gaussian noise on normalised states (same for every variant)
    renormalise: bool = False  # AWR: batch weights scaled to mean 1
    seed: int = 0
    extra: dict = field(default_factory=dict)


def train_bc(data: ChunkData, cfg: TrainConfig, log=None) -> tuple[ChunkMLP, dict]:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    sdim, adim = data.states.shape[1], data.chunks.shape[2]
    model = ChunkMLP(sdim, adim, cfg.H, cfg.hidden, cfg.depth)
    # normalisation from the frames the trainer actually sees (weight > 0)
    live = data.weights > 0
    s_mean, s_std = data.states[live].mean(0), data.states[live].std(0) + 1e-3
    a_flat = data.chunks[live][:, 0]
    a_mean, a_std = a_flat.mean(0), a_flat.std(0) + 1e-2
    model.s_mean.copy_(torch.as_tensor(s_mean)); model.s_std.copy_(torch.as_tensor(s_std))
    model.a_mean.copy_(torch.as_tensor(a_mean)); model.a_std.copy_(torch.as_tensor(a_std))
    S = (torch.as_tensor(data.states) - model.s_mean) / model.s_std
    Y = (torch.as_tensor(data.chunks) - model.a_mean) / model.a_std
    M = torch.as_tensor(data.mask)
    W = torch.as_tensor(data.weights)
    idx_pool = np.nonzero(live)[0]  # zero-weight frames contribute nothing; never sample them
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    t0 = time.perf_counter()
    losses = []
    for step in range(cfg.steps):
        b = torch.as_tensor(rng.choice(idx_pool, size=cfg.batch, replace=len(idx_pool) < cfg.batch))
        s = S[b] + cfg.obs_noise * torch.randn(cfg.batch, sdim)
        pred = model(s)
        per = (((pred - Y[b]) ** 2).mean(-1) * M[b]).sum(-1) / M[b].sum(-1).clamp_min(1)
        loss = weighted_bc_loss(per, W[b], renormalise=cfg.renormalise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if log and (step + 1) % max(1, cfg.steps // 4) == 0:
            log(f"    step {step + 1}/{cfg.steps} loss {np.mean(losses[-100:]):.4f}")
    model.eval()
    return model, {"train_s": round(time.perf_counter() - t0, 2), "final_loss": float(np.mean(losses[-100:])),
                   "samples": int(len(idx_pool)), "episodes": data.episodes}
