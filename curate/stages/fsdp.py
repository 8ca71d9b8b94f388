"""FSDP2 for ``curate train`` (``train.strategy: fsdp``): sharded data parallelism for WVM.

Units: one ``fully_shard`` group per :attr:`WVM.mot_layers` entry (Wan block + value block of
a depth, all-gathered together because they share the attention) and the root for the rest
(embeddings, heads). The MoT layers are not registered children of the WVM — its state-dict
keys stay Wan's — so the root is told to ignore their parameters, which their own groups
own. FSDP averages gradients over ranks (reduce-scatter), the same update as the DDP path.

Checkpoints stay in the single-process format: the full model and optimizer state are
gathered (a collective: every rank calls :func:`full_state`), rank 0 writes them, and the
optimizer state is keyed by parameter index exactly as ``torch.optim`` numbers the
trainable parameters of the unsharded model — so a checkpoint resumes under either
strategy and any world size, and ``load_wvm`` reads it.
"""
from __future__ import annotations

import warnings


def _trainable_names(model) -> list[str]:
    return [n for n, p in model.named_parameters() if p.requires_grad]


def shard(model, world: int, device_type: str = "cpu"):
    """Shard ``model`` in place over a 1-D mesh of ``world`` ranks; returns it."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    mesh = init_device_mesh(device_type, (world,))
    inner = set()
    for layer in model.mot_layers:
        fully_shard(layer, mesh=mesh)
        inner.update(layer.parameters())
    fully_shard(model, mesh=mesh, ignored_params=inner)
    # the layers return views of their outputs; nothing modifies them in place
    warnings.filterwarnings("ignore", message=".*returned a view tensor.*")
    return model


def full_state(model, opt, rank: int) -> tuple[dict | None, dict | None]:
    """Gathered (model state dict, index-keyed optimizer state dict, or None without ``opt``)
    on rank 0, (None, None) elsewhere. Collective."""
    from torch.distributed.checkpoint.state_dict import (StateDictOptions, get_model_state_dict,
                                                         get_optimizer_state_dict)

    o = StateDictOptions(full_state_dict=True, cpu_offload=True)
    msd = get_model_state_dict(model, options=o)
    osd = get_optimizer_state_dict(model, opt, options=o) if opt is not None else None
    if rank != 0:
        return None, None
    if osd is None:
        return msd, None
    idx = {n: i for i, n in enumerate(_trainable_names(model))}
    return msd, {"state": {idx[k]: v for k, v in osd["state"].items()},
                 "param_groups": [{**g, "params": [idx[k] for k in g["params"]]} for g in osd["param_groups"]]}


def load_optimizer(model, opt, index_sd: dict) -> None:
    """Load an index-keyed full optimizer state dict (every rank passes the same one)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    names = _trainable_names(model)
    fqn = {"state": {names[int(i)]: v for i, v in index_sd["state"].items()},
           "param_groups": [{**g, "params": [names[int(i)] for i in g["params"]]} for g in index_sd["param_groups"]]}
    set_optimizer_state_dict(model, opt, fqn, options=StateDictOptions(full_state_dict=True))
