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

The ``cnn-baseline`` reads the frame store instead of encode folders: ``train.ingest_dir`` (default
<output>/ingest), from a cached copy when it is in a bucket. A finished run's ``final/curate.json``
names the bucket's folders, not this machine's scratch and cache paths.

``train.workers > 1`` (:func:`run_remote_group`): the driver holds the claim while each Ray Train rank
works in a folder of its own (nodes share no folder) filled with the earlier run's files; rank 0
publishes as above (:func:`run_remote_rank`).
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

from ..bucket import open_remote_output, publish_changed, rank_scratch, scratch_for, snapshot
from ..stage import StageError
from ..storage import (LOCK, MANIFEST, _fs, is_remote, isfile, join, local_copy, publish, publish_tree, read_json,
                       remove, rename_paths)
from .train_cnn import _config_hash as cnn_config_hash, run_cnn_training
from .train_launch import launch
from .train_config import TRAIN_OUTPUTS, encode_uris, model_config, train_config, train_config_hash

log = logging.getLogger(__name__)


def _cnn(recipe: dict) -> bool:
    return model_config(recipe)["preset"] == "cnn-baseline"


def _inputs(recipe: dict) -> tuple[str, list[str]]:
    """(what, URIs or paths) a training run reads: the encode folders, or the frame store the
    cnn-baseline trains on (``train.ingest_dir`` or <output>/ingest)."""
    if _cnn(recipe):
        return "ingest folder", [str((recipe.get("train") or {}).get("ingest_dir") or join(recipe["output"], "ingest"))]
    return "encode folder", encode_uris(recipe)


def _guarded(recipe: dict) -> list[tuple[str, str]]:
    what, uris = _inputs(recipe)
    return [(what, u) for u in uris]


def _published_plot(summary: dict, uri: str) -> dict:
    """The summary naming the plot published under ``uri`` (the local scratch folder is gone)."""
    if summary.get("plot"):
        summary["plot"] = f"{uri}/{Path(summary['plot']).name}"
    return summary


def remote_run(recipe: dict) -> bool:
    return is_remote(recipe.get("output")) or any(is_remote(u) for u in _inputs(recipe)[1])


def _run_stage(name: str, uri: str, scratch: Path, guarded: list) -> SimpleNamespace:
    """What :func:`curate.bucket.open_remote_output` and :class:`Publisher` read of a stage."""
    return SimpleNamespace(name=name, remote_out=uri, out_dir=scratch, guarded_paths=lambda: guarded)


@contextlib.contextmanager
def mirrored_run(name: str, uri: str, scratch: Path, *, overwrite: bool, config_hash: str | None,
                 owned: tuple[str, ...], guarded: list, where: dict[str, str]) -> Iterator["Publisher"]:
    """Claim the bucket prefix ``uri`` for the run ``name`` and mirror the local folder ``scratch`` to it:
    the earlier run's files are fetched first; call the yielded Publisher's ``sync`` at each checkpoint.
    The last sync happens when the block ends without an exception. ``config_hash`` None: the run checks
    its configuration itself (against the fetched manifest). ``where``: {local folder: URI}, the paths
    the published manifest names by their URIs."""
    stage = _run_stage(name, uri, scratch, guarded)
    with open_remote_output(stage, overwrite=overwrite, config_hash=config_hash, owned=owned) as claim:
        pub = Publisher(stage, claim.prior_files, where)
        pub.fetch()
        yield pub
        pub.sync()


def local_inputs(recipe: dict) -> tuple[dict, dict[str, str]]:
    """The recipe with its training inputs in a bucket (the encode folders; the cnn-baseline's frame
    store) replaced by this machine's cached copies, and {copy: URI} of those copies."""
    what, uris = _inputs(recipe)
    if not any(is_remote(u) for u in uris):
        return recipe, {}
    copies = {u: str(local_copy(u)) for u in uris}
    t = {**(recipe.get("train") or {}), ("ingest_dir" if what == "ingest folder" else "encode_dir"):
         copies[uris[0]] if len(uris) == 1 else list(copies.values())}
    return {**copy.deepcopy(recipe), "train": t}, _copies_to_uris(copies)


def _copies_to_uris(copies: dict[str, str]) -> dict[str, str]:
    """{URI: its cached copy} → {resolved copy: URI} (what :func:`name_bucket_paths` renames), URIs only."""
    return {str(Path(c).resolve()): u for u, c in copies.items() if is_remote(u)}


def _check_validation(recipe: dict) -> None:
    t = recipe.get("train") or {}
    if not _cnn(recipe) and int(train_config(recipe)["val_every"]) and is_remote(t.get("ingest_dir") or recipe["output"]):
        raise StageError("train.val_every reads the ingest folder's frames: with an object-store output set "
                         "train.ingest_dir to a local copy of it, or train.val_every: 0")


def run_remote_training(recipe: dict, *, overwrite: bool = False, quiet: bool = False) -> dict:
    """One process: the WVM loop (:func:`curate.stages.train.run_training`) or the cnn-baseline's, both
    called as ``fn(recipe, overwrite=, quiet=, out_dir=, on_checkpoint=)``, on local copies of the inputs,
    publishing to the bucket (module docstring). Returns the run's summary."""
    from .train import run_training  # why local: a true cycle — train imports this module

    _check_validation(recipe)
    cnn = _cnn(recipe)
    fn = run_cnn_training if cnn else run_training
    local, where = local_inputs(recipe)
    if not is_remote(recipe["output"]):
        return fn(local, overwrite=overwrite, quiet=quiet)
    uri = join(recipe["output"], "train")
    scratch = scratch_for(uri)
    chash = cnn_config_hash(local) if cnn else train_config_hash(local)
    where = {str(scratch.resolve()): uri, **where}
    with mirrored_run("train", uri, scratch, overwrite=overwrite, config_hash=chash, owned=TRAIN_OUTPUTS,
                      guarded=_guarded(recipe), where=where) as pub:
        summary = fn(local, overwrite=False, quiet=quiet, out_dir=scratch, on_checkpoint=pub.sync)
        name_bucket_paths(scratch / "final" / "curate.json", where)
    return _published_plot(summary, uri)


def run_remote_group(recipe: dict, *, overwrite: bool = False, quiet: bool = False) -> dict:
    """``train.workers > 1`` with ``output: s3://…``: the driver claims the run's prefix (lock, ownership,
    ``--overwrite``) and holds it while the Ray Train ranks run :func:`run_remote_rank` — each in a folder
    of its own, as nodes share no folder — then returns the summary of the manifest rank 0 published."""
    _check_validation(recipe)
    t = train_config(recipe)
    uri = join(recipe["output"], "train")
    scratch = scratch_for(uri)
    stage = _run_stage("train", uri, scratch, _guarded(recipe))
    local_inputs(recipe)  # the copies on the driver's node, once: its ranks find them done
    with open_remote_output(stage, overwrite=overwrite, config_hash=train_config_hash(recipe),
                            owned=TRAIN_OUTPUTS) as claim:
        launch(recipe, t, scratch, int(t["workers"]), quiet, remote={"uri": uri, "prior": claim.prior_files})
    return _published_plot(dict((read_json(f"{uri}/{MANIFEST}") or {}).get("summary") or {}), uri)


def run_remote_rank(recipe: dict, where: dict[str, str], remote: dict, rank: int, world: int, quiet: bool) -> None:
    """One rank of :func:`run_remote_group` (``recipe``: its inputs already this node's cached copies,
    ``where``: {copy: URI}): a folder of this rank's own filled with the earlier run's files (the
    checkpoint every rank resumes from); rank 0 publishes each checkpoint as it is saved and, at the
    end, the rest and the manifest (last)."""
    from .train import run_training  # why local: a true cycle — train imports this module

    uri = remote["uri"]
    folder = rank_scratch(uri, rank)
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    where = {str(folder.resolve()): uri, **where}
    pub = Publisher(_run_stage("train", uri, folder, []), remote["prior"], where)
    try:
        pub.fetch()
        run_training(recipe, quiet=quiet, rank=rank, world=world, out_dir=folder,
                     on_checkpoint=pub.sync if rank == 0 else None)
        if rank == 0:
            name_bucket_paths(folder / "final" / "curate.json", where)
            pub.sync()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def name_bucket_paths(path: Path, where: dict[str, str]) -> None:
    """Rewrite the JSON file ``path`` so that it names the bucket's URIs instead of the local folders
    of ``where`` (the run's scratch, the cached copies of its inputs)."""
    if path.is_file():
        path.write_text(json.dumps(rename_paths(json.loads(path.read_text()), where), indent=2))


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
        uris = [ing] if isinstance(ing, str) else list(ing)
        copies = {u: str(local_copy(u)) for u in uris}
        sec["ingest_dir"] = list(copies.values())
        inputs = [("ingest folder", u) for u in copies]
    else:
        enc = sec.get("encode_dir") or f"{out}/pretrain/encode"
        if not isfile(f"{enc}/shards/index.json"):
            raise StageError(f"{enc}: no pretraining windows; run `curate pretrain video` (it encodes first) "
                             "or `curate fit`")
        copies = {enc: str(local_copy(enc))}
        if sec.get("init_dir"):
            copies[sec["init_dir"]] = str(local_copy(sec["init_dir"]))
            sec["init_dir"] = copies[sec["init_dir"]]
        sec["encode_dir"] = copies[enc]
        inputs = [("encode folder", enc)]
    pre[which] = sec
    uri, made = f"{out}/pretrain/{which}", root / "pretrain" / which
    shutil.rmtree(made, ignore_errors=True)
    if not overwrite and isfile(f"{uri}/config.json"):  # lets the run see it is done (or replace it)
        made.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(local_copy(uri), made, copy_function=shutil.copyfile)  # writable: not the cache's mode
    where = {str(root.resolve()): out, **_copies_to_uris(copies)}
    with mirrored_run(f"pretrain-{which}", f"{out}/pretrain/_runs/{which}", root / "pretrain" / "_runs" / which,
                      overwrite=overwrite, config_hash=None, owned=run_files, guarded=inputs, where=where) as pub:
        summary = run_fn(local, overwrite=overwrite, quiet=quiet, on_checkpoint=pub.sync)
        if not summary.get("skipped"):
            # its provenance names the bucket's run and inputs, not this machine's scratch and cache
            name_bucket_paths(made / "config.json", where)
            publish_tree(made, uri, last=("config.json",))
    shutil.rmtree(root, ignore_errors=True)
    summary["out"] = uri
    return _published_plot(summary, f"{out}/pretrain/_runs/{which}")


class Publisher:
    """Mirrors the local run folder (``stage.out_dir``) to the bucket (``stage.remote_out``): changed
    files up (:func:`curate.bucket.publish_changed`, in path order, so a checkpoint's files go before the
    ``latest.json`` that names it), keys of files gone locally (pruned checkpoints) deleted — only keys this
    run or the earlier one listed — and the manifest last, listing what the bucket holds and naming the
    local folders of ``where`` ({folder: URI}: the scratch, the cached copies) by their URIs."""

    def __init__(self, stage, prior: list[str], where: dict[str, str]):
        self.stage, self.where = stage, where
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
        m = rename_paths(json.loads((Path(self.stage.out_dir) / MANIFEST).read_text()), self.where)
        m["files"] = sorted(self.ours | {MANIFEST})  # what the bucket holds of this run (running or done)
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(m, f, indent=2, sort_keys=True)
        try:
            publish(f.name, f"{self.stage.remote_out}/{MANIFEST}")
        finally:
            Path(f.name).unlink(missing_ok=True)
