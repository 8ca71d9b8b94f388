"""The URI layer against the S3 server: publish, cached copies, output ownership in a bucket, and
model weights (model.vae_path) from a bucket."""
from __future__ import annotations

import fsspec.core
import pytest

from curate import storage
from curate.bucket import RemoteLock, preflight_remote
from curate.outputs import OutputRefused
from tests.s3.conftest import upload_tree


def _put(uri: str, data: bytes) -> None:
    fs, p = fsspec.core.url_to_fs(uri)
    fs.pipe_file(p, data)
    fs.invalidate_cache()


def test_uri_helpers(tmp_path, bucket):
    assert storage.is_remote(f"{bucket}/x") and not storage.is_remote(tmp_path) and not storage.is_remote("file:///a")
    assert storage.join(bucket, "a", "b") == f"{bucket}/a/b"
    f = tmp_path / "f.bin"
    f.write_bytes(b"x" * 1000)
    storage.publish(f, f"{bucket}/out/f.bin")
    assert storage.listing(f"{bucket}/out").keys() == {"f.bin"}  # the temporary key is gone
    a = storage.local_copy(f"{bucket}/out/f.bin")
    assert a.read_bytes() == b"x" * 1000 and storage.local_copy(f"{bucket}/out/f.bin") == a  # cached
    _put(f"{bucket}/out/f.bin", b"changed")
    b = storage.local_copy(f"{bucket}/out/f.bin")
    assert b != a and b.read_bytes() == b"changed"  # keyed by ETag: a new object, a new copy
    assert not b.stat().st_mode & 0o222  # read-only


def test_cache_prune_deletes_least_recently_used_entries_only(tmp_path, bucket, monkeypatch):
    import os
    import time

    from click.testing import CliRunner

    from curate.cli import main

    monkeypatch.setenv("CURATE_CACHE", str(tmp_path / "cache"))
    paths = {}
    for i, (name, size) in enumerate((("a", 1000), ("b", 2000), ("c", 3000))):
        _put(f"{bucket}/o/{name}.bin", b"x" * size)
        paths[name] = storage.local_copy(f"{bucket}/o/{name}.bin")
        os.utime(paths[name].parent, (time.time() - 100 + i, time.time() - 100 + i))  # a, b, c in that order
    assert storage.local_copy(f"{bucket}/o/a.bin") == paths["a"]  # a hit: a is now the most recent
    (tmp_path / "cache" / "notes").mkdir()
    (tmp_path / "cache" / "notes" / "mine.txt").write_text("not curate's")
    r = CliRunner().invoke(main, ["cache"])
    assert r.exit_code == 0 and "3 entries, 0.000 GB" in r.output
    r = CliRunner().invoke(main, ["cache", "--prune", "--max-gb", "0.000004", "--dry-run"])
    assert r.exit_code == 0 and "would delete 1 entries" in r.output and all(p.exists() for p in paths.values())
    r = CliRunner().invoke(main, ["cache", "--prune", "--max-gb", "0.000004"])  # 6000 bytes -> at most 4000
    assert r.exit_code == 0 and "deleted 1 entries" in r.output, r.output
    assert not paths["b"].exists() and paths["a"].exists() and paths["c"].exists()
    r = CliRunner().invoke(main, ["cache", "--prune"])
    assert r.exit_code == 0 and "deleted 2 entries" in r.output
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["notes"]  # never what curate did not write
    assert storage.local_copy(f"{bucket}/o/b.bin").read_bytes() == b"x" * 2000  # fetched again when needed
    r = CliRunner().invoke(main, ["cache", "--max-gb", "1"])
    assert r.exit_code == 2 and "go with --prune" in r.output


def test_checkpoint_copy_brings_its_encoders(tmp_path, bucket):
    (tmp_path / "train" / "final").mkdir(parents=True)
    (tmp_path / "train" / "final" / "config.json").write_text("{}")
    (tmp_path / "train" / "encoders" / "vae").mkdir(parents=True)
    (tmp_path / "train" / "encoders" / "vae" / "config.json").write_text("{}")
    (tmp_path / "train" / "step_5").mkdir()
    (tmp_path / "train" / "step_5" / "big.bin").write_bytes(b"0" * 100)
    upload_tree(tmp_path / "train", f"{bucket}/train")
    ck = storage.local_copy(f"{bucket}/train/final", siblings=("encoders",))
    assert (ck / "config.json").is_file() and (ck.parent / "encoders" / "vae" / "config.json").is_file()
    assert not (ck.parent / "step_5").exists()  # only the checkpoint and its encoders


def test_output_ownership_in_a_bucket(bucket):
    _put(f"{bucket}/users/notes.txt", b"mine")
    with pytest.raises(OutputRefused, match="curate did not write it"):
        preflight_remote(f"{bucket}/users", "ingest", [], overwrite=True, config_hash="x")
    _put(f"{bucket}/q/_manifest.json", b'{"stage": "score", "config_hash": "a", "files": ["_manifest.json"]}')
    with pytest.raises(OutputRefused, match="not ingest output"):
        preflight_remote(f"{bucket}/q", "ingest", [], overwrite=True, config_hash="x")
    with pytest.raises(OutputRefused, match="another configuration"):
        preflight_remote(f"{bucket}/q", "score", [], overwrite=False, config_hash="b")
    with pytest.raises(OutputRefused, match="inside or contains"):
        preflight_remote(f"{bucket}/src/out", "ingest", [("source", f"{bucket}/src")], overwrite=False,
                                 config_hash="b")


def test_the_bucket_lock_has_one_winner(bucket):
    """Eight runs taking one output's lock in the same instant: the conditional create lets exactly
    one in; the others are refused in one line. A gone holder's lock is taken over."""
    import json
    import threading

    uri = f"{bucket}/out"
    start, won, refused = threading.Barrier(8), [], []

    def take():
        lock = RemoteLock(uri)
        start.wait()
        try:
            lock.__enter__()
            won.append(lock)
        except OutputRefused as e:
            refused.append(str(e))

    threads = [threading.Thread(target=take) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and len(refused) == 7, (len(won), refused)
    assert all("being written by another curate run" in m or "at the same moment" in m for m in refused)
    assert storage.read_json(f"{uri}/_lock.json")["nonce"] == won[0].me["nonce"]
    won[0].__exit__(None, None, None)
    assert storage.read_json(f"{uri}/_lock.json") is None
    # a lock left by a process that is gone (this host, a pid that does not run) is taken over
    import socket

    _put(f"{uri}/_lock.json", json.dumps({"pid": 2 ** 22 + 17, "host": socket.gethostname(), "nonce": "x"}).encode())
    with RemoteLock(uri) as lock:
        assert storage.read_json(f"{uri}/_lock.json")["nonce"] == lock.me["nonce"]


def test_overwrite_deletes_only_listed_keys(tmp_path, bucket, ray_local):
    """--overwrite of a stage output in a bucket: the keys its manifest lists go, a user's key stays."""
    from curate.stage import Plan, RunOptions, Stage, Unit, UnitResult, Worker, run_stage

    class W(Worker):
        def __init__(self, stage):
            self.stage = stage

        def run(self, unit):
            (self.stage.out_dir / "parts").mkdir(parents=True, exist_ok=True)
            (self.stage.out_dir / "parts" / f"{unit.id}.txt").write_text(unit.payload)
            return UnitResult(unit.id, ok=True, items_ok=1, outputs=[f"parts/{unit.id}.txt"])

    class S(Stage):
        name = "toy"
        owned_outputs = ("parts",)

        def __init__(self, out, n):
            super().__init__(out)
            self.n = n

        def config(self):
            return {"n": self.n}

        def plan(self):
            return Plan([Unit(f"u{i}", f"p{i}") for i in range(self.n)])

        def make_worker(self):
            return W(self)

    out = f"{bucket}/toy"
    rep = run_stage(S(out, 3), RunOptions(quiet=True))
    assert rep.exit_code == 0 and rep.units_ok == 3
    keys = storage.listing(out)
    assert {"parts/u0.txt", "parts/u1.txt", "parts/u2.txt", "_manifest.json", "errors.parquet"} <= keys.keys()
    assert not any(storage.is_temp_key(k) for k in keys) and "_lock.json" not in keys
    assert run_stage(S(out, 3), RunOptions(quiet=True)).units_skipped == 3  # the ledger in the bucket
    _put(f"{out}/parts/user.txt", b"not curate's")
    with pytest.raises(OutputRefused, match="another configuration"):
        run_stage(S(out, 2), RunOptions(quiet=True))
    rep = run_stage(S(out, 2), RunOptions(quiet=True, overwrite=True))
    assert rep.units_ok == 2 and rep.units_skipped == 0
    keys = storage.listing(out)
    assert "parts/user.txt" in keys and "parts/u2.txt" not in keys and "parts/u0.txt" in keys


def test_vae_path_from_a_bucket(tmp_path, bucket, monkeypatch):
    import torch

    from curate import textstore

    textstore.save_vae(tmp_path / "pre", {"vae": "vae-small"}, 3, "window")  # a `curate pretrain vae`-like folder
    uri = upload_tree(tmp_path / "pre", f"{bucket}/models/vae")
    ref, _ = textstore.load_vae(tmp_path / "pre")
    for limit, d in ((1 << 40, "copied"), (0, "external")):  # small weights are copied, big ones referenced
        monkeypatch.setattr(textstore, "COPY_WEIGHTS_MAX", limit)
        info = textstore.save_vae(tmp_path / d, {"vae": "vae-small", "vae_path": uri}, 0, "window")
        assert info["weights"] == ("external" if limit == 0 else "model.safetensors")
        vae, _ = textstore.load_vae(tmp_path / d)
        for a, b in zip(ref.state_dict().values(), vae.state_dict().values()):
            assert torch.equal(a, b)
    # another node: the cached path is not there; the config's weights_uri brings it back
    import json
    import shutil

    info = json.loads((tmp_path / "external" / "config.json").read_text())
    assert info["weights_uri"] == f"{uri}/model.safetensors"
    shutil.rmtree(storage.cache_root())
    vae, _ = textstore.load_vae(tmp_path / "external")
    assert torch.equal(next(iter(vae.state_dict().values())), next(iter(ref.state_dict().values())))


def test_cli_refuses_before_ray(tmp_path, bucket):
    """A source URI with nothing behind it, or an output prefix curate did not write: one line, exit 2,
    before Ray starts."""
    from click.testing import CliRunner

    from curate.cli import main

    r = CliRunner().invoke(main, ["ingest", "--source", f"lerobot:{bucket}/nothing", "--out", f"{bucket}/o",
                                  "--no-encode"])
    assert r.exit_code == 2 and "no source can be read" in r.output and "no such object or prefix" in r.output
    assert "Traceback" not in r.output
    _put(f"{bucket}/users/ingest/notes.txt", b"mine")
    _put(f"{bucket}/ds/meta/info.json", b"{}")
    r = CliRunner().invoke(main, ["ingest", "--source", f"lerobot:{bucket}/ds", "--out", f"{bucket}/users",
                                  "--no-encode"])
    assert r.exit_code == 2 and "curate did not write it" in r.output, r.output
    assert "Started a local Ray" not in r.output


def test_missing_checkpoint_uri_is_one_line(tmp_path, bucket):
    import yaml
    from click.testing import CliRunner

    from curate.cli import main

    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump({"output": f"{bucket}/run", "sources": [{"name": "d", "format": "lerobot",
                                                                         "path": f"{bucket}/d"}]}))
    r = CliRunner().invoke(main, ["score", str(rec), "--checkpoint", f"{bucket}/models/none"])
    assert r.exit_code == 2 and "no such object or prefix" in r.output and "Traceback" not in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1


def test_local_output_beside_bucket_inputs(tmp_path, bucket, monkeypatch):
    """A URI among the guarded inputs is never taken for a local folder (not even below the cwd)."""
    from curate import outputs

    monkeypatch.chdir(tmp_path)
    outputs.check_location(".", [("source dataset root of 'ds'", f"{bucket}/ds")])
    with pytest.raises(OutputRefused):
        outputs.check_location(tmp_path / "src" / "out", [("source", tmp_path / "src")])
