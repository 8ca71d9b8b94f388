"""The ``curate`` command line: a thin click layer over the stages.

Every command takes a recipe file and command-line overrides (``--set key.path=value``
and a few named shortcuts). Global options may be given before or after the command.
Exit codes: 0 all done, 2 bad recipe/arguments, unusable input or output, or nothing could
be done (each printed as one line ``error: <what> — <file>: <why>``; ``--verbose`` adds the
traceback), 3 the stage finished but some units failed (see the printed summary and
errors.parquet), 130 / 143 stopped by Ctrl-C / SIGTERM (Ray shut down; rerun to resume).
"""
from __future__ import annotations

import functools
import json
import logging
import re
import signal
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import click

from . import __version__
from . import recipe as rcp
from .errors import CurateError, os_error_line
from .raycluster import init_ray, ray_is_up, shutdown_ray
from .recipe import RecipeError
from .requires import COMMANDS, need, set_command
from .stage import EXIT_USAGE, RunOptions, StageError, StageReport, progress_note, reset_progress, run_stage
from .storage import is_remote


@dataclass
class Globals:
    address: str | None = None
    num_cpus: int | None = None
    overwrite: bool = False
    strict: bool = False
    verbosity: int = 0  # -1 quiet, 0 normal, 1 verbose
    connect_timeout: float | None = None  # seconds to reach --address (None: $CURATE_CONNECT_TIMEOUT or 30)


_GLOBAL_NAMES = ("address", "num_cpus", "overwrite", "strict", "quiet", "verbose", "connect_timeout")


def _global_options(f, top: bool = False):
    """The global options; on a subcommand they override the group's."""
    d = (lambda v: v) if top else (lambda v: None)
    f = click.option("--verbose", "-v", is_flag=True, default=d(False), help="Debug logging.")(f)
    f = click.option("--quiet", "-q", is_flag=True, default=d(False), help="Only warnings and the summary.")(f)
    f = click.option("--strict", is_flag=True, default=d(False), help="Stop at the first failed unit.")(f)
    f = click.option("--overwrite", is_flag=True, default=d(False),
                     help="Redo finished units and replace existing output.")(f)
    f = click.option("--num-cpus", type=click.IntRange(1), default=None,
                     help="CPUs for a local Ray start (default: all).")(f)
    f = click.option("--connect-timeout", type=click.FloatRange(0, min_open=True), default=None, metavar="S",
                     help="Give up on an --address that does not answer within S seconds "
                          "(default $CURATE_CONNECT_TIMEOUT or 30).")(f)
    f = click.option("--address", default=None, metavar="ADDR",
                     help="Ray cluster address ('auto' or host:port); default: start Ray locally "
                          "(bound to 127.0.0.1), or $RAY_ADDRESS.")(f)
    return f


def _merge_globals(ctx: click.Context, kw: dict) -> Globals:
    g: Globals = ctx.find_root().obj or Globals()
    vals = {k: kw.pop(k) for k in _GLOBAL_NAMES}
    merged = Globals(
        address=vals["address"] or g.address, num_cpus=vals["num_cpus"] or g.num_cpus,
        overwrite=bool(vals["overwrite"]) or g.overwrite, strict=bool(vals["strict"]) or g.strict,
        verbosity=-1 if vals["quiet"] else 1 if vals["verbose"] else g.verbosity,
        connect_timeout=vals["connect_timeout"] or g.connect_timeout)
    _setup_logging(merged.verbosity)
    return merged


def _setup_logging(verbosity: int) -> None:
    level = {-1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}[verbosity]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)


def command(name: str, group=None, **kw):
    """A subcommand (of ``group``, default the top level) with the global options and uniform
    error handling. The optional packages it needs (``curate.requires.COMMANDS``) are checked
    before the command imports anything (missing: one line, exit 2)."""
    label = " ".join(["curate"] + ([group.name] if group is not None else []) + [name])
    requires = COMMANDS.get(label, ())

    def deco(f):
        @functools.wraps(f)
        def checked(g, **params):
            set_command(label)
            try:
                need(*requires)
                return f(g, **params)
            finally:
                set_command(None)

        @(group or main).command(name, **kw)
        @_global_options
        @click.pass_context
        @functools.wraps(f)
        def wrapper(ctx, **params):
            g = _merge_globals(ctx, params)
            sys.exit(_guarded(checked, g, params))

        wrapper.requires = tuple(requires)  # read by tests/test_requires.py
        return wrapper

    return deco


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt is for SIGINT."""


def _raise_on_signal(signum, frame):
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated


def install_signal_handlers() -> None:
    """Ctrl-C / SIGTERM raise in the main thread. Called again after ``ray.init``: Ray
    installs its own SIGTERM handler (and the C++ core worker a stack-dumping one)."""
    signal.signal(signal.SIGINT, _raise_on_signal)
    signal.signal(signal.SIGTERM, _raise_on_signal)


_EXPECTED = (RecipeError, StageError, CurateError, OSError)


def _error_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and not isinstance(exc, CurateError):
        return os_error_line(exc)
    return str(exc) or type(exc).__name__


def _guarded(f, g: Globals, params: dict) -> int:
    """Run a command; expected errors → one line + exit 2; signals → stop, shut Ray down,
    say what is done and how to resume, exit 130 / 143. Never a traceback unless --verbose."""
    reset_progress()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    install_signal_handlers()
    ray_was_up = ray_is_up()  # a Ray this command did not start (tests, an embedding program) stays up
    code = 0
    try:
        f(g, **params)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except KeyboardInterrupt:
        code = 130
    except Terminated:
        code = 143
    except _EXPECTED as exc:
        if g.verbosity > 0:
            traceback.print_exc()
        click.echo(f"error: {_error_line(exc)}", err=True)
        code = EXIT_USAGE
    code = _shutdown(code, stop_ray=not ray_was_up, previous=previous)
    if code in (130, 143):
        click.echo(_interrupted_line(code), err=True)
    return code


def _shutdown(code: int, stop_ray: bool = True, previous: dict | None = None) -> int:
    """Shut down the Ray this process started, with Ctrl-C / SIGTERM deferred: a signal during
    shutdown no longer interrupts it (no half-stopped Ray, no atexit traceback); it sets the code."""
    got: list[int] = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: got.append(signum))
    previous = previous or {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    stopped = stop_ray and ray_is_up()
    try:
        if stopped:
            shutdown_ray()
    except Exception as exc:  # never let a cleanup problem mask the command's own result
        logging.getLogger(__name__).debug("ray shutdown: %s", exc)
    for s, h in previous.items():
        # after stopping its Ray the process exits: Ray's atexit hooks then run undisturbed;
        # an embedding program (tests calling main in-process) gets its handlers back
        signal.signal(s, signal.SIG_IGN if stopped else (h if h is not None else signal.SIG_DFL))
    if got and code not in (130, 143):
        code = 130 if got[0] == signal.SIGINT else 143
    return code


def _interrupted_line(code: int) -> str:
    what = "Ctrl-C" if code == 130 else "SIGTERM"
    return f"interrupted ({what}): stopped, Ray shut down; {progress_note()}"


def run_options(g: Globals) -> RunOptions:
    return RunOptions(overwrite=g.overwrite, strict=g.strict, quiet=g.verbosity < 0, verbose=g.verbosity > 0)


def start_ray(g: Globals) -> None:
    init_ray(address=g.address, num_cpus=g.num_cpus, connect_timeout=g.connect_timeout)
    install_signal_handlers()


def finish(report: StageReport) -> None:
    click.echo(report.line(), err=True)
    if report.exit_code:
        sys.exit(report.exit_code)


def _run(stage, g: Globals) -> StageReport:
    return run_stage(stage, run_options(g))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="curate")
@functools.partial(_global_options, top=True)
@click.pass_context
def main(ctx, address, num_cpus, overwrite, strict, quiet, verbose, connect_timeout):
    """Curate robot-learning video datasets with the World Value Model (WVM).

    ingest → (train) → score → filter, plus bench; see README.md.
    """
    ctx.obj = Globals(address, num_cpus, overwrite, strict, -1 if quiet else 1 if verbose else 0, connect_timeout)


def _source_spec(spec: str) -> dict:
    if ":" not in spec:
        raise RecipeError(f"--source {spec!r}: expected FORMAT:PATH, e.g. roboreward:/data/rr")
    fmt, path = spec.split(":", 1)
    if fmt.startswith("lerobot"):  # lerobot:ORG/NAME -> $HF_LEROBOT_HOME/ORG/NAME (offline)
        from .lerobot import hub  # why local: it loads numpy and pyarrow, which `curate --help` never needs

        path = hub.resolve(path)
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", Path(path.rstrip("/")).name).strip("_") or fmt
    return {"name": name, "format": fmt, "path": path}


def load_recipe(recipe_path, overrides, *, out=None, sources=(), fps=None, resolution=None) -> dict:
    """A recipe file and/or command-line sources, with the overrides applied, validated."""
    if recipe_path is None and not sources:
        raise RecipeError("give a recipe file or at least one --source FORMAT:PATH")
    raw = rcp.read_raw(recipe_path) if recipe_path else {}
    raw["sources"] = list(raw.get("sources") or []) + [_source_spec(s) for s in sources]
    if out:
        raw["output"] = out
    if fps is not None:
        for s in raw["sources"]:
            if isinstance(s, dict):
                s["fps"] = fps
    if resolution:
        raw["resolution"] = list(resolution)
    return rcp.load(None, list(overrides), base=raw)


def shown_default(key: str):
    """click's ``show_default`` for the recipe key ``key`` (``section.name``): the schema's default as
    text, or False where the schema has none (the help text then says what applies)."""
    d = rcp.schema_default(key)  # looked up on the module at call time (tests swap the schema's defaults)
    if d is None:
        return False
    return json.dumps(d) if isinstance(d, (bool, list, dict)) else str(d)


class SchemaOption(click.Option):
    """An option whose default lives in the recipe schema: ``--help`` shows ``[default: <value>]``
    (click would parenthesise a ``show_default`` string)."""

    def __init__(self, *a, schema_key: str, **kw):
        super().__init__(*a, **kw)
        self.schema_default = shown_default(schema_key)
        if not hasattr(click.Option, "get_help_extra") and self.schema_default is not False:
            self.show_default = self.schema_default  # click < 8.2: shown as "(value)"

    def get_help_extra(self, ctx):
        extra = super().get_help_extra(ctx)
        if self.schema_default is not False:
            extra["default"] = self.schema_default
        return extra


def schema_option(*decls, key: str, **kw):
    """An option for the recipe key ``key``: default None (not given: the recipe's value, else the
    schema's default applies), the schema's default shown in ``--help``; the command passes a given
    value on as the typed override ``(key, value)``."""
    return click.option(*decls, cls=SchemaOption, schema_key=key, default=None, **kw)


def typed_overrides(values: dict) -> list[tuple]:
    """``{key.path: value}`` of the options given (None: not given) as typed recipe overrides."""
    return [(k, v) for k, v in values.items() if v is not None]


class PathOrURI(click.Path):
    """A local path (checked as click.Path checks it) or an object-store URI (curate.storage)."""

    def convert(self, value, param, ctx):

        return value if is_remote(value) else super().convert(value, param, ctx)


recipe_argument = click.argument("recipe", required=False, type=click.Path(exists=True, dir_okay=False))
set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override a recipe value, e.g. --set sources[0].fps=3 (repeatable).")


# the commands register themselves on ``main`` (imported last: they use the helpers above)
from . import cli_data, cli_model, cli_results  # noqa: E402, F401


if __name__ == "__main__":  # pragma: no cover
    # why local: `python -m curate.cli` runs this file as __main__; the commands register on curate.cli's group
    from curate.cli import main as _main

    _main()
