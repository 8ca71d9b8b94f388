"""The Ray Train launch of ``curate train`` (``train.workers > 1``): a ``TorchTrainer`` whose
workers each run :func:`curate.stages.train.run_training` as one rank."""
from __future__ import annotations

from pathlib import Path

from .. import atomic, outputs
from .train_io import read_log


def _ray_loop(config: dict) -> None:
    import ray.train

    # why local: true cycles — train and remote_run import this module
    from .remote_run import local_inputs, run_remote_rank
    from .train import run_training

    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    recipe, where = local_inputs(config["recipe"])  # encode folders in a bucket: this node's cached copies
    if config.get("remote"):
        run_remote_rank(recipe, where, config["remote"], rank, world, config["quiet"])
    else:
        run_training(recipe, overwrite=False, quiet=config["quiet"], rank=rank, world=world,
                     out_dir=Path(config["out_dir"]))


def launch(recipe: dict, t: dict, out: Path, workers: int, quiet: bool, remote: dict | None = None) -> None:
    """Run ``train.workers`` ranks of :func:`_ray_loop` (Ray's own files under ``out/_ray``).
    ``remote``: {uri, prior} of an output in a bucket (:func:`curate.stages.remote_run.run_remote_rank`)."""
    import torch
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    use_gpu = torch.cuda.is_available() if t["use_gpu"] is None else bool(t["use_gpu"])
    trainer = TorchTrainer(
        _ray_loop, train_loop_config={"recipe": recipe, "out_dir": str(out.resolve()), "quiet": quiet,
                                      "remote": remote},
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu,
                                     resources_per_worker={"CPU": float(t["cpus_per_worker"])}),
        run_config=RunConfig(name="curate-train", storage_path=str((out / "_ray").resolve())))
    trainer.fit()


def _fit_ray(recipe: dict, t: dict, out: Path, workers: int, quiet: bool, claim) -> dict:
    launch(recipe, t, out, workers, quiet)

    man = outputs.read_manifest(out) or {}
    if man.get("stage") == "train":
        atomic.write_json(out / "_manifest.json", {**man, "files": claim.listing()})
    rows = read_log(out / "log.jsonl")
    return {"steps": rows[-1]["step"] if rows else 0, "final_loss": rows[-1]["loss"] if rows else None,
            "plot": str(out / "loss.png")}
