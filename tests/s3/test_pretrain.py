"""`curate pretrain` and `curate fit` with the output in a bucket (moto's S3 server on loopback): the
pretraining run is mirrored as it goes, a SIGKILLed run resumes from the bucket onto the losses of an
uninterrupted local run, the deliverable lands where the contract says, and `curate fit` runs every
step from and to the bucket, ready for `curate score`."""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from curate.cli import main
from curate.stages.train import read_log
from tests.encode._data import tiny_recipe
from tests.pretrain.test_fit import fit_recipe
from tests.pretrain.test_pretrain import VAE, _ingest
from tests.s3.conftest import download_tree, upload_tree

REPO = Path(__file__).resolve().parents[2]


def _keys(uri: str) -> list[str]:
    import fsspec.core

    fs, p = fsspec.core.url_to_fs(uri)
    fs.invalidate_cache()
    return sorted(k[len(p.rstrip("/")) + 1:] for k in fs.find(p))


def test_pretrain_vae_to_a_bucket_resumes_after_sigkill(tmp_path, bucket):
    from safetensors.torch import load_file

    from curate.errors import OutputRefused
    from curate.stages.pretrain import run_pretrain_vae

    root = _ingest(tmp_path / "d")
    ref = copy.deepcopy(tiny_recipe(root))
    ref["output"] = str(tmp_path / "ref")
    ref["pretrain"] = {"vae": {**VAE, "ingest_dir": str(root / "ingest")}}
    run_pretrain_vae(ref, quiet=True)
    want = read_log(tmp_path / "ref" / "pretrain" / "_runs" / "vae" / "log.jsonl")

    out = f"{bucket}/runs/p"
    upload_tree(root / "ingest", f"{out}/ingest")
    rem = copy.deepcopy(ref)
    rem["output"] = out
    rem["pretrain"] = {"vae": dict(VAE)}  # reads <output>/ingest from the bucket
    rp = tmp_path / "r.yaml"
    rp.write_text(yaml.safe_dump(rem))
    env = dict(os.environ, CURATE_TRAIN_KILL_AT_STEP="3", PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "curate.cli", "pretrain", "vae", str(rp), "-q"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -9, p.stderr[-2000:]
    run = f"{out}/pretrain/_runs/vae"
    got = download_tree(run, tmp_path / "killed")
    m = json.loads((got / "_manifest.json").read_text())
    assert m["status"] == "running" and json.loads((got / "latest.json").read_text())["step"] == 2
    assert "checkpoints/step_0000002/model.safetensors" in m["files"]
    assert not [k for k in _keys(out) if k.startswith("pretrain/vae/")]  # the deliverable comes at the end

    res = CliRunner().invoke(main, ["pretrain", "vae", str(rp), "-q"], catch_exceptions=False)  # resumes
    assert res.exit_code == 0, res.output
    assert f"-> {out}/pretrain/vae " in res.output
    got = download_tree(run, tmp_path / "got")
    log = read_log(got / "log.jsonl")
    assert [x["step"] for x in log] == list(range(1, 7))
    for k in ("loss", "reconstruction", "grad_norm", "lr"):
        assert np.allclose([x[k] for x in log], [x[k] for x in want], rtol=1e-5, atol=1e-7), k
    m = json.loads((got / "_manifest.json").read_text())
    assert m["status"] == "done" and m["resumed_from_step"] == 2
    assert sorted(m["files"]) == _keys(run)  # the bucket holds exactly what the manifest lists
    assert m["inputs"]["ingest"] == [f"{out}/ingest"], m["inputs"]  # not this machine's cached copy
    assert not [k for k in _keys(out) if ".tmp-" in k]
    dest = download_tree(f"{out}/pretrain/vae", tmp_path / "vae")
    a = load_file(str(tmp_path / "ref" / "pretrain" / "vae" / "model.safetensors"))
    b = load_file(str(dest / "model.safetensors"))
    assert a.keys() == b.keys() and all(np.allclose(a[k].numpy(), b[k].numpy(), atol=1e-6) for k in a)
    cfg = json.loads((dest / "config.json").read_text())
    assert cfg["spatial_compression"] == 8
    assert cfg["provenance"]["run"] == run and cfg["provenance"]["ingest"] == [f"{out}/ingest"]
    assert not [v for v in cfg["provenance"].values() if isinstance(v, str) and v.startswith("/")], cfg["provenance"]
    # a rerun is a no-op; another configuration is refused; --overwrite replaces only the run's keys
    assert run_pretrain_vae(rem, quiet=True)["skipped"]
    other = copy.deepcopy(rem)
    other["pretrain"]["vae"]["lr"] = 1e-4
    with pytest.raises(OutputRefused, match="another configuration"):
        run_pretrain_vae(other, quiet=True)
    s = run_pretrain_vae({**other, "pretrain": {"vae": {**other["pretrain"]["vae"], "steps": 2}}}, overwrite=True,
                         quiet=True)
    assert s["steps"] == 2 and not s.get("skipped")
    assert [x["step"] for x in read_log(download_tree(run, tmp_path / "again") / "log.jsonl")] == [1, 2]


@pytest.mark.slow
def test_fit_from_and_to_a_bucket_then_score(tmp_path, bucket, ray_local):
    """`curate fit` with sources and output in the bucket: ingest, pretrain vae, pretrain encode,
    pretrain video, encode and train all read and write there; the checkpoint scores from the bucket;
    a rerun skips every step."""
    import pyarrow.parquet as pq

    from curate.synth.generator import run_synth

    kw = dict(fps=10, resolution=(32, 32), codec="libx264", length_range=(10, 13))
    run_synth(tmp_path / "expert", episodes=3, seed=0, types=("expert",), **kw)
    upload_tree(tmp_path / "expert", f"{bucket}/data/expert")
    out = f"{bucket}/runs/fit"
    recipe = fit_recipe(out, [{"name": "expert", "format": "lerobot", "path": f"{bucket}/data/expert", "fps": 5}])
    rp = tmp_path / "r.yaml"
    rp.write_text(yaml.safe_dump(recipe))
    res = CliRunner().invoke(main, ["fit", str(rp), "-q"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert f"fit: value model ready: {out}/train/final" in res.output
    keys = _keys(out)
    fit = json.loads(download_tree(out, tmp_path / "got").joinpath("fit.json").read_text())["steps"]
    assert [fit[k]["status"] for k in ("ingest", "pretrain vae", "pretrain encode", "pretrain video", "encode",
                                       "train")] == ["done"] * 6
    for k in ("pretrain/vae/config.json", "pretrain/vae/model.safetensors",
              "pretrain/video/diffusion_pytorch_model.safetensors.index.json", "pretrain/encode/_manifest.json",
              "encode/_manifest.json", "train/final/model.safetensors", "train/_manifest.json"):
        assert k in keys, k
    assert not [k for k in keys if ".tmp-" in k] and not (REPO / "s3:").exists()
    got = tmp_path / "got"
    man = json.loads((got / "train" / "_manifest.json").read_text())
    assert man["config"]["model"]["wan_dir"] == f"{out}/pretrain/video" and man["config"]["model"]["video_init"] == "wan"
    assert json.loads((got / "pretrain" / "video" / "config.json").read_text())["curate"]["encode"] == \
        f"{out}/pretrain/encode"
    enc_vae = json.loads((got / "encode" / "vae" / "config.json").read_text())
    assert enc_vae["weights_sha256"] == json.loads((got / "pretrain" / "vae" / "config.json").read_text())["weights_sha256"]
    res = CliRunner().invoke(main, ["score", str(rp), "-q", "--checkpoint", f"{out}/train/final", "--stride", "2"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    vals = pq.read_table(download_tree(f"{out}/quality", tmp_path / "q") / "values.parquet").to_pylist()
    assert vals and all(np.isfinite(v["value"]) for v in vals)
    res = CliRunner().invoke(main, ["fit", str(rp), "-q"], catch_exceptions=False)  # a rerun skips every step
    assert res.exit_code == 0, res.output
    fit = json.loads(download_tree(out, tmp_path / "got2").joinpath("fit.json").read_text())["steps"]
    assert [fit[k]["status"] for k in ("pretrain vae", "pretrain video", "train")] == ["skipped (done)"] * 3
    assert len((tmp_path / "got2" / "train" / "log.jsonl").read_text().splitlines()) == 3
