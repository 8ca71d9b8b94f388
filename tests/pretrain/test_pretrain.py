"""curate pretrain vae / video on tiny ingests: exact resume after SIGKILL, the Wan-format DiT
folder loads strictly, the pretrained VAE folder is what model.vae_path loads, λ = 1 gradients."""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from curate.stages.train import read_log
from tests.encode._data import TASKS, smooth_episode, tiny_recipe
from tests.helpers import make_ingested

REPO = Path(__file__).resolve().parents[2]


def _ingest(root: Path) -> Path:
    """Four tiny episodes; the last one is an unlabeled failure (no target for values)."""
    eps = [{"frames": smooth_episode(T, i), "task": TASKS[i % 2]} for i, T in enumerate([9, 14, 7, 12])]
    make_ingested(root / "ingest", eps, per_shard=2)
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(root / "ingest" / "episodes.parquet")
    succ = pa.array([True, True, True, False])
    t = t.set_column(t.schema.get_field_index("success"), "success", succ)
    pq.write_table(t, root / "ingest" / "episodes.parquet")
    return root


def _kill_and_resume(fn_path: str, recipe: dict, tmp: Path, kill_at: int):
    """Run ``fn_path`` (module:function) on ``recipe`` in a subprocess SIGKILLed after step
    ``kill_at``, then resume it in-process."""
    import importlib

    rp = tmp / "recipe.yaml"
    rp.write_text(yaml.safe_dump(recipe))
    mod, fn = fn_path.split(":")
    code = f"import yaml; from {mod} import {fn}; {fn}(yaml.safe_load(open({str(rp)!r})), quiet=True)"
    env = dict(os.environ, CURATE_TRAIN_KILL_AT_STEP=str(kill_at), PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == -9, p.stderr[-2000:]
    return getattr(importlib.import_module(mod), fn)(yaml.safe_load(rp.read_text()), quiet=True)


VAE = {"steps": 6, "batch_size": 2, "crop": 16, "checkpoint_every": 2, "warmup_steps": 2, "threads": 1,
       "spatial_compression": 8, "motion_weight": 5.0}


def test_vae_resumes_exactly_after_sigkill_and_is_what_vae_path_loads(tmp_path):
    from safetensors.torch import load_file

    from curate.stages.pretrain import run_pretrain_vae
    from curate.textstore import load_vae, save_vae

    root = _ingest(tmp_path / "d")
    r = copy.deepcopy(tiny_recipe(root))
    r["pretrain"] = {"vae": VAE}
    ref = copy.deepcopy(r)
    ref["output"] = str(tmp_path / "ref")
    ref["pretrain"]["vae"]["ingest_dir"] = str(root / "ingest")
    s = run_pretrain_vae(ref, quiet=True)
    assert s["steps"] == 6
    want = read_log(tmp_path / "ref" / "pretrain" / "_runs" / "vae" / "log.jsonl")
    killed = copy.deepcopy(ref)
    killed["output"] = str(tmp_path / "k")
    _kill_and_resume("curate.stages.pretrain:run_pretrain_vae", killed, tmp_path, 3)
    run = tmp_path / "k" / "pretrain" / "_runs" / "vae"
    got = read_log(run / "log.jsonl")
    assert [x["step"] for x in got] == list(range(1, 7))
    for k in ("loss", "reconstruction", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in got], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    a = load_file(str(tmp_path / "ref" / "pretrain" / "vae" / "model.safetensors"))
    b = load_file(str(tmp_path / "k" / "pretrain" / "vae" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert json.loads((run / "_manifest.json").read_text())["resumed_from_step"] == 2
    assert (run / "loss.png").stat().st_size > 1000
    # Wan2.2 VAE key names; 8x spatial: a 32-px frame keeps a 4x4 latent grid
    assert {"conv1.weight", "conv2.weight"} <= set(a) and any(k.startswith("encoder.downsamples.") for k in a)
    dest = tmp_path / "k" / "pretrain" / "vae"
    cfg = json.loads((dest / "config.json").read_text())
    assert cfg["spatial_compression"] == 8 and cfg["provenance"]["steps"] == 6
    info = save_vae(tmp_path / "enc_vae", {"vae": "vae-small", "vae_path": str(dest)}, 0, "window")
    vae, _ = load_vae(tmp_path / "enc_vae")
    assert info["vae_config"] == cfg["vae_config"]
    assert vae.encode(torch.zeros(1, 3, 5, 32, 32)).shape == (1, 48, 2, 4, 4)
    # a rerun with the same configuration is a no-op
    assert run_pretrain_vae(killed, quiet=True)["skipped"]


def test_pretrain_run_folder_is_claimed_like_a_stage_output(tmp_path):
    """Another configuration is refused without --overwrite; --overwrite deletes only the run's
    files; a folder with files curate did not write is never used; a run into an input is refused."""
    from curate.errors import OutputRefused
    from curate.stages.pretrain import run_pretrain_vae

    root = _ingest(tmp_path / "d")
    r = copy.deepcopy(tiny_recipe(root))
    r["output"] = str(tmp_path / "o")
    r["pretrain"] = {"vae": {**VAE, "steps": 2, "ingest_dir": str(root / "ingest")}}
    run_pretrain_vae(r, quiet=True)
    run = tmp_path / "o" / "pretrain" / "_runs" / "vae"
    assert json.loads((run / "_manifest.json").read_text())["files"] == sorted(
        ["_manifest.json", "latest.json", "log.csv", "log.jsonl", "loss.png"]
        + [str(p.relative_to(run)) for p in (run / "checkpoints").rglob("*") if p.is_file()])
    other = copy.deepcopy(r)
    other["pretrain"]["vae"]["lr"] = 1e-4
    with pytest.raises(OutputRefused, match="another configuration"):
        run_pretrain_vae(other, quiet=True)
    (run / "checkpoints" / "mine.txt").write_text("not curate's")
    s = run_pretrain_vae(other, overwrite=True, quiet=True)
    assert s["steps"] == 2 and (run / "checkpoints" / "mine.txt").read_text() == "not curate's"
    foreign = copy.deepcopy(r)
    foreign["output"] = str(tmp_path / "f")
    (tmp_path / "f" / "pretrain" / "_runs" / "vae").mkdir(parents=True)
    (tmp_path / "f" / "pretrain" / "_runs" / "vae" / "notes.md").write_text("x")
    with pytest.raises(OutputRefused, match="curate did not write"):
        run_pretrain_vae(foreign, overwrite=True, quiet=True)
    into_input = copy.deepcopy(r)
    into_input["output"] = str(root / "ingest" / "x")
    with pytest.raises(OutputRefused):
        run_pretrain_vae(into_input, quiet=True)


def _video_recipe(root: Path, out: Path) -> dict:
    r = copy.deepcopy(tiny_recipe(root))
    r["output"] = str(out)
    r["pretrain"] = {"video": {"steps": 6, "batch_size": 3, "checkpoint_every": 2, "warmup_steps": 2, "threads": 1,
                               "shuffle_buffer": 4, "encode_dir": str(root / "pre_encode")}}
    return r


@pytest.fixture(scope="module")
def pre_encoded(tmp_path_factory, ray_local):
    from curate.stage import run_stage
    from curate.stages.encode import EncodeStage
    from curate.stages.pretrain import pretrain_encode_recipe

    root = _ingest(tmp_path_factory.mktemp("video"))
    r = pretrain_encode_recipe(_video_recipe(root, root / "out"))
    rep = run_stage(EncodeStage(root / "pre_encode", r, root / "ingest"))
    assert rep.exit_code == 0, rep.line()
    return root


def test_pretrain_encode_keeps_unlabeled_episodes(pre_encoded, ray_local, tmp_path):
    import pyarrow.parquet as pq

    from curate.stage import run_stage
    from curate.stages.encode import EncodeStage

    rows = {r["episode_key"]: r for r in pq.read_table(pre_encoded / "pre_encode" / "encoded.parquet").to_pylist()}
    assert rows["synth_000003"]["windows"] > 0 and rows["synth_000003"]["label_source"] == "none"
    # the value encode of the same data skips it, and role: pretrain sources give no value windows
    r = tiny_recipe(pre_encoded)
    assert run_stage(EncodeStage(tmp_path / "v", r, pre_encoded / "ingest")).exit_code == 0
    v = {x["episode_key"]: x for x in pq.read_table(tmp_path / "v" / "encoded.parquet").to_pylist()}
    assert v["synth_000003"]["windows"] == 0 and v["synth_000000"]["windows"] > 0
    r2 = copy.deepcopy(r)
    r2["sources"][0]["value_episodes"] = [1]
    assert run_stage(EncodeStage(tmp_path / "v2", r2, pre_encoded / "ingest")).exit_code == 0
    assert [x["episode_key"] for x in pq.read_table(tmp_path / "v2" / "encoded.parquet").to_pylist()] == ["synth_000001"]


def test_video_resumes_exactly_and_loads_strictly_through_the_wan_loader(pre_encoded, tmp_path):
    from curate.models.checkpoint import WAN_INDEX, build_wvm, load_state_dict_file
    from curate.stages.pretrain import run_pretrain_video
    from curate.stages.train import build_model_config

    run_pretrain_video(_video_recipe(pre_encoded, tmp_path / "ref"), quiet=True)
    want = read_log(tmp_path / "ref" / "pretrain" / "_runs" / "video" / "log.jsonl")
    assert all(x["video_loss"] > 0 for x in want)
    _kill_and_resume("curate.stages.pretrain:run_pretrain_video", _video_recipe(pre_encoded, tmp_path / "k"),
                     tmp_path, 3)
    got = read_log(tmp_path / "k" / "pretrain" / "_runs" / "video" / "log.jsonl")
    assert [x["step"] for x in got] == list(range(1, 7))
    for k in ("loss", "video_loss", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in got], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    dest = tmp_path / "k" / "pretrain" / "video"
    a, b = load_state_dict_file(tmp_path / "ref" / "pretrain" / "video"), load_state_dict_file(dest)
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    index = json.loads((dest / WAN_INDEX).read_text())
    assert set(index["weight_map"]) == set(b) and "blocks.0.self_attn.q.weight" in b and "head.head.weight" in b
    cfg = json.loads((dest / "config.json").read_text())
    assert cfg["_class_name"] == "WanModel" and cfg["num_layers"] == 2 and cfg["curate"]["steps"] == 6
    # the value step's model: the same preset, video_init wan from this folder (strict keys and shapes)
    r = _video_recipe(pre_encoded, tmp_path / "v")
    r["model"] = {**r["model"], "wan_dir": str(dest), "video_init": "wan"}
    m = build_wvm(build_model_config(r, 64), wan_dir=dest)
    assert all(torch.equal(m.video.state_dict()[k], b[k]) for k in b)
    from curate.stage import StageError
    from curate.stages.pretrain import check_wan_dir_encoders

    vae_sha, txt_sha = cfg["curate"]["vae"], cfg["curate"]["text_encoder"]
    check_wan_dir_encoders(dest, {"vae_sha256": vae_sha, "text_encoder_sha256": txt_sha})
    with pytest.raises(StageError, match="another vae"):  # value shards of another VAE: refused
        check_wan_dir_encoders(dest, {"vae_sha256": "0" * 64, "text_encoder_sha256": txt_sha})
    r["model"]["arch"] = {"video": {"dim": 64}}  # another architecture does not load
    with pytest.raises(RuntimeError, match="size mismatch"):
        build_wvm(build_model_config(r, 64), wan_dir=dest)


def test_lambda_one_gradients_reach_both_streams():
    from curate.models.configs import get_wvm_config
    from curate.models.wvm import WVM

    torch.manual_seed(0)
    m = WVM(get_wvm_config("wvm-tiny", lam=1.0))
    with torch.no_grad():  # the zero-init heads would hide gradients that flow through them
        m.video.head.head.weight.normal_(0, 0.1)
        m.value.head.head.weight.normal_(0, 0.1)
    g = torch.Generator().manual_seed(0)
    B = 3
    batch = {"cur": torch.randn(B, 48, 1, 4, 4, generator=g), "fut": torch.randn(B, 48, 1, 4, 4, generator=g),
             "values": torch.rand(B, 5, generator=g), "text": torch.randn(B, 6, 64, generator=g),
             "text_lens": torch.full((B,), 6)}
    out = m.training_loss(batch, generator=torch.Generator().manual_seed(1))
    assert float(out["video_loss"].detach()) > 0 and float(out["value_loss"].detach()) > 0

    def grads(loss):
        m.zero_grad(set_to_none=True)
        loss.backward(retain_graph=True)
        return {n: p.grad for n, p in m.named_parameters()}

    def nonzero(gr, prefix):
        return [n for n, v in gr.items() if n.startswith(prefix) and v is not None and v.abs().sum() > 0]

    total = grads(out["loss"])
    assert nonzero(total, "video.blocks.1.") and nonzero(total, "video.head.") and nonzero(total, "value.blocks.1.")
    vid = grads(out["video_loss"])
    assert nonzero(vid, "video.head.") and nonzero(vid, "video.blocks.0.") and not nonzero(vid, "value.")
    val = grads(out["value_loss"])  # the value loss trains the video stream too (through its K/V)
    assert nonzero(val, "value.blocks.0.") and nonzero(val, "video.blocks.0.") and not nonzero(val, "video.head.")
