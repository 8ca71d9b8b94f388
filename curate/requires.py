"""Optional dependencies: what a command needs beyond the core install, checked before it is imported.

The core install (``pip install curate``) runs ``curate filter``, ``check`` and ``bench``; the rest
comes in extras (pyproject.toml ``[project.optional-dependencies]``): ``model`` (torch and the
encoders), ``cluster`` (Ray), ``video`` (OpenCV), ``egodex`` (h5py), ``report`` (polars), ``all``.
Every command declares the import names it needs in :data:`COMMANDS` (checked by the
``curate.cli.command`` wrapper before the command runs); code that needs a package only on some
paths (an EgoDex source, a Ray start, the motion baseline) calls :func:`need` right before
importing it. A missing package is one line and exit 2::

    error: curate train needs torch — pip install 'curate[model]'

The check is ``importlib.util.find_spec``: nothing is imported. ``tests/test_requires.py`` keeps
:data:`PACKAGES`, :data:`COMMANDS`, the commands and pyproject's extras equal.
"""
from __future__ import annotations

from importlib.util import find_spec

from .errors import CurateError

# import name -> (the distribution pip installs, the extra that brings it)
PACKAGES: dict[str, tuple[str, str]] = {
    "torch": ("torch", "model"),
    "safetensors": ("safetensors", "model"),
    "transformers": ("transformers", "model"),
    "tokenizers": ("tokenizers", "model"),
    "ray": ("ray", "cluster"),
    "cv2": ("opencv-python-headless", "video"),
    "h5py": ("h5py", "egodex"),
    "polars": ("polars", "report"),
}

# what the commands declare (import names)
MODEL = ("torch", "safetensors", "transformers", "tokenizers")  # the WVM, its encoders, frame-store tensors
RAY = ("ray",)  # every Stage runs on Ray actors
VIDEO = ("cv2",)  # resizing decoded frames, frame-store JPEGs, synth rendering

# what each command needs beyond the core (import names); every command is listed (tests/test_requires.py)
COMMANDS: dict[str, tuple[str, ...]] = {
    "curate ingest": MODEL + RAY + VIDEO,
    "curate synth": VIDEO,
    "curate check": (),
    "curate cache": (),
    "curate train": MODEL,  # + Ray when train.workers > 1 (init_ray checks)
    "curate score": MODEL + RAY + VIDEO,
    "curate pretrain vae": MODEL + VIDEO,
    "curate pretrain video": MODEL + RAY + VIDEO,
    "curate fit": MODEL + RAY + VIDEO,
    "curate filter": (),  # + h5py for an EgoDex source (its reader checks)
    "curate bench": (),  # + OpenCV for the motion baseline (it checks)
    "curate report": ("polars",),
    "curate demo": MODEL + RAY + VIDEO + ("polars",),
}

_command: str | None = None  # the running command ("curate train"), set by the CLI wrapper


class MissingDependency(CurateError):
    """A package the command needs is not installed; the message is the pip line that installs it."""


def set_command(label: str | None) -> None:
    """Name the running command in the messages of later :func:`need` calls."""
    global _command
    _command = label


def missing(modules) -> list[str]:
    """The import names in ``modules`` that cannot be imported (found by spec, not imported)."""
    out = []
    for m in modules:
        try:
            spec = find_spec(m)
        except (ImportError, ValueError):  # a parent missing / sys.modules[m] is None without a spec
            spec = None
        if spec is None:
            out.append(m)
    return out


def install_line(modules) -> str:
    """``pip install 'curate[model,cluster]'`` for the extras that bring ``modules``."""
    extras = list(dict.fromkeys(PACKAGES[m][1] for m in modules))
    return f"pip install 'curate[{','.join(extras)}]'"


def need(*modules: str, what: str | None = None) -> None:
    """Raise :class:`MissingDependency` unless every import name in ``modules`` is installed.
    ``what`` names who needs them (default: the running command, else "curate")."""
    gone = missing(modules)
    if gone:
        who = what or _command or "curate"
        names = ", ".join(PACKAGES[m][0] for m in gone)
        raise MissingDependency(f"{who} needs {names} — {install_line(gone)}")
