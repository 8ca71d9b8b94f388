"""Exponential moving average of the trained weights (``train.ema_decay``).

After every optimizer step ``ema ← d·ema + (1 − d)·θ`` over the trainable parameters, with
the usual warm-up of the rate, ``d = min(decay, (1 + n) / (10 + n))`` for the n-th update,
so the average is not dominated by the random initialisation. The shadow weights are fp32
and live where the parameters live (under FSDP: the same shards, as DTensors); checkpoints
store them gathered, keyed by parameter name, so a run resumes them exactly.
"""
from __future__ import annotations


def ema_rate(decay: float, n: int) -> float:
    """Decay applied at update ``n`` (0-based)."""
    return min(float(decay), (1 + n) / (10 + n))


class WeightEMA:
    def __init__(self, named_params: list[tuple[str, object]], decay: float):
        self.decay, self.updates = float(decay), 0
        self.names = [n for n, _ in named_params]
        self.params = [p for _, p in named_params]
        self.shadow = [p.detach().float().clone() for p in self.params]
        self._dtensor = any(type(p).__name__ == "DTensor" for p in self.params)

    def update(self) -> None:
        import torch

        w = 1.0 - ema_rate(self.decay, self.updates)
        cur = [p.detach().float() for p in self.params]
        with torch.no_grad():
            if self._dtensor:  # foreach kernels do not take DTensors
                for s, p in zip(self.shadow, cur):
                    s.lerp_(p, w)
            else:
                torch._foreach_lerp_(self.shadow, cur, w)
        self.updates += 1

    def full(self) -> dict:
        """{name: full fp32 CPU tensor}. Under FSDP a collective (every rank calls it)."""
        return {n: (s.full_tensor() if hasattr(s, "full_tensor") else s).detach().cpu().contiguous()
                for n, s in zip(self.names, self.shadow)}

    def load(self, tensors: dict, updates: int) -> None:
        """Inverse of :meth:`full` (every rank passes the same tensors)."""
        import torch

        missing = [n for n in self.names if n not in tensors]
        if missing:
            raise KeyError(f"EMA state lacks {len(missing)} parameters, e.g. {missing[0]}")
        with torch.no_grad():
            for n, s in zip(self.names, self.shadow):
                t = tensors[n]
                if self._dtensor:
                    from torch.distributed.tensor import distribute_tensor

                    t = distribute_tensor(t.to(s.device_mesh.device_type), s.device_mesh, s.placements)
                s.copy_(t)
        self.updates = int(updates)
