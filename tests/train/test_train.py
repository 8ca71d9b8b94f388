"""curate train on tiny shards: schedule, data stream, SIGKILL + resume, ablations, Ray Train."""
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

from curate.shards import shard_paths
from curate.stage import StageError
from curate.stages.train import ShardStream, lr_at, read_log, run_train, run_training
from tests.encode._data import encode_tiny, make_tiny_ingest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def encoded(tmp_path_factory, ray_local):
    root = make_tiny_ingest(tmp_path_factory.mktemp("train"))
    r, rep = encode_tiny(root)
    assert rep.exit_code == 0
    return root, r


def _recipe(encoded, out: Path, **train) -> dict:
    root, r = encoded
    r = copy.deepcopy(r)
    r["output"] = str(out)
    r["train"] = {"encode_dir": str(root / "encode"), "steps": 8, "batch_size": 4, "warmup_steps": 3,
                  "checkpoint_every": 3, "threads": 1, "shuffle_buffer": 8, "lr": 1e-3, **train}
    return r


def test_lr_schedule():
    lrs = [lr_at(s, 1e-4, 500, 3000, 0.1) for s in range(3000)]
    assert lrs[0] == pytest.approx(2e-7) and lrs[499] == pytest.approx(1e-4)
    assert max(lrs) == pytest.approx(1e-4) and lrs[-1] == pytest.approx(1e-5, rel=1e-3)
    assert all(a >= b for a, b in zip(lrs[500:], lrs[501:]))


def test_stream_deterministic_and_resumable(encoded):
    root, _ = encoded
    shards = shard_paths(root / "encode")
    a = [s["meta"]["anchor"] for s, _, _ in (x for _, x in zip(range(30), ShardStream(shards, 0, 4).iterate()))]
    b = [s["meta"]["anchor"] for s, _, _ in (x for _, x in zip(range(30), ShardStream(shards, 0, 4).iterate()))]
    c = [s["meta"]["anchor"] for s, _, _ in (x for _, x in zip(range(30), ShardStream(shards, 1, 4).iterate()))]
    assert a == b and a != c
    full = [(s["meta"]["episode_key"], s["meta"]["anchor"], e, p) for (s, e, p), _ in
            zip(ShardStream(shards, 0, 4).iterate(), range(30))]
    e, p = full[11][2], full[11][3]
    cont = [(s["meta"]["episode_key"], s["meta"]["anchor"], e2, p2) for (s, e2, p2), _ in
            zip(ShardStream(shards, 0, 4).iterate(e, p), range(18))]
    assert cont == full[12:]
    n = sum(1 for x in full if x[2] == 0)  # samples per epoch
    r0 = [x for (x, _, _), _ in zip(ShardStream(shards, 0, 4, 0, 2).iterate(), range((n + 1) // 2))]
    r1 = [x for (x, _, _), _ in zip(ShardStream(shards, 0, 4, 1, 2).iterate(), range(n // 2))]
    ep0 = sorted((s["meta"]["episode_key"], s["meta"]["anchor"]) for s in r0 + r1)
    assert ep0 == sorted((k, a) for k, a, e, _ in full if e == 0)
    # across epoch ends (whatever the epoch size) two ranks interleave the global stream exactly
    key = lambda s: (s["meta"]["episode_key"], s["meta"]["anchor"])
    g = [key(s) for (s, _, _), _ in zip(ShardStream(shards, 0, 4).iterate(), range(2 * n + 1))]
    r0 = [key(s) for (s, _, _), _ in zip(ShardStream(shards, 0, 4, 0, 2).iterate(), range(n + 1))]
    r1 = [key(s) for (s, _, _), _ in zip(ShardStream(shards, 0, 4, 1, 2).iterate(), range(n))]
    assert [x for pair in zip(r0, r1 + [None]) for x in pair if x is not None] == g
    assert ShardStream(shards, 0, 4).advance(0, n - 1, 2) == (1, 1)


def test_sigkill_and_resume_continue_the_same_loss_trajectory(encoded, tmp_path):
    ref = run_training(_recipe(encoded, tmp_path / "ref"), quiet=True)
    assert ref["steps"] == 8
    want = read_log(tmp_path / "ref" / "train" / "log.jsonl")
    r = _recipe(encoded, tmp_path / "killed")
    rp = tmp_path / "recipe.yaml"
    rp.write_text(yaml.safe_dump(r))
    env = dict(os.environ, CURATE_TRAIN_KILL_AT_STEP="5", PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "curate.cli", "train", str(rp), "-q"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -9, p.stderr[-2000:]
    out = tmp_path / "killed" / "train"
    assert [x["step"] for x in read_log(out / "log.jsonl")] == [1, 2, 3, 4, 5]
    assert json.loads((out / "latest.json").read_text())["step"] == 3
    run_training(yaml.safe_load(rp.read_text()), quiet=True)  # resume (in-process: same code path)
    got = read_log(out / "log.jsonl")
    assert [x["step"] for x in got] == list(range(1, 9))
    for k in ("loss", "value_loss", "video_loss", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in got], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    # checkpoints: safetensors + json only; the final model loads
    from curate.models.checkpoint import load_wvm

    ck = out / json.loads((out / "latest.json").read_text())["path"]
    assert {f.name for f in ck.iterdir()} == {"model.safetensors", "config.json", "optimizer.safetensors",
                                             "rng.safetensors", "trainer.json", "curate.json"}
    assert len(list((out / "checkpoints").glob("step_*"))) == 2  # keep_checkpoints
    m = load_wvm(out / "final")
    meta = json.loads((out / "final" / "curate.json").read_text())
    assert Path(meta["vae"]["dir"], "config.json").exists() and (out / meta["text_table"]).exists()
    assert Path(meta["vae"]["path"]).exists() and meta["vae"]["preset"] == "vae-small"
    assert (out / "loss.png").stat().st_size > 1000 and (out / "log.csv").exists()
    assert sum(p.numel() for p in m.parameters()) > 0


def test_ablation_switches(encoded, tmp_path):
    base = dict(steps=2, checkpoint_every=0)
    r = _recipe(encoded, tmp_path / "lam0", **base)
    r["model"] = {**r["model"], "lam": 0.0, "prefix_p": 1.0}
    run_training(r, quiet=True)
    assert all(x["video_loss"] == 0 for x in read_log(tmp_path / "lam0" / "train" / "log.jsonl"))
    r = _recipe(encoded, tmp_path / "hl", **base)
    r["model"] = {**r["model"], "head": "hlgauss", "prefix_p": 0.0}
    run_training(r, quiet=True)
    assert np.isfinite(read_log(tmp_path / "hl" / "train" / "log.jsonl")[-1]["loss"])
    r = _recipe(encoded, tmp_path / "frozen", **base)
    r["model"] = {**r["model"], "freeze_video": True}
    run_training(r, quiet=True)
    from curate.models.checkpoint import build_wvm, load_wvm
    from curate.stages.train import build_model_config

    torch.manual_seed(0)
    init = build_wvm(build_model_config(r, 64))
    trained = load_wvm(tmp_path / "frozen" / "train" / "final")
    for (k, a), b in zip(init.video.state_dict().items(), trained.video.state_dict().values()):
        assert torch.equal(a, b), k
    assert not all(torch.equal(a, b) for a, b in zip(init.value.state_dict().values(),
                                                     trained.value.state_dict().values()))
    # model.arch resizes the preset; a misspelt field is a clear recipe error
    r["model"] = {**r["model"], "arch": {"video": {"dim": 64}}}
    assert build_model_config(r, 64).video.dim == 64
    r["model"]["arch"] = {"video": {"dims": 64}}
    with pytest.raises(StageError, match="model.arch: unknown DiTConfig field"):
        build_model_config(r, 64)


def test_ray_train_two_workers(encoded, tmp_path, ray_local):
    r = _recipe(encoded, tmp_path / "dp", steps=2, checkpoint_every=2, workers=2)
    s = run_train(r, quiet=True)
    rows = read_log(tmp_path / "dp" / "train" / "log.jsonl")
    assert s["steps"] == 2 and [x["samples"] for x in rows] == [8, 16]
    assert (tmp_path / "dp" / "train" / "final" / "model.safetensors").exists()


def test_fsdp_two_workers_match_ddp_and_resume(encoded, tmp_path, ray_local):
    """train.strategy fsdp (FSDP2 per MoT layer, + activation checkpointing) takes the same
    steps as the all-reduce path, writes the same checkpoint format (EMA of the sharded
    weights included), and resumes from it."""
    from curate import atomic
    from curate.models.checkpoint import load_wvm

    kw = dict(steps=4, checkpoint_every=2, workers=2, ema_decay=0.5)
    run_train(_recipe(encoded, tmp_path / "ddp", **kw), quiet=True)
    r = _recipe(encoded, tmp_path / "fsdp", strategy="fsdp", **kw)
    r["model"] = {**r["model"], "grad_checkpointing": True}
    run_train(r, quiet=True)
    out = tmp_path / "fsdp" / "train"
    ddp, fs = read_log(tmp_path / "ddp" / "train" / "log.jsonl"), read_log(out / "log.jsonl")
    assert [x["step"] for x in fs] == [1, 2, 3, 4]
    for k in ("loss", "value_loss", "video_loss", "grad_norm"):
        assert np.allclose([x[k] for x in fs], [x[k] for x in ddp], rtol=1e-4, atol=1e-6), k
    a = load_wvm(tmp_path / "ddp" / "train" / "final").state_dict()
    b = load_wvm(out / "final").state_dict()
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)
    # resume the sharded run from its step-2 checkpoint: steps 3-4 come out the same
    atomic.write_json(out / "latest.json", {"step": 2, "path": "checkpoints/step_0000002"})
    run_train(r, quiet=True)
    again = read_log(out / "log.jsonl")
    assert [x["step"] for x in again] == [1, 2, 3, 4]
    assert np.allclose([x["loss"] for x in again], [x["loss"] for x in fs], rtol=1e-5, atol=1e-7)
    c = load_wvm(out / "final").state_dict()
    assert all(torch.allclose(b[k], c[k], atol=1e-6) for k in b)


def test_checkpoint_scores_with_curate_score(encoded, tmp_path, ray_local):
    """The final checkpoint + its recorded encoders work with the score stage."""
    import pyarrow.parquet as pq

    from curate.stage import run_stage
    from curate.stages.score import ScoreStage

    root, _ = encoded
    r = _recipe(encoded, tmp_path / "sc", steps=1, checkpoint_every=0)
    run_training(r, quiet=True)
    r["score"] = {"checkpoint": str(tmp_path / "sc" / "train" / "final"), "ingest": str(root / "ingest"),
                  "stride": 2}
    rep = run_stage(ScoreStage(tmp_path / "sc" / "quality", r))
    assert rep.exit_code == 0, rep.line()
    vals = pq.read_table(tmp_path / "sc" / "quality" / "values.parquet").to_pylist()
    assert vals and all(np.isfinite(v["value"]) for v in vals)
    # the validation hook (same engine) gives the same per-frame values for an episode
    from curate.models.checkpoint import load_wvm
    from curate.stages.train import run_validation

    model = load_wvm(tmp_path / "sc" / "train" / "final")
    r["train"]["ingest_dir"] = str(root / "ingest")
    res = run_validation(r, model, tmp_path / "sc" / "train", 1, stride=2)
    key = next(iter(res["curves"]))
    got = [v["value"] for v in vals if v["episode_key"] == key]
    assert np.allclose(got, res["curves"][key], atol=1e-5)


def test_trains_on_several_encode_dirs(encoded, tmp_path):
    """train.encode_dir may list several encode folders: their shards form one stream, their
    text tables are merged; folders encoded with another VAE are refused."""
    import shutil

    from curate.textstore import read_table, write_table

    root, _ = encoded
    enc1, enc2 = root / "encode", tmp_path / "enc2"
    shutil.copytree(enc1, enc2)
    emb = read_table(enc2 / "text")
    tasks = json.loads((enc2 / "text" / "tasks.json").read_text())
    write_table(enc2 / "text", {**emb, "k_extra": next(iter(emb.values()))}, {**tasks, "k_extra": "another task"})
    r = _recipe(encoded, tmp_path / "two", steps=2, checkpoint_every=2)
    r["train"]["encode_dir"] = [str(enc1), str(enc2)]
    run_training(r, quiet=True)
    out = tmp_path / "two" / "train"
    meta = json.loads((out / "final" / "curate.json").read_text())
    assert meta["encode_dir"] == [str(enc1.resolve()), str(enc2.resolve())]
    assert set(read_table(out / "encoders" / "text")) == set(emb) | {"k_extra"}
    # the stream spans both folders: one epoch is the samples of both
    from curate.shards import read_index

    n1 = sum(int(s["samples"]) for s in read_index(enc1))
    st = ShardStream(shard_paths(enc1) + shard_paths(enc2), 0, 4, epoch_size=2 * n1)
    assert sum(1 for _ in st._epoch(0)) == 2 * n1
    # the config hash names both folders' encodings
    from curate.stages.train import train_config_hash

    assert train_config_hash(r) != train_config_hash(_recipe(encoded, tmp_path / "two", steps=2, checkpoint_every=2))
    enc3 = tmp_path / "enc3"
    shutil.copytree(enc1, enc3)
    cfg = json.loads((enc3 / "vae" / "config.json").read_text())
    (enc3 / "vae" / "config.json").write_text(json.dumps({**cfg, "weights_sha256": "0" * 64}))
    r["output"], r["train"]["encode_dir"] = str(tmp_path / "three"), [str(enc1), str(enc3)]
    with pytest.raises(StageError, match="another VAE"):
        run_training(r, quiet=True)


def test_compiled_training_matches_eager(encoded, tmp_path):
    """train.compile: the same losses as eager (up to float rounding); the checkpoint keeps
    the model's own key names and loads back."""
    from curate.models.checkpoint import load_wvm

    logs = {}
    for c in (False, True):
        run_training(_recipe(encoded, tmp_path / str(c), steps=4, checkpoint_every=0, compile=c), quiet=True)
        logs[c] = read_log(tmp_path / str(c) / "train" / "log.jsonl")
    for k in ("loss", "grad_norm"):
        assert np.allclose([x[k] for x in logs[True]], [x[k] for x in logs[False]], rtol=1e-4), k
    a, b = (load_wvm(tmp_path / str(c) / "train" / "final").state_dict() for c in (False, True))
    assert a.keys() == b.keys()
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)


def test_ema_weights_follow_the_formula_ship_in_final_and_resume(encoded, tmp_path):
    """train.ema_decay: final/ holds the EMA of the trained weights (recomputed here from the
    per-step checkpoints, which keep the trained weights), and a run resumed from a mid-run
    checkpoint ends with the same EMA."""
    from safetensors.torch import load_file

    from curate import atomic
    from curate.models.checkpoint import build_wvm, load_wvm
    from curate.stages.ema import ema_rate
    from curate.stages.train import build_model_config

    decay, steps = 0.3, 5
    r = _recipe(encoded, tmp_path / "ema", steps=steps, checkpoint_every=1, keep_checkpoints=10, ema_decay=decay)
    run_training(r, quiet=True)
    out = tmp_path / "ema" / "train"
    torch.manual_seed(0)
    init = build_wvm(build_model_config(r, 64))
    names = [n for n, p in init.named_parameters() if p.requires_grad]
    ema = {n: init.state_dict()[n].clone() for n in names}
    for s in range(1, steps + 1):
        raw = load_file(str(out / "checkpoints" / f"step_{s:07d}" / "model.safetensors"))
        w = 1 - ema_rate(decay, s - 1)
        ema = {n: ema[n] + w * (raw[n] - ema[n]) for n in names}
        saved = load_file(str(out / "checkpoints" / f"step_{s:07d}" / "ema.safetensors"))
        assert saved.keys() == ema.keys() and all(torch.allclose(saved[n], ema[n], atol=1e-6) for n in names), s
    final = load_wvm(out / "final").state_dict()
    assert all(torch.allclose(final[n], ema[n], atol=1e-6) for n in names)
    assert not all(torch.allclose(final[n], raw[n]) for n in names)  # the shipped weights are the average
    assert json.loads((out / "final" / "curate.json").read_text())["ema_decay"] == decay
    # resume from step 2: the same EMA at the end
    atomic.write_json(out / "latest.json", {"step": 2, "path": "checkpoints/step_0000002"})
    run_training(r, quiet=True)
    again = load_wvm(out / "final").state_dict()
    assert all(torch.allclose(again[n], final[n], atol=1e-6) for n in names)
    # a checkpoint without its EMA state does not silently restart the average
    (out / "checkpoints" / "step_0000002" / "ema.safetensors").unlink()
    atomic.write_json(out / "latest.json", {"step": 2, "path": "checkpoints/step_0000002"})
    with pytest.raises(StageError, match="no ema.safetensors"):
        run_training(r, quiet=True)


def test_unreadable_shard_is_left_out_with_an_error_row(encoded, tmp_path):
    """A truncated or missing shard does not stop training mid-epoch: it is left out, recorded in
    <train>/errors.parquet (shard and reason), and `curate train` exits 3 with a one-line summary;
    with no readable shard at all it stops before training, naming each file."""
    import shutil

    import pyarrow.parquet as pq

    from curate.shards import read_index
    from curate.stages.train_data import readable_shards

    root, _ = encoded
    enc = tmp_path / "enc"
    shutil.copytree(root / "encode", enc)
    idx = read_index(enc)
    bad = enc / "shards" / idx[0]["shard"]
    bad.write_bytes(bad.read_bytes()[:700])  # cut inside the first sample
    (enc / "shards" / idx[1]["shard"]).unlink()
    shards, n, errors = readable_shards([enc])
    assert [p.name for p in shards] == [s["shard"] for s in idx[2:]] and n == sum(s["samples"] for s in idx[2:])
    assert {e.unit_id for e in errors} == {idx[0]["shard"], idx[1]["shard"]} and all(e.stage == "train" for e in errors)
    r = _recipe(encoded, tmp_path / "o", steps=2, checkpoint_every=2)
    r["train"]["encode_dir"] = str(enc)
    rp = tmp_path / "r.yaml"
    rp.write_text(yaml.safe_dump(r))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "curate.cli", "-q", "train", str(rp)], capture_output=True, text=True,
                       env=env, timeout=600)
    assert p.returncode == 3, p.stderr[-2000:]
    assert "2 unreadable shard(s) left out" in p.stderr and (tmp_path / "o" / "train" / "final").is_dir()
    rows = pq.read_table(tmp_path / "o" / "train" / "errors.parquet").to_pylist()
    assert sorted(r_["item"] for r_ in rows) == sorted(str(enc / "shards" / s["shard"]) for s in idx[:2])
    for s in idx[2:]:
        (enc / "shards" / s["shard"]).unlink()
    with pytest.raises(StageError, match="no readable training shards"):
        readable_shards([enc])
