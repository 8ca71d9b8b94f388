"""A two-node loopback Ray cluster whose nodes share no local output folder (each node has its own
worker scratch and download cache; outputs live only in the bucket) runs ingest → score → filter
from and to the bucket and gives the tables of a local run."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from curate import storage
from tests.s3.conftest import download_tree, upload_tree
from tests.s3.test_pipeline import (REPO, assert_same, checkpoint, dataset, filtered, recipe, run,  # noqa: F401
                                    tables)
from tests.train.test_train import encoded  # noqa: F401  (the tiny encoded run, a module fixture)


@pytest.mark.slow
def test_two_nodes_no_shared_output_folder(tmp_path, bucket, dataset, checkpoint, encoded, ray_local):  # noqa: F811
    from ray.cluster_utils import Cluster

    nodes = {n: tmp_path / n for n in ("head", "worker")}
    env = {n: {"CURATE_WORKER_SCRATCH": str(d / "scratch"), "CURATE_CACHE": str(d / "cache")}
           for n, d in nodes.items()}
    cluster = Cluster(initialize_head=True, connect=False,
                      head_node_args={"num_cpus": 1, "node_ip_address": "127.0.0.1", "include_dashboard": False,
                                      "env_vars": env["head"]})
    cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1", env_vars=env["worker"])
    try:
        src = upload_tree(dataset["root"], f"{bucket}/datasets/ds")
        ck = upload_tree(Path(checkpoint).parent, f"{bucket}/models/train") + "/final"
        rem = f"{bucket}/runs/cluster"
        rec = recipe(tmp_path / "r.yaml", src, rem, ck)
        penv = {**os.environ, "PYTHONPATH": str(REPO), "CURATE_SCRATCH": str(tmp_path / "driver")}
        penv.pop("RAY_ADDRESS", None)
        # `curate train --workers 2` (one rank per node) from and to the bucket
        enc_root, enc_recipe = encoded
        trec = tmp_path / "t.yaml"
        trec.write_text(yaml.safe_dump({**enc_recipe, "output": f"{bucket}/runs/cluster-train", "train": {
            "encode_dir": upload_tree(enc_root / "encode", f"{bucket}/runs/cluster-train/encode"), "steps": 2,
            "batch_size": 4, "checkpoint_every": 2, "threads": 1, "workers": 2, "cpus_per_worker": 1}}))
        for args in (["ingest", rec], ["score", rec], ["filter", f"{rem}/quality"], ["train", trec]):
            r = subprocess.run([sys.executable, "-m", "curate.cli", "--address", cluster.address, *map(str, args)],
                               env=penv, capture_output=True, text=True, timeout=400)
            assert r.returncode == 0, r.stderr
            assert "Started a local Ray instance" not in r.stderr
    finally:
        cluster.shutdown()
    # both nodes ran units (and a training rank), each under its own scratch folder, and downloaded
    # into its own cache (the training ranks: the encode folder)
    for n, d in nodes.items():
        assert any("encode" in e["names"] for e in storage.cache_entries(d / "cache")), n
        assert list((d / "scratch").glob("curate-unit-*")), n
        assert (d / "cache").is_dir(), n
        # nothing of the outputs stays on a node: the unit files went to the bucket
        assert not [p for p in (d / "scratch").rglob("*") if p.is_file()], n
    loc = tmp_path / "local"
    lrec = recipe(tmp_path / "l.yaml", dataset["root"], str(loc), str(checkpoint))
    run("-q", "ingest", lrec)
    run("-q", "score", lrec)
    run("filter", loc / "quality")
    tm = storage.read_json(f"{bucket}/runs/cluster-train/train/_manifest.json")
    assert tm["status"] == "done" and "final/model.safetensors" in tm["files"]
    got = download_tree(rem, tmp_path / "got")
    assert_same(tables(loc), tables(got))
    assert_same(filtered(loc), filtered(got))
