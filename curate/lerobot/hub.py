"""LeRobot repo ids, offline: ``ORG/NAME`` <-> ``$HF_LEROBOT_HOME/ORG/NAME``.

lerobot addresses a local dataset by repo id under ``HF_LEROBOT_HOME`` (default
``$HF_HOME/lerobot``, ``HF_HOME`` defaulting to ``~/.cache/huggingface``), so a dataset placed
there opens with ``LeRobotDataset("ORG/NAME")`` / ``lerobot-train --dataset.repo_id=ORG/NAME``
and no ``root``. Nothing here touches the network.
"""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from ..errors import StageError

REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")
PREFIX = "lerobot:"


def lerobot_home() -> Path:
    """lerobot's local dataset cache, resolved as lerobot 0.4.x resolves it."""
    if os.environ.get("HF_LEROBOT_HOME"):
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    hf_home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(hf_home).expanduser() / "lerobot"


def check_repo_id(repo_id: str) -> str:
    if not REPO_ID.match(repo_id or "") or ".." in repo_id:
        raise StageError(f"{repo_id!r} is not a repo id (ORG/NAME: letters, digits, '.', '_', '-')")
    return repo_id


def repo_root(repo_id: str) -> Path:
    return lerobot_home() / check_repo_id(repo_id)


def resolve(path_or_repo: str) -> str:
    """A dataset root for ``PATH``, ``lerobot:ORG/NAME`` or a bare ``ORG/NAME`` that is not a local
    folder: the repo id resolves to ``$HF_LEROBOT_HOME/ORG/NAME`` (must hold meta/info.json)."""
    s = str(path_or_repo)
    explicit = s.startswith(PREFIX)
    rid = s[len(PREFIX):] if explicit else s
    if not explicit and (os.path.exists(s) or not REPO_ID.match(s)):
        return s
    root = repo_root(rid)
    if not (root / "meta" / "info.json").is_file():
        raise StageError(f"repo id {rid!r}: no LeRobot dataset at {root} (HF_LEROBOT_HOME="
                         f"{os.environ.get('HF_LEROBOT_HOME', '<unset>')}); curate works offline: download it first "
                         f"(e.g. LeRobotDataset({rid!r}) once with network) or pass its root folder")
    return str(root)


def _copy_tree(src: Path, dst: Path) -> None:
    """data/ and videos/ hard-linked (copied where refused), everything else copied: an edit of the
    published copy's metadata never reaches the original."""
    from .meta_writer import link_or_copy

    for dirpath, _, files in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        for f in files:
            s, d = Path(dirpath) / f, dst / rel / f
            d.parent.mkdir(parents=True, exist_ok=True)
            if rel.parts and rel.parts[0] in ("data", "videos"):
                link_or_copy(s, d)
            else:
                shutil.copyfile(s, d)


def publish(dataset_root: str | os.PathLike, repo_id: str, overwrite: bool = False) -> Path:
    """Place the dataset at ``dataset_root`` under ``$HF_LEROBOT_HOME/<repo_id>`` (complete or absent)."""
    src = Path(dataset_root)
    dst = repo_root(repo_id)
    if not (src / "meta" / "info.json").is_file():
        raise StageError(f"{src}: not a LeRobot dataset root")
    if dst.exists() and not overwrite:
        raise StageError(f"{dst} exists (repo id {repo_id}); pass --overwrite to replace it")
    tmp = dst.with_name(f".{dst.name}.curate-tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        _copy_tree(src, tmp)
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return dst
