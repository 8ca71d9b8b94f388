"""`curate fit` end to end on tiny embedded data: a pretrain-only source without labels, a value
source, every step's output where the contract says, `curate score` on the result, a rerun skips."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from curate.cli import main


def fit_recipe(out: str, sources: list[dict]) -> dict:
    """The smallest `curate fit` recipe: 32-px frames, every step 3 optimizer steps; the value
    stream reads the anchor frames, as in recipes/own_data.yaml."""
    small = {"steps": 3, "batch_size": 2, "warmup_steps": 1, "checkpoint_every": 2, "threads": 1}
    return {"output": out, "resolution": [32, 32], "sources": sources, "encode": {"window_stride": 2},
            "model": {"preset": "wvm-tiny", "lam": 1.0,
                      "arch": {"value_pixels": True, "pixel_grid": 2, "value_video_dropout": 0.25}},
            "pretrain": {"vae": {**small, "crop": 16, "spatial_compression": 8}, "video": {**small, "shuffle_buffer": 4}},
            "train": {**small, "checkpoint_every": 0}}


@pytest.mark.slow
def test_fit_end_to_end_then_score_and_rerun_skips(tmp_path, ray_local):
    import pyarrow.parquet as pq

    from curate.synth.generator import run_synth

    kw = dict(fps=10, resolution=(32, 32), codec="libx264", length_range=(10, 13))
    run_synth(tmp_path / "expert", episodes=3, seed=0, types=("expert",), **kw)
    run_synth(tmp_path / "mixed", episodes=2, seed=1, types=("expert",), **kw)  # other scenes, no labels read
    out = tmp_path / "out"
    recipe = fit_recipe(str(out), [
        {"name": "expert", "format": "lerobot", "path": str(tmp_path / "expert"), "fps": 5,
         "progress_labels": "progress.parquet", "value_episodes": [0, 1]},
        {"name": "mixed", "format": "lerobot", "path": str(tmp_path / "mixed"), "fps": 5, "role": "pretrain"}])
    rp = tmp_path / "r.yaml"
    rp.write_text(yaml.safe_dump(recipe))
    res = CliRunner().invoke(main, ["fit", str(rp), "-q"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    fit = json.loads((out / "fit.json").read_text())["steps"]
    assert [fit[k]["status"] for k in ("ingest", "pretrain vae", "pretrain encode", "pretrain video", "encode",
                                       "train")] == ["done"] * 6
    # the contract: pretrain/vae (config + weights), pretrain/video (Wan folder), named by the value step
    assert {"config.json", "model.safetensors"} <= {p.name for p in (out / "pretrain" / "vae").iterdir()}
    assert (out / "pretrain" / "video" / "diffusion_pytorch_model.safetensors.index.json").exists()
    man = json.loads((out / "train" / "_manifest.json").read_text())
    assert man["config"]["model"]["wan_dir"] == str(out / "pretrain" / "video")
    assert man["config"]["model"]["video_init"] == "wan"
    enc_vae = json.loads((out / "encode" / "vae" / "config.json").read_text())
    assert enc_vae["weights_sha256"] == json.loads((out / "pretrain" / "vae" / "config.json").read_text())["weights_sha256"]
    # pretraining saw the unlabeled source, the value step only the chosen expert episodes
    pre = {r["dataset"] for r in pq.read_table(out / "pretrain" / "encode" / "encoded.parquet").to_pylist()
           if r["windows"] > 0}
    val = pq.read_table(out / "encode" / "encoded.parquet").to_pylist()
    cat = {r["episode_key"]: r for r in pq.read_table(out / "ingest" / "episodes.parquet").to_pylist()}
    assert pre == {"expert", "mixed"}
    # value windows carry their anchor frame for the pixel stem, world-model pretraining windows do not
    from curate.framestore import iter_samples
    from curate.shards import decode_sample, shard_paths

    first = lambda d: decode_sample(next(iter_samples(shard_paths(d)[0])))
    assert "pix" in first(out / "encode") and "pix" not in first(out / "pretrain" / "encode")
    assert sorted((cat[r["episode_key"]]["dataset"], cat[r["episode_key"]]["episode_index"]) for r in val) == [
        ("expert", 0), ("expert", 1)]
    rows = [json.loads(x) for x in (out / "train" / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(r["video_loss"] > 0 for r in rows)  # lam = 1
    # ready for curate score
    res = CliRunner().invoke(main, ["score", str(rp), "-q", "--checkpoint", str(out / "train" / "final"),
                                    "--stride", "2"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    vals = pq.read_table(out / "quality" / "values.parquet").to_pylist()
    assert vals and all(np.isfinite(v["value"]) for v in vals)
    # a rerun skips every finished step (no new training rows)
    res = CliRunner().invoke(main, ["fit", str(rp), "-q"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    fit = json.loads((out / "fit.json").read_text())["steps"]
    assert [fit[k]["status"] for k in ("pretrain vae", "pretrain video", "train")] == ["skipped (done)"] * 3
    assert len((out / "train" / "log.jsonl").read_text().splitlines()) == 3
