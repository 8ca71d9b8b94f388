"""Recipes: one YAML file that drives every stage, validated before any work starts."""
from __future__ import annotations

import copy
import functools
import json
import re
from pathlib import Path
from typing import Any

import yaml

SCHEMA_DIR = Path(__file__).parent / "schemas"


class RecipeError(ValueError):
    """A recipe that cannot be used; the message names the key and the problem."""


def schema(name: str) -> dict:
    return json.loads((SCHEMA_DIR / name).read_text())


@functools.lru_cache(maxsize=None)
def _recipe_defs() -> dict:
    return schema("recipe.schema.json")["$defs"]


def section_defaults(section: str) -> dict:
    """``{key: default}`` of a recipe section (``$defs[section]`` of the recipe schema): the one place
    a default is written. Keys without a ``default`` map to None; nested objects give nested dicts."""
    return _defaults_of(_recipe_defs()[section])


def _defaults_of(node: dict) -> dict:
    out = {}
    for k, v in node.get("properties", {}).items():
        if "default" in v:
            out[k] = copy.deepcopy(v["default"])
        elif v.get("type") == "object" and "properties" in v:
            out[k] = _defaults_of(v)
        else:
            out[k] = None
    return out


def schema_default(key: str):
    """The schema default of ``section.key`` (e.g. ``filter.top``; nested keys dotted)."""
    section, *rest = key.split(".")
    d = section_defaults(section)
    for k in rest:
        d = d[k]
    return d


def setting(recipe: dict, key: str):
    """A recipe's ``key`` (top level, or ``section.key``): its value, or the schema default when
    the recipe leaves it unset — so code never restates a default."""
    node: Any = recipe
    for k in key.split("."):
        node = node.get(k) if isinstance(node, dict) else None
        if node is None:
            if "." in key:
                return schema_default(key)
            return _defaults_of(schema("recipe.schema.json"))[key]
    return node


def _where(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def validate(recipe: Any) -> dict:
    """Validate against ``schemas/recipe.schema.json`` and fill defaults; raise RecipeError."""
    import jsonschema

    if not isinstance(recipe, dict):
        raise RecipeError(f"recipe: expected a mapping at the top level, got {type(recipe).__name__}")
    validator = jsonschema.Draft202012Validator(schema("recipe.schema.json"))
    errs = sorted(validator.iter_errors(recipe), key=lambda e: list(e.absolute_path))
    if errs:
        lines = [f"recipe error at {_where(e.absolute_path)}: {e.message}" for e in errs[:10]]
        raise RecipeError("\n".join(lines))
    names = [s["name"] for s in recipe["sources"]]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RecipeError(f"recipe error at sources: dataset names must be unique, repeated: {', '.join(dup)}")
    return with_defaults(recipe)


def with_defaults(recipe: dict) -> dict:
    """Fill the keys every stage relies on with the schema's defaults (the other sections' defaults
    are read by each stage with :func:`section_defaults`)."""
    top = {k: v.get("default") for k, v in schema("recipe.schema.json")["properties"].items()}
    src, hold, ing = section_defaults("source"), section_defaults("holdout"), section_defaults("ingest")
    r = copy.deepcopy(recipe)
    r.setdefault("seed", top["seed"])
    r.setdefault("resolution", copy.deepcopy(top["resolution"]))
    for s in r["sources"]:
        for k in ("fps", "camera", "splits", "embodiment", "action_chunk"):
            s.setdefault(k, copy.deepcopy(src[k]))
        s.setdefault("holdout", {"rule": hold["rule"]})
        for k in ("fraction", "seed"):
            s["holdout"].setdefault(k, hold[k])
    ing_sec = r.setdefault("ingest", {})
    for k in ("episodes_per_shard", "frame_quality"):
        ing_sec.setdefault(k, ing[k])
    for section in ("encode", "model", "train", "score", "filter", "bench"):
        r.setdefault(section, {})
    return r


def yaml_problem(exc: Exception) -> str:
    """One line out of a (multi-line) YAMLError: ``line N: problem``."""
    why = str(getattr(exc, "problem", None) or exc).strip().splitlines()[0]
    mark = getattr(exc, "problem_mark", None)
    return f"line {mark.line + 1}: {why}" if mark is not None else why


def read_raw(path: str | Path) -> dict:
    """The recipe file as a mapping (``yaml.safe_load``), not yet validated."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise RecipeError(f"recipe {path}: cannot read: {exc.strerror}") from exc
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RecipeError(f"recipe is not valid YAML — {path}: {yaml_problem(exc)}") from exc
    if not isinstance(loaded, dict):
        raise RecipeError(f"recipe {path}: expected a mapping at the top level")
    return loaded


def load(path: str | Path | None = None, overrides: list | None = None, base: dict | None = None) -> dict:
    """Read a recipe, merge it over ``base``, apply the overrides in order, validate.

    An override is a ``"key.path=value"`` string (``--set``; the value parsed as YAML) or a
    ``(key.path, value)`` pair (a typed command-line option; the value set as it is)."""
    recipe: dict = copy.deepcopy(base) if base else {}
    if path is not None:
        recipe.update(read_raw(path))
    for ov in overrides or []:
        apply_override(recipe, ov)
    return validate(recipe)


_KEY = re.compile(r"[^.\[\]]+")


def apply_override(recipe: dict, override) -> None:
    """``sources[0].fps=3`` or ``train.steps=100``: the value is parsed as YAML; a ``(key, value)``
    pair sets the value unparsed."""
    if isinstance(override, tuple):
        key, value = override
        _set_path(recipe, key, value, f"{key}={value!r}")
        return
    if "=" not in override:
        raise RecipeError(f"override {override!r}: expected KEY=VALUE")
    key, raw = override.split("=", 1)
    if not _KEY.findall(key):
        raise RecipeError(f"override {override!r}: empty key")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:  # '[1' or a '!!python/...' tag: safe_load refuses, never runs it
        raise RecipeError(f"override --set {override!r}: the value {raw!r} is not valid YAML "
                          f"({yaml_problem(exc)})") from exc
    _set_path(recipe, key, value, override)


def _set_path(recipe: dict, key: str, value: Any, override: str) -> None:
    """Set ``recipe[key.path] = value`` (lists indexed ``[i]``, appended at ``[len]``)."""
    parts = [int(p) if p.isdigit() else p for p in _KEY.findall(key)]
    if not parts:
        raise RecipeError(f"override {override!r}: empty key")
    node: Any = recipe
    for i, p in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(p, int):
            if not isinstance(node, list) or p >= len(node):
                raise RecipeError(f"override {override!r}: {_where(parts[:i + 1])} does not exist")
            node = node[p]
        else:
            if not isinstance(node, dict):
                raise RecipeError(f"override {override!r}: {_where(parts[:i])} is not a mapping")
            node = node.setdefault(p, [] if isinstance(nxt, int) else {})
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last > len(node):
            raise RecipeError(f"override {override!r}: {_where(parts)} does not exist")
        if last == len(node):
            node.append(value)
        else:
            node[last] = value
    else:
        if not isinstance(node, dict):
            raise RecipeError(f"override {override!r}: {_where(parts[:-1])} is not a mapping")
        node[last] = value


def recipe_hash(recipe: dict) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]
