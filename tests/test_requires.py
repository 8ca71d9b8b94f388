"""Optional dependencies (curate/requires.py): the core commands import no extra, a command whose
extra is missing says so in one line with exit 2, and pyproject's extras name every declared package.

A missing package is simulated in a subprocess by ``sys.modules[name] = None`` (importing it
then raises ImportError and ``find_spec`` returns None), never by uninstalling it.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

from curate import requires
from curate.cli import main
from tests.filter.helpers import lerobot_episodes, setup

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO.parent / "shared" / "samples"
V30 = SAMPLES / "lerobot-v3.0"


def _python(code: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)


# runs curate commands (JSON list of argv lists) in one process; prints the exit codes and the
# optional packages that got imported
_RUN = """
import json, sys
from curate.cli import main
codes = []
for argv in json.loads(sys.argv[1]):
    try:
        main(argv)
    except SystemExit as e:
        codes.append(e.code)
print(json.dumps({"codes": codes, "modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def test_import_cli_and_help_need_no_extra():
    out = _python(_RUN, json.dumps([["filter", "--help"], ["train", "--help"], ["--help"]]))
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.splitlines()[-1])
    assert res["codes"] == [0, 0, 0]
    assert not set(res["modules"]) & set(requires.PACKAGES), res["modules"]


def test_filter_check_bench_import_no_extra(tmp_path):
    """The core path on lerobot's own v3.0 sample: filter, check the output, bench the values with
    plots; none of them imports torch, Ray or any other extra's package."""
    if not V30.is_dir():
        pytest.skip(f"shared samples not found at {SAMPLES}")
    name = "lerobot-v3.0"  # the annotations file's dataset label
    q = setup(tmp_path, [(name, "lerobot", str(V30), *lerobot_episodes(name, str(V30)))])
    out, bench = tmp_path / "filtered", tmp_path / "bench"
    argv = [["filter", str(q), "--out", str(out)], ["check", str(out)],
            ["bench", "--values", str(q), "--annotations", str(SAMPLES / f"{name}.annotations.jsonl"),
             "--out", str(bench)]]
    run = _python(_RUN, json.dumps(argv))
    assert run.returncode == 0, run.stderr
    res = json.loads(run.stdout.splitlines()[-1])
    assert res["codes"] == [0, 0, 0], run.stderr
    loaded = set(res["modules"])
    assert {"torch", "ray"}.isdisjoint(loaded)
    assert not loaded & set(requires.PACKAGES), sorted(loaded & set(requires.PACKAGES))
    assert (out / name / "meta" / "info.json").is_file() and (bench / "metrics.json").is_file()
    assert list((bench / "plots").glob("*.png"))  # matplotlib is core: bench's plots need no extra


def test_synth_and_report_import_only_what_they_declare(tmp_path):
    """synth declares the video extra, report polars: neither imports torch, Ray or h5py."""
    if not V30.is_dir():
        pytest.skip(f"shared samples not found at {SAMPLES}")
    q = setup(tmp_path, [("v30", "lerobot", str(V30), *lerobot_episodes("v30", str(V30)))])
    argv = [["synth", "--out", str(tmp_path / "synth"), "--episodes", "2", "--resolution", "32", "32",
             "--types", "expert", "--families", "push", "--codec", "h264"],
            ["report", str(q), "--videos", "none", "--out", str(tmp_path / "report")]]
    run = _python(_RUN, json.dumps(argv))
    assert run.returncode == 0, run.stderr
    res = json.loads(run.stdout.splitlines()[-1])
    assert res["codes"] == [0, 0], run.stderr
    declared = _declared()
    allowed = set(declared["curate synth"]) | set(declared["curate report"])
    assert allowed == {"cv2", "polars"}
    assert set(res["modules"]) & set(requires.PACKAGES) <= allowed
    assert (tmp_path / "report" / "index.html").is_file() and (tmp_path / "synth" / "meta" / "info.json").is_file()


# (argv, the package made missing, the one line expected); a recipe path must exist for click
_MISSING = [
    (["train", "{recipe}"], "torch", "error: curate train needs torch — pip install 'curate[model]'"),
    (["score", "{recipe}"], "ray", "error: curate score needs ray — pip install 'curate[cluster]'"),
    (["ingest", "{recipe}"], "cv2", "error: curate ingest needs opencv-python-headless — pip install 'curate[video]'"),
    (["pretrain", "vae", "{recipe}"], "transformers",
     "error: curate pretrain vae needs transformers — pip install 'curate[model]'"),
    (["fit", "{recipe}"], "torch,ray", "error: curate fit needs torch, ray — pip install 'curate[model,cluster]'"),
    (["synth", "--out", "{tmp}/s"], "cv2", "error: curate synth needs opencv-python-headless — pip install 'curate[video]'"),
    (["report", "{tmp}"], "polars", "error: curate report needs polars — pip install 'curate[report]'"),
    (["demo", "--out", "{tmp}/d"], "safetensors", "error: curate demo needs safetensors — pip install 'curate[model]'"),
    # needed on one path only: an EgoDex source (checked when its reader is made, before listing)
    (["ingest", "--source", "egodex:{tmp}/ego", "--out", "{tmp}/o", "--no-encode"], "h5py",
     "error: curate ingest needs h5py — pip install 'curate[egodex]'"),
]

_BLOCKED = """
import sys
for m in sys.argv[1].split(","):
    sys.modules[m] = None  # importing it raises ImportError; find_spec returns None
from curate.cli import main
main(sys.argv[2:])
"""


@pytest.mark.parametrize("argv,gone,line", _MISSING, ids=[f"{' '.join(a[:2])}-{g}" for a, g, _ in _MISSING])
def test_missing_package_is_one_line_and_exit_2(tmp_path, argv, gone, line):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("output: out\n")
    (tmp_path / "ego").mkdir()  # an (empty) EgoDex root
    argv = [a.format(recipe=recipe, tmp=tmp_path) for a in argv]
    out = _python(_BLOCKED, gone, *argv)
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [line]  # before anything imported the missing package


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _names(reqs: list[str]) -> set[str]:
    """Distribution names of requirement strings, normalised (``ray[data,train]>=2.40`` -> ``ray``)."""
    return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}


def _declared() -> dict[str, tuple[str, ...]]:
    """command path -> the import names its wrapper checks, from the click commands (groups left out)."""
    out = {}

    def walk(cmd, path):
        for name, sub in getattr(cmd, "commands", {}).items():
            if hasattr(sub, "commands"):
                walk(sub, path + [name])
            else:
                out[" ".join(path + [name])] = sub.requires

    walk(main, ["curate"])
    return out


def test_pyproject_extras_name_every_declared_package():
    proj = _pyproject()["project"]
    extras = proj["optional-dependencies"]
    core = _names(proj["dependencies"])
    declared = _declared()
    assert set(declared) == set(requires.COMMANDS)  # every command declares, none is stale
    assert declared == requires.COMMANDS and declared["curate filter"] == ()
    used = {m for mods in declared.values() for m in mods} | {"h5py"}  # h5py: the EgoDex reader's need()
    assert used <= set(requires.PACKAGES), used - set(requires.PACKAGES)
    for mod, (dist, extra) in requires.PACKAGES.items():
        assert extra in extras, f"{mod}: no extra {extra!r} in pyproject.toml"
        assert dist in _names(extras[extra]), f"{mod}: extra {extra!r} lacks {dist}"
        assert dist not in core, f"{dist} is optional ({extra}) but a core dependency"
    # `all` holds every runtime extra (the same requirement strings); test, and lerobot / sim (other
    # environments, other pins), are not curate's runtime
    runtime = set(extras) - {"all", "test", "lerobot", "sim"}
    assert {e for _, e in requires.PACKAGES.values()} <= runtime
    for e in runtime:
        assert set(extras[e]) <= set(extras["all"]), f"all lacks {e}: {set(extras[e]) - set(extras['all'])}"
    # the distributions named are the ones that really provide the import names (where installed)
    provided = packages_distributions()
    for mod, (dist, _) in requires.PACKAGES.items():
        if mod in provided:
            assert dist in {d.lower() for d in provided[mod]}, (mod, provided[mod])


def test_install_scripts_install_every_extra():
    install = (REPO / "scripts" / "install.sh").read_text()
    assert 'install -e ".[all,test]"' in install and 'install -e ".[all]"' in install
    assert "scripts/install.sh --test" in (REPO / ".ci" / "run").read_text()
