"""Value-head maths: HL-Gaussian targets/loss/decoding (paper Appendix F) and flow helpers."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def bin_centres(n_bins: int = 51, device=None, dtype=torch.float32) -> torch.Tensor:
    """c_k = (k-1)/(K-1), k = 1..K, on [0, 1]."""
    return torch.linspace(0.0, 1.0, n_bins, device=device, dtype=dtype)


def hlgauss_targets(v: torch.Tensor, n_bins: int = 51, sigma: float | None = None,
                    snap_eps: float = 1e-6) -> torch.Tensor:
    """Values v [...] in [0,1] -> soft targets [..., K]: a Gaussian (sigma = one bin width by
    default) evaluated at the bin centres and normalised; values within ``snap_eps`` of 0 or 1
    become a hard one-hot on the end bin."""
    c = bin_centres(n_bins, v.device, torch.float32)
    sigma = 1.0 / (n_bins - 1) if sigma is None else sigma
    vf = v.float()
    logits = -((vf[..., None] - c) ** 2) / (2 * sigma ** 2)
    p = torch.softmax(logits, dim=-1)
    lo = F.one_hot(torch.zeros_like(vf, dtype=torch.long), n_bins).float()
    hi = F.one_hot(torch.full_like(vf, n_bins - 1, dtype=torch.long), n_bins).float()
    p = torch.where((vf <= snap_eps)[..., None], lo, p)
    p = torch.where((vf >= 1 - snap_eps)[..., None], hi, p)
    return p


def hlgauss_loss(logits: torch.Tensor, v: torch.Tensor, sigma: float | None = None) -> torch.Tensor:
    """Token-level soft cross-entropy, mean over tokens. logits [..., K], v [...]."""
    p = hlgauss_targets(v, logits.shape[-1], sigma)
    return -(p * torch.log_softmax(logits.float(), dim=-1)).sum(-1).mean()


def hlgauss_decode(logits: torch.Tensor) -> torch.Tensor:
    """Expectation of softmax(logits) over the bin centres: [..., K] -> [...] in [0, 1]."""
    c = bin_centres(logits.shape[-1], logits.device, torch.float32)
    return (torch.softmax(logits.float(), dim=-1) * c).sum(-1)


def sample_tau(n: int, mode: str = "uniform", device=None, generator=None) -> torch.Tensor:
    """Flow time tau in (0,1) (tau = 1 is clean). 'uniform': U(0,1);
    'logit_normal': sigmoid(N(0,1)) (SD3-style, more mass mid-way)."""
    if mode == "uniform":
        return torch.rand(n, device=device, generator=generator)
    if mode == "logit_normal":
        return torch.sigmoid(torch.randn(n, device=device, generator=generator))
    raise ValueError(f"unknown tau sampling {mode!r}")
