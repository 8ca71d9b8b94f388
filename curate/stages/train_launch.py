"""The Ray Train launch of ``curate train`` (``train.workers > 1``): a ``TorchTrainer`` whose
workers each run :func:`curate.stages.train.run_training` as one rank."""
from __future__ import annotations

from pathlib import Path

from .. import atomic, outputs
from .train_io import read_log


def _ray_loop(config: dict) -> None:
    import ray.train

    from .train import run_training  # why local: a true cycle — train imports this module

    ctx = ray.train.get_context()
    run_training(config["recipe"], overwrite=False, quiet=config["quiet"], rank=ctx.get_world_rank(),
                 world=ctx.get_world_size(), out_dir=Path(config["out_dir"]))


def _fit_ray(recipe: dict, t: dict, out: Path, workers: int, quiet: bool, claim) -> dict:
    import torch
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    use_gpu = torch.cuda.is_available() if t["use_gpu"] is None else bool(t["use_gpu"])
    trainer = TorchTrainer(
        _ray_loop, train_loop_config={"recipe": recipe, "out_dir": str(out.resolve()), "quiet": quiet},
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=use_gpu,
                                     resources_per_worker={"CPU": float(t["cpus_per_worker"])}),
        run_config=RunConfig(name="curate-train", storage_path=str((out / "_ray").resolve())))
    trainer.fit()

    man = outputs.read_manifest(out) or {}
    if man.get("stage") == "train":
        atomic.write_json(out / "_manifest.json", {**man, "files": claim.listing()})
    rows = read_log(out / "log.jsonl")
    return {"steps": rows[-1]["step"] if rows else 0, "final_loss": rows[-1]["loss"] if rows else None,
            "plot": str(out / "loss.png")}
