"""The package's floors (docs/architecture.md, "The house, floor by floor"), checked from the
import statements (``ast``; function-local imports included): a module imports only from its own
floor or below, and no module imports another package's ``_private`` module."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "curate"

# module (dotted, without "curate.") or package prefix -> floor; the longest match wins
FLOORS = {
    "": 0, "atomic": 0, "paths": 0, "errors": 0, "outputs": 0, "output_lock": 0, "manifest": 0, "sources.errors": 0, "recipe": 0,
    "raycluster": 0, "splits": 0, "storage": 0, "bucket": 0,
    "video": 1, "framestore": 1, "shards": 1, "lerobot": 1,
    "value": 2, "models": 2,
    "sources": 3, "textstore": 3,
    "stage": 4, "actor_pool": 4, "progress": 4, "ledger": 4,
    "stages": 5, "synth": 5,
    "cli": 6, "cli_data": 6, "cli_model": 6, "cli_results": 6,
    "requires": 0,
}


def floor_of(mod: str) -> int:
    """Floor of ``curate.<mod>`` (a module or a package)."""
    parts = mod.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in FLOORS:
            return FLOORS[key]
    raise KeyError(f"curate.{mod} is on no floor: add it to FLOORS (and to docs/architecture.md)")


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path, text: str | None = None) -> list[tuple[int, str]]:
    """(line, dotted module below ``curate``) of every project import in the file; ``from X import
    y`` gives ``X.y`` too when ``X.y`` is a module (so ``from . import _video`` is seen)."""
    mod = module_name(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    if mod == "":
        pkg = []
    out = []
    for node in ast.walk(ast.parse(path.read_text() if text is None else text, str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "curate" or a.name.startswith("curate."):
                    out.append((node.lineno, a.name[len("curate."):] if a.name != "curate" else ""))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[:len(pkg) - node.level + 1] if node.level > 1 else list(pkg)
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and (node.module == "curate" or node.module.startswith("curate.")):
                target = node.module[len("curate."):] if node.module != "curate" else ""
            else:
                continue
            names = [target]
            for a in node.names:
                sub = f"{target}.{a.name}" if target else a.name
                if (PKG / Path(*sub.split("."))).with_suffix(".py").is_file() or (PKG / Path(*sub.split("."))).is_dir():
                    names.append(sub)
            out += [(node.lineno, t) for t in dict.fromkeys(names)]
    return out


def _files():
    return sorted(p for p in PKG.rglob("*.py") if "assets" not in p.parts)


def test_every_module_is_on_a_floor():
    for p in _files():
        floor_of(module_name(p))


def _violations(files: dict[Path, str | None] | None = None):
    """(upward imports, private imports) of ``files`` (path -> source text, None: read it)."""
    up, private = [], []
    for p, text in (files if files is not None else dict.fromkeys(_files())).items():
        mod = module_name(p)
        me = floor_of(mod)
        my_pkg = mod.rsplit(".", 1)[0] if "." in mod else ""
        for line, target in imports_of(p, text):
            where = f"curate/{p.relative_to(PKG)}:{line}"
            if floor_of(target) > me:
                up.append(f"{where}: floor {me} imports curate.{target} (floor {floor_of(target)})")
            last = target.rsplit(".", 1)
            if last[-1].startswith("_") and not last[-1].startswith("__"):
                target_pkg = last[0] if len(last) == 2 else ""
                if target_pkg != my_pkg:
                    private.append(f"{where}: imports the private module curate.{target} of another package")
    return up, private


def test_no_import_from_a_lower_floor_to_a_higher_one():
    up, _ = _violations()
    assert not up, "\n".join(up)


def test_no_private_module_of_another_package():
    _, private = _violations()
    assert not private, "\n".join(private)


@pytest.mark.parametrize("where, src, bad", [
    ("lerobot/probe.py", "from curate.stages.bench import run_bench\n", "floor 1 imports curate.stages.bench"),
    ("video.py", "def f():\n    from .sources import errors\n", "floor 1 imports curate.sources (floor 3)"),
    ("lerobot/probe.py", "from ..sources import _files\n", "private module curate.sources._files"),
    ("stages/probe.py", "from ..lerobot import _video\n", "private module curate.lerobot._video"),
])
def test_the_check_catches_what_it_should(where, src, bad):
    up, private = _violations({PKG / where: src})  # a module that is never written, only parsed
    assert any(bad in v for v in up + private), up + private


def test_same_package_private_and_same_floor_imports_pass():
    up, private = _violations({PKG / "lerobot/probe.py": "from . import _video\nfrom .meta import read_info\n"
                                                        "from curate.errors import BadMetadata\n"})
    assert up == [] and private == []
