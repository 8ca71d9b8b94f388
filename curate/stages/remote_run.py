"""Training runs whose output lives in an object store: ``curate train`` (``output: s3://…`` or
``train.encode_dir`` in a bucket) and ``curate pretrain vae|video`` (``output: s3://…``).

* inputs in a bucket (encode folders, ingest folders, an ``init_dir``) are read from local read-only
  copies (:func:`curate.storage.local_copy`, cached by URI + ETags);
* the run's prefix is claimed like a stage's output (:func:`curate.bucket.open_remote_output`:
  ownership, lock, ``--overwrite`` deletes only listed keys); the run goes on in the driver's local
  scratch folder, filled first with the files the bucket holds from an earlier run (checkpoints,
  log), so a killed run resumes from the last checkpoint that reached the bucket;
* each checkpoint is published as it is saved (its files, then ``latest.json``, then the manifest,
  which lists every key published so far); at the end the rest, the keys of pruned checkpoints are
  deleted, and the manifest (``done``) goes last. A pretraining run publishes its deliverable
  (``pretrain/vae`` or ``pretrain/video``, ``config.json`` last) before that manifest.

One process only (``train.workers: 1``) and the WVM loop only: the ``cnn-baseline`` reads the frame
store, which stays local.
"""
from __future__ import annotations

import contextlib
import copy
import json
import logging
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Iterator

from ..bucket import open_remote_output, publish_changed, scratch_for, snapshot
from ..stage import StageError
from ..storage import LOCK, MANIFEST, _fs, is_remote, isfile, local_copy, publish, publish_tree, remove
from .train_config import TRAIN_OUTPUTS, encode_uris, model_config, train_config, train_config_hash

log = logging.getLogger(__name__)


def remote_run(recipe: dict) -> bool:
    return is_remote(recipe.get("output")) or any(is_remote(u) for u in encode_uris(recipe))


@contextlib.contextmanager
def mirrored_run(name: str, uri: str, scratch: Path, *, overwrite: bool, config_hash: str | None,
                 owned: tuple[str, ...], guarded: list) -> Iterator["Publisher"]:
    """Claim the bucket prefix ``uri`` for the run ``name`` and mirror the local folder ``scratch`` to it:
    the earlier run's files are fetched first; call the yielded Publisher's ``sync`` at each checkpoint.
    The last sync happens when the block ends without an exception. ``config_hash`` None: the run checks
    its configuration itself (against the fetched manifest)."""
    stage = SimpleNamespace(name=name, remote_out=uri, out_dir=scratch, guarded_paths=lambda: guarded)
    with open_remote_output(stage, overwrite=overwrite, config_hash=config_hash, owned=owned) as claim:
        pub = Publisher(stage, claim.prior_files)
        pub.fetch()
        yield pub
        pub.sync()


def run_remote_training(recipe: dict, run_training, *, overwrite: bool = False, quiet: bool = False) -> dict:
    """``run_training(recipe, overwrite=, quiet=, out_dir=, on_checkpoint=)`` on local copies of the
    inputs, publishing to the bucket (module docstring). Returns its summary."""
    if model_config(recipe)["preset"] == "cnn-baseline":
        raise StageError("model.preset cnn-baseline trains on the local frame store: give it a local output "
                         "(an object-store output or encode folder is for the WVM)")
    if int(train_config(recipe)["workers"]) > 1:
        raise StageError("train.workers > 1 with an object-store output or encode folder is not supported: "
                         "train with train.workers: 1, or on a shared file system")
    t = recipe.get("train") or {}
    if int(train_config(recipe)["val_every"]) and is_remote(t.get("ingest_dir") or recipe["output"]):
        raise StageError("train.val_every reads the ingest folder's frames: with an object-store output set "
                         "train.ingest_dir to a local copy of it, or train.val_every: 0")
    uris = encode_uris(recipe)
    local = copy.deepcopy(recipe)
    dirs = [str(local_copy(u)) for u in uris]
    local["train"] = {**(recipe.get("train") or {}), "encode_dir": dirs[0] if len(dirs) == 1 else dirs}
    if not is_remote(recipe["output"]):
        return run_training(local, overwrite=overwrite, quiet=quiet)
    uri = str(recipe["output"]).rstrip("/") + "/train"
    scratch = scratch_for(uri)
    with mirrored_run("train", uri, scratch, overwrite=overwrite, config_hash=train_config_hash(local),
                      owned=TRAIN_OUTPUTS, guarded=[("encode folder", u) for u in uris]) as pub:
        summary = run_training(local, quiet=quiet, out_dir=scratch, on_checkpoint=pub.sync)
    if summary.get("plot"):  # the scratch folder is gone: name the published plot
        summary["plot"] = f"{uri}/{Path(summary['plot']).name}"
    return summary


def run_remote_pretrain(recipe: dict, which: str, run_fn: Callable[..., dict], run_files: tuple[str, ...], *,
                        overwrite: bool = False, quiet: bool = False) -> dict:
    """``curate pretrain vae|video`` (``which``) with ``output: s3://…``: ``run_fn(recipe, overwrite=, quiet=,
    on_checkpoint=)`` on a local recipe whose output is a scratch folder and whose bucket inputs are local
    copies; the run folder ``<output>/pretrain/_runs/<which>`` is mirrored to the bucket as it goes and the
    deliverable ``<output>/pretrain/<which>`` is published before the run's last manifest."""
    out = str(recipe["output"]).rstrip("/")
    root = scratch_for(out)
    local = copy.deepcopy(recipe)
    local["output"] = str(root)
    pre = local.setdefault("pretrain", {})
    sec = dict(pre.get(which) or {})
    if which == "vae":
        ing = sec.get("ingest_dir") or f"{out}/ingest"
        sec["ingest_dir"] = [str(local_copy(u)) for u in ([ing] if isinstance(ing, str) else ing)]
        inputs = [("ingest folder", u) for u in ([ing] if isinstance(ing, str) else ing)]
    else:
        enc = sec.get("encode_dir") or f"{out}/pretrain/encode"
        if not isfile(f"{enc}/shards/index.json"):
            raise StageError(f"{enc}: no pretraining windows; run `curate pretrain video` (it encodes first) "
                             "or `curate fit`")
        sec["encode_dir"] = str(local_copy(enc))
        if sec.get("init_dir"):
            sec["init_dir"] = str(local_copy(sec["init_dir"]))
        inputs = [("encode folder", enc)]
    pre[which] = sec
    uri, made = f"{out}/pretrain/{which}", root / "pretrain" / which
    shutil.rmtree(made, ignore_errors=True)
    if not overwrite and isfile(f"{uri}/config.json"):  # lets the run see it is done (or replace it)
        made.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(local_copy(uri), made, copy_function=shutil.copyfile)  # writable: not the cache's mode
    with mirrored_run(f"pretrain-{which}", f"{out}/pretrain/_runs/{which}", root / "pretrain" / "_runs" / which,
                      overwrite=overwrite, config_hash=None, owned=run_files, guarded=inputs) as pub:
        summary = run_fn(local, overwrite=overwrite, quiet=quiet, on_checkpoint=pub.sync)
        if not summary.get("skipped"):
            _name_bucket_inputs(made / "config.json", f"{out}/pretrain/_runs/{which}", [u for _, u in inputs])
            publish_tree(made, uri, last=("config.json",))
    shutil.rmtree(root, ignore_errors=True)
    summary["out"] = uri
    if summary.get("plot"):
        summary["plot"] = f"{out}/pretrain/_runs/{which}/{Path(summary['plot']).name}"
    return summary


def _name_bucket_inputs(config: Path, run_uri: str, input_uris: list[str]) -> None:
    """A deliverable's provenance names the bucket's run and inputs, not this machine's scratch and cache."""
    d = json.loads(config.read_text())
    prov = d.get("provenance") or d.get("curate") or {}  # the VAE's block; the Wan DiT folder's
    prov["run"] = run_uri
    if "ingest" in prov:
        prov["ingest"] = input_uris
    if "encode" in prov:
        prov["encode"] = input_uris[0]
    config.write_text(json.dumps(d, indent=2, sort_keys=True))


class Publisher:
    """Mirrors the local run folder (``stage.out_dir``) to the bucket (``stage.remote_out``): changed
    files up (:func:`curate.bucket.publish_changed`, in path order, so a checkpoint's files go before the
    ``latest.json`` that names it), keys of files gone locally (pruned checkpoints) deleted — only keys this
    run or the earlier one listed — and the manifest last, listing what the bucket holds."""

    def __init__(self, stage, prior: list[str]):
        self.stage = stage
        self.ours = set(prior)  # keys the bucket's manifest lists (ours to replace or delete)
        self.sent: dict[str, tuple[int, int]] = {}

    def fetch(self) -> None:
        """The earlier run's files (what the manifest listed) into the scratch folder."""
        fs, p = _fs(self.stage.remote_out)
        for rel in sorted(self.ours - {LOCK}):
            dest = Path(self.stage.out_dir) / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            fs.get_file(f"{p}/{rel}", str(dest))
        self.sent = snapshot(self.stage)
        if self.ours - {MANIFEST}:
            log.info("%s: %d files of an earlier run fetched to resume from", self.stage.remote_out, len(self.ours) - 1)

    def sync(self) -> None:
        self.ours |= set(publish_changed(self.stage, self.sent))
        self.sent = snapshot(self.stage)
        gone = sorted(r for r in self.ours - set(self.sent) if r != MANIFEST)
        remove(self.stage.remote_out, gone)
        self.ours -= set(gone)
        m = json.loads((Path(self.stage.out_dir) / MANIFEST).read_text())
        m["files"] = sorted(self.ours | {MANIFEST})  # what the bucket holds of this run (running or done)
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(m, f, indent=2, sort_keys=True)
        try:
            publish(f.name, f"{self.stage.remote_out}/{MANIFEST}")
        finally:
            Path(f.name).unlink(missing_ok=True)
