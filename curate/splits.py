"""Held-out Expert-VOC pools (paper Appendix C) as pure functions over catalog rows."""
from __future__ import annotations

import hashlib
from typing import Sequence


def stable_unit_float(key: str, seed: int = 0) -> float:
    """A deterministic number in [0, 1) for ``key``: the same on every machine and run."""
    h = hashlib.sha256(f"{seed}:{key}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64


def holdout_mask(keys: Sequence[str], tasks: Sequence[str], durations: Sequence[float | None],
                 rule: str, fraction: float = 0.05, seed: int = 0) -> list[bool]:
    """Which episodes go to the held-out pool.

    * ``uniform``: each episode independently with probability ``fraction``, decided by a
      hash of its key — stable when episodes are added or the listing order changes.
    * ``shortest_per_instruction``: per distinct instruction, the single shortest
      demonstration (ties broken by key), the paper's rule for RoboCOIN and EgoDex.
    * ``none``: nothing is held out; ``all``: the whole source is an evaluation set.
    """
    n = len(keys)
    if rule in ("none", "all"):
        return [rule == "all"] * n
    if rule == "uniform":
        return [stable_unit_float(k, seed) < fraction for k in keys]
    if rule == "shortest_per_instruction":
        best: dict[str, tuple[float, str, int]] = {}
        for i, (k, t, d) in enumerate(zip(keys, tasks, durations)):
            cand = (float("inf") if d is None else float(d), k, i)
            if t not in best or cand < best[t]:
                best[t] = cand
        chosen = {i for _, _, i in best.values()}
        return [i in chosen for i in range(n)]
    raise ValueError(f"unknown holdout rule {rule!r}")
