"""``curate train`` against an object store (``output: s3://…`` or ``train.encode_dir`` in a bucket).

* the encode folders in a bucket are read from local read-only copies (:func:`curate.storage.local_copy`,
  cached by URI + ETags);
* an output in a bucket is claimed like a stage's (:func:`curate.bucket.open_remote_output`: ownership,
  lock, ``--overwrite`` deletes only listed keys); training runs in the driver's local scratch folder,
  filled first with the files the bucket holds from an earlier run (checkpoints, log, encoders), so a
  killed run resumes from the last checkpoint that reached the bucket;
* each checkpoint is published as it is saved (its files, then ``latest.json``, then the manifest,
  which lists every key published so far); at the end the rest, the keys of pruned checkpoints are
  deleted, and the manifest (``done``) goes last.

One process only (``train.workers: 1``) and the WVM loop only: the ``cnn-baseline`` reads the frame
store, which stays local.
"""
from __future__ import annotations

import copy
import json
import logging
import tempfile
from pathlib import Path
from types import SimpleNamespace

from ..bucket import open_remote_output, publish_changed, scratch_for, snapshot
from ..stage import StageError
from ..storage import LOCK, MANIFEST, _fs, is_remote, local_copy, publish, remove
from .train_config import TRAIN_OUTPUTS, encode_uris, model_config, train_config, train_config_hash

log = logging.getLogger(__name__)



def remote_run(recipe: dict) -> bool:
    return is_remote(recipe.get("output")) or any(is_remote(u) for u in encode_uris(recipe))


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
    stage = SimpleNamespace(name="train", remote_out=uri, out_dir=scratch,
                            guarded_paths=lambda: [("encode folder", u) for u in uris])
    with open_remote_output(stage, overwrite=overwrite, config_hash=train_config_hash(local),
                            owned=TRAIN_OUTPUTS) as claim:
        pub = Publisher(stage, claim.prior_files)
        pub.fetch()
        summary = run_training(local, quiet=quiet, out_dir=scratch, on_checkpoint=pub.sync)
        pub.sync()
    if summary.get("plot"):  # the scratch folder is gone: name the published plot
        summary["plot"] = f"{uri}/{Path(summary['plot']).name}"
    return summary


class Publisher:
    """Mirrors the local training folder (``stage.out_dir``) to the bucket (``stage.remote_out``): changed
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
