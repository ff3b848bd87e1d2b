"""The ``hybrid-mesh`` command: parse options, call :func:`hybrid_mesher.strategies.mesh`, report.

Exit codes: 0 success, 1 bad input or failed run, 2 usage error, 3 peak memory above
``--memory-limit`` (the output is complete), 130 interrupted (SIGINT), 143 terminated
(SIGTERM).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import click

from . import __version__, kernels
from .config import NORMAL_MODES, ORIENT_MODES, Settings, parse_size
from .errors import ConfigError, HybridMesherError, OutputIsInputError
from .files import check_output_path
from .io.ply_writer import output_target
from .io.filters import RETURN_MODES, PointFilter
from .io.inputs import is_scan_set_file
from .kernels import CompileReport, compile_report
from .stats import ProgressCallback, ProgressLine, RunStats, release_freed_memory_promptly, write_json
from .strategies import Strategy, mesh

__all__ = ["main", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_MEMORY", "EXIT_SIGINT", "EXIT_SIGTERM"]

logger = logging.getLogger(__name__)

_PACKAGE_LOGGER = "hybrid_mesher"

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_MEMORY = 3
EXIT_SIGINT = 128 + signal.SIGINT  # 130, the shell's convention for "killed by signal N"
EXIT_SIGTERM = 128 + signal.SIGTERM  # 143

_MIB = 2**20


class _Failure(click.ClickException):
    """``Error: message`` on stderr and a chosen exit code."""

    def __init__(self, message: str, exit_code: int = EXIT_FAILED) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _file_identity(path: str | None) -> tuple[int, int] | None:
    """(inode, mtime) of the file ``path`` names (through a link), or None."""
    try:
        st = os.stat(output_target(path)) if path else None
    except (OSError, ValueError, HybridMesherError):
        return None
    return (st.st_ino, st.st_mtime_ns) if st is not None else None


def _remove_if_written(path: str | None, before: tuple[int, int] | None) -> None:
    """An interrupted run leaves no output: remove the mesh if this run already renamed it
    into place (the signal came in its last moments), but never a file it did not write."""
    now = _file_identity(path)
    if now is not None and now != before:
        with contextlib.suppress(OSError, HybridMesherError):
            os.unlink(output_target(path))


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every ``finally`` and context manager cleans up."""


def _raise_terminated(signum, frame) -> None:
    raise _Terminated


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    # Signal handlers can only be set from the main thread (not, e.g., in a worker
    # thread that calls main() in-process).
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _Viewpoint(click.ParamType):
    """``X,Y,Z`` as a tuple of three finite floats."""

    name = "X,Y,Z"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        parts = str(value).split(",")
        try:
            xyz = tuple(float(p) for p in parts)
        except ValueError:
            xyz = ()
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            self.fail(f"expected three finite numbers X,Y,Z, got {value!r}", param, ctx)
        return xyz


class _LevelFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.levelno >= logging.WARNING:
            return f"{record.levelname.lower()}: {msg}"
        return msg


class _CliHandler(logging.StreamHandler):
    """Marks the handler this command installed, so repeated calls replace it.

    ``before_emit`` (e.g. clearing the progress line) runs before each record.
    """

    before_emit = None

    def emit(self, record: logging.LogRecord) -> None:
        if self.before_emit is not None:
            self.before_emit()
        super().emit(record)


def _configure_logging(verbosity: int) -> _CliHandler:
    # -v/-q move one level each from WARNING: -v INFO, -vv DEBUG, -q ERROR.
    level = min(logging.CRITICAL, max(logging.DEBUG, logging.WARNING - 10 * verbosity))
    pkg = logging.getLogger(_PACKAGE_LOGGER)
    for h in list(pkg.handlers):
        if isinstance(h, _CliHandler):
            pkg.removeHandler(h)
    # sys.stderr looked up now, not at import: test runners swap it per invocation
    handler = _CliHandler(sys.stderr)
    handler.setFormatter(_LevelFormatter())
    pkg.addHandler(handler)
    pkg.setLevel(level)
    return handler


def _log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # numeric warnings from numpy/numba (e.g. overflow on absurd input) are internal
    # detail: -vv shows them, one line each, instead of two raw lines on stderr
    logger.debug("%s: %s (%s:%d)", category.__name__, message, os.path.basename(filename), lineno)


def _progress_logger(line: ProgressLine | None = None):
    """A progress callback that logs each new stage once (at INFO) and updates ``line``."""
    last = {"stage": None}

    def progress(stage: str, done: int, total: int) -> None:
        if stage != last["stage"]:
            last["stage"] = stage
            logger.info("%s ...", stage)
        if line is not None:
            line(stage, done, total)

    return progress


def _one_line(message: str) -> str:
    return " ".join(str(message).split())


#: the flags not spelt as their keyword
_FLAGS = {"n_slices": "--slices"}


def _flag(name: str) -> str:
    """The command line's flag of an option the library names (``max_diameter``: ``--max-diameter``)."""
    return _FLAGS.get(name) or "--" + name.replace("_", "-")


def _said(e: HybridMesherError) -> str:
    """An error's one line, the options it names said as this command's flags."""
    return _one_line(e.said_with(_flag))


def _path_option(*names: str, help: str, **path: bool) -> Callable[[Callable], Callable]:
    """An option naming a file or folder: a string, not opened here; None when not given.

    ``path`` are :class:`click.Path` checks (``file_okay``, ``dir_okay``)."""
    return click.option(*names, type=click.Path(path_type=str, **path), default=None, help=help)


def _text_option(name: str, metavar: str, help: str) -> Callable[[Callable], Callable]:
    """An option taking a string that the library parses (None when not given)."""
    return click.option(name, type=str, default=None, metavar=metavar, help=help)


def _choice_option(name: str, choices: tuple[str, ...], default: str, help: str) -> Callable[[Callable], Callable]:
    """An option taking one of ``choices``, its default shown in the help."""
    return click.option(name, type=click.Choice(choices), default=default, show_default=True, help=help)


@click.command(
    name="hybrid-mesh",
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Mesh the point cloud INPUT (PLY, or LAS/LAZ) into the PLY triangle mesh OUTPUT. Several INPUT clouds "
    "(in one frame), a Stanford .conf alignment file or an E57 file are meshed together as a scan set.",
    epilog="Exit codes: 0 mesh written; 1 bad input or failed run; 2 usage error; 3 mesh written but the "
    "peak memory exceeded --memory-limit; 130 interrupted (SIGINT); 143 terminated (SIGTERM).",
)
@click.argument("input_paths", metavar="INPUT...", nargs=-1, type=click.Path(dir_okay=True, path_type=str))
@_path_option("-o", "--output", "output_path", help="Output PLY mesh (written only when complete).")
@click.option(
    "--diameter",
    type=float,
    default=None,
    help="Initial ball diameter in input units [default: chosen from the point spacing].",
)
@click.option(
    "--max-diameter",
    type=float,
    default=None,
    help=f"Largest ball diameter of the growing passes [default: {Settings.DEFAULT_MAX_DIAMETER_FACTOR:g} x diameter].",
)
@_choice_option(
    "--normals",
    NORMAL_MODES,
    "auto",
    "auto: use the input's nx,ny,nz if present, else estimate; input: require them; estimate: ignore them.",
)
@click.option(
    "--viewpoint",
    type=_Viewpoint(),
    default=None,
    help="Orient the normals towards this scanner position (implies --orient viewpoint).",
)
@_choice_option(
    "--orient",
    ORIENT_MODES,
    "auto",
    "Which way estimated normals and faces point: up (the sensor side of terrain and scenes scanned from "
    "above), outward (closed objects), viewpoint (towards --viewpoint); auto: up for an open surface, outward "
    "for a closed one.",
)
@_choice_option(
    "--height-field",
    ("auto", "on", "off"),
    "auto",
    "Mesh the cloud as a height field seen from above (every face facing up); auto: under the up rule, "
    "when it is much wider than high and few of its normals are steep (aerial tiles).",
)
@click.option(
    "--max-hole",
    type=int,
    default=Settings.max_hole,
    show_default=True,
    help="Largest hole, in boundary edges, closed by Delaunay filling; 0 disables filling.",
)
@click.option(
    "--slices",
    "n_slices",
    type=click.IntRange(min=1),
    default=None,
    help="Stream the cloud in this many spatial slices (out-of-core path).",
)
@click.option(
    "--memory-limit",
    "memory_limit",
    type=str,
    default=None,
    help="Memory budget such as 512MB or 2GB; slices are sized to fit it, and a measured peak above it "
    "exits with code 3 [default: half the available memory, not checked]. Clouds that do not fit are streamed.",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=os.cpu_count() or 1,
    show_default="number of cores",
    help="Processes meshing slices at the same time in a streamed run (the memory limit covers them all), "
    "threads meshing regions of a large cloud in core; with --slices fixed the output does not depend on it.",
)
@_text_option(
    "--scheduler",
    "tcp://HOST:PORT",
    "Mesh the slices on the workers of this running Dask scheduler (streamed path; needs "
    "hybrid-mesher[dask] and a --workspace every worker sees at the same path).",
)
@_text_option(
    "--cluster",
    "local:N",
    "Mesh the slices on a Dask LocalCluster of N single-threaded worker processes started on this machine "
    "(streamed path; needs hybrid-mesher[dask]).",
)
@_path_option(
    "--workspace", file_okay=False, help="Folder for the slice files of a streamed run [default: the output's folder]."
)
@_path_option(
    "--stats-json", dir_okay=False, help="Also write the run report as JSON to this file (written when the mesh is)."
)
@_text_option(
    "--classes",
    "LIST",
    "Keep only points of these ASPRS classes: numbers and/or names, comma-separated (2,9 or ground,water); "
    "reads the 'classification' of LAS/LAZ points (or PLY vertices).",
)
@_choice_option(
    "--returns",
    RETURN_MODES,
    "all",
    "Keep only first or last returns (LAS/LAZ return_number, number_of_returns).",
)
@click.option(
    "--warm-up",
    "warm_up",
    is_flag=True,
    help="Compile the numba kernels into their cache (or check that they load from it) and exit; "
    "takes no INPUT or -o. See NUMBA_CACHE_DIR in the README.",
)
@click.option("--no-rotate", is_flag=True, help="Do not pivot the ball on the other side of an edge (3D rotation).")
@click.option("--ascii", "ascii_out", is_flag=True, help="Write ASCII PLY instead of binary little-endian.")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for more).")
@click.option("-q", "--quiet", count=True, help="Less log output: -q hides warnings, progress and the report.")
@click.version_option(__version__, "--version", prog_name="hybrid-mesh", message="%(prog)s %(version)s")
@click.pass_context
def main(ctx: click.Context, **options: Any) -> None:
    """Exit codes: 0 success, 1 bad input or failed run, 2 usage error, 3 memory limit exceeded,
    130 interrupted, 143 terminated."""
    o = _Options(**options)
    verbosity = o.verbose - o.quiet
    handler = _configure_logging(verbosity)
    release_freed_memory_promptly()
    if o.warm_up:
        if o.input_paths or o.output_path is not None:
            raise click.UsageError("--warm-up takes no INPUT or -o", ctx)
        _warm_up_kernels(o.quiet)
        return
    run = _check_usage(ctx, o)
    before = _file_identity(o.output_path)
    try:
        run.parse(o)
    except ConfigError as e:
        raise click.UsageError(_said(e), ctx) from None
    stats = _run_guarded(ctx, o, run, handler, before)
    if verbosity >= 0:
        click.echo(_report(stats, ", ".join(o.input_paths), o.output_path, run.limit), err=True)
    global _quick_exit
    _quick_exit = not run.streamed  # (worker processes have their own clean-up to finish)
    if run.limit is not None and stats.peak_memory_mb * _MIB > run.limit:
        raise _Failure(
            f"{o.output_path}: peak memory {stats.peak_memory_mb:.1f} MiB exceeded the limit of "
            f"{run.limit / _MIB:.1f} MiB (--memory-limit {o.memory_limit})",
            EXIT_MEMORY,
        )


@dataclass
class _Options:
    """The command line, as click parsed it."""

    input_paths: tuple[str, ...]
    output_path: str | None
    diameter: float | None
    max_diameter: float | None
    normals: str
    viewpoint: tuple[float, float, float] | None
    orient: str
    height_field: str
    max_hole: int
    no_rotate: bool
    ascii_out: bool
    warm_up: bool
    n_slices: int | None
    memory_limit: str | None
    stats_json: str | None
    workers: int
    scheduler: str | None
    cluster: str | None
    workspace: str | None
    classes: str | None
    returns: str
    verbose: int
    quiet: int


@dataclass
class _Run:
    """What the options decide: the strategy (scan set, sliced or in core) and its inputs."""

    input_path: str
    scan_set: bool
    on_dask: str | None
    settings: Settings | None = None
    point_filter: PointFilter | None = None
    limit: int | None = None
    local_workers: int | None = None
    streamed: bool = False

    def parse(self, o: _Options) -> None:
        """The settings, filter and limits of the options.

        Raises
        ------
        ConfigError
        """
        self.point_filter = PointFilter.from_options(o.classes, o.returns)
        if self.scan_set and self.point_filter is not None:
            raise ConfigError("--classes and --returns need a single input cloud, not a scan set")
        self.settings = Settings(
            diameter=o.diameter,
            max_diameter=o.max_diameter,
            normals=o.normals,
            viewpoint=o.viewpoint,
            orient=o.orient,
            height_field={"auto": None, "on": True, "off": False}[o.height_field],
            max_hole=o.max_hole,
            rotate_ball=not o.no_rotate,
        )
        self.limit = parse_size(o.memory_limit) if o.memory_limit is not None else None
        self.local_workers = None
        if o.cluster is not None:
            # (imported here: the distributed module brings the slice tasks, and with them
            # numba and scipy: --help, --version and argument errors need neither, and a run
            # in core loads them in the background)
            from .distributed import parse_cluster

            self.local_workers = parse_cluster(o.cluster)
        if o.scheduler is not None and not o.scheduler.strip():
            raise ConfigError("--scheduler needs an address such as tcp://HOST:PORT")


def _check_usage(ctx: click.Context, o: _Options) -> _Run:
    """The inputs and the options that exclude each other (click.UsageError)."""
    for name, given in (("input_paths", o.input_paths or None), ("output_path", o.output_path)):
        if given is None:  # (an empty -o "" is given, and refused below in one line)
            raise click.MissingParameter(ctx=ctx, param=next(p for p in ctx.command.params if p.name == name))
    input_path = o.input_paths[0]  # names the run in messages
    scan_set = len(o.input_paths) > 1 or is_scan_set_file(input_path)
    if scan_set and o.n_slices is not None:
        raise click.UsageError("--slices needs a single input cloud; scan sets are meshed in core", ctx)
    if o.scheduler is not None and o.cluster is not None:
        raise click.UsageError("--scheduler and --cluster exclude each other", ctx)
    on_dask = "scheduler" if o.scheduler is not None else "cluster" if o.cluster is not None else None
    if scan_set and on_dask:
        raise click.UsageError(f"{_flag(on_dask)} needs a single input cloud; scan sets are meshed in core", ctx)
    return _Run(input_path, scan_set, on_dask)


def _mesh(o: _Options, run: _Run, progress: ProgressCallback | None) -> RunStats:
    """The run, by the strategy its inputs and options choose (:func:`hybrid_mesher.strategies.mesh`)."""
    executor = None
    if run.on_dask:
        from .distributed import DaskSliceExecutor, require_distributed

        require_distributed(run.on_dask)
        executor = DaskSliceExecutor(o.scheduler, run.local_workers, memory_limit=run.limit, name=run.input_path)
    stats, strategy = mesh(
        o.input_paths, o.output_path, run.settings, ascii=o.ascii_out, progress=progress, workers=o.workers,
        point_filter=run.point_filter, n_slices=o.n_slices, memory_limit=run.limit, executor=executor,
        workspace=o.workspace,
    )
    run.streamed = strategy == Strategy.SLICED
    return stats


def _mesh_and_record(o: _Options, run: _Run, handler: Any, line: ProgressLine | None) -> RunStats:
    """The run with its progress ``line``, then the ``--stats-json`` record."""
    if line is not None:
        handler.before_emit = line.clear
    try:
        if o.stats_json is not None:
            for path in o.input_paths:
                _check_stats_path(o.stats_json, path, o.output_path)
        stats = _mesh(o, run, _progress_logger(line))
    finally:
        if line is not None:
            line.clear()
            handler.before_emit = None
    if o.stats_json is not None:
        try:
            write_json(o.stats_json, _stats_record(stats, ", ".join(o.input_paths), o.output_path, run.streamed,
                                                   run.limit))
        except HybridMesherError:
            # a failed run leaves no output: the mesh goes with the report it lacks
            with contextlib.suppress(OSError, HybridMesherError):
                os.unlink(output_target(o.output_path))
            raise
    return stats


def _run_guarded(ctx: click.Context, o: _Options, run: _Run, handler: Any,
                 before: tuple[int, int] | None) -> RunStats:
    """:func:`_mesh_and_record`, every error it can end in turned into its one line and exit code."""
    input_path, output_path = run.input_path, o.output_path
    # the progress line only where someone watches it, and never with -q
    line = ProgressLine(sys.stderr) if o.quiet == 0 and _stderr_is_terminal() else None
    # first run: one line while the kernels compile (nothing when they come from the cache)
    report = CompileReport(sys.stderr, show=None if line is None else line.show) if o.quiet == 0 else None
    try:
        with _sigterm_as_interrupt(), warnings.catch_warnings(), compile_report(report):
            warnings.showwarning = _log_warning
            return _mesh_and_record(o, run, handler, line)
    except ConfigError as e:
        raise click.UsageError(_said(e), ctx) from None
    except HybridMesherError as e:
        raise _Failure(_said(e)) from None
    except MemoryError:
        raise _Failure(f"{input_path}: out of memory") from None
    except _Terminated:
        _remove_if_written(output_path, before)
        raise _Failure(f"{input_path}: terminated (SIGTERM)", EXIT_SIGTERM) from None
    except KeyboardInterrupt:
        _remove_if_written(output_path, before)
        raise _Failure(f"{input_path}: interrupted (SIGINT)", EXIT_SIGINT) from None
    except OSError as e:
        # library code turns the I/O errors it expects into OutputError/InputError;
        # this is the last line of defence for the rest (temporary folders, ...)
        raise _Failure(_os_error_message(e, output_path)) from None


def _warm_up_kernels(quiet: int) -> None:
    """``--warm-up``: load or compile every kernel, then say where they are cached."""
    import time

    line = ProgressLine(sys.stderr) if quiet == 0 and _stderr_is_terminal() else None
    report = CompileReport(sys.stderr, show=None if line is None else line.show) if quiet == 0 else None
    t0 = time.perf_counter()
    try:
        with _sigterm_as_interrupt(), compile_report(report):
            n = kernels.warm_up()
    except _Terminated:
        raise _Failure("--warm-up: terminated (SIGTERM)", EXIT_SIGTERM) from None
    except KeyboardInterrupt:
        raise _Failure("--warm-up: interrupted (SIGINT)", EXIT_SIGINT) from None
    where = kernels.kernels_cache_folder()
    if quiet == 0:
        compiled = report.count if report is not None else 0
        click.echo(
            f"{n} kernels ready ({compiled} compilations) in {time.perf_counter() - t0:.1f} s; "
            + (f"cache: {where}" if where else "not cached: no writable folder (set NUMBA_CACHE_DIR)"),
            err=True,
        )


def _os_error_message(e: OSError, output_path: str) -> str:
    problem = "permission denied" if isinstance(e, PermissionError) else str(e.strerror or e)
    problem = problem[:1].lower() + problem[1:]
    folder = os.path.dirname(os.path.abspath(output_path))
    if e.filename is None or os.path.dirname(os.path.abspath(os.fsdecode(e.filename))) == folder:
        # a temporary file or folder next to the output: the output cannot be written
        return _one_line(f"{output_path}: cannot write: {problem}")
    return _one_line(f"{os.fsdecode(e.filename)}: {problem}")


def _stderr_is_terminal() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _check_stats_path(stats_json: str, input_path: str, output_path: str) -> None:
    """Before any work: the JSON file must be writable and be neither the input nor the output."""
    if os.path.abspath(stats_json) == os.path.abspath(output_path):
        raise ConfigError(f"--stats-json {stats_json}: is the output mesh")
    try:
        check_output_path(input_path, stats_json)
    except OutputIsInputError:
        raise ConfigError(f"--stats-json {stats_json}: is the input file") from None


def _stats_record(stats: RunStats, input_path: str, output_path: str, streamed: bool, limit: int | None) -> dict:
    """What ``--stats-json`` writes: the shared run statistics plus the run's files and limit."""
    record = stats.summary()
    record.update(
        input=input_path,
        output=output_path,
        streamed=streamed,
        memory_limit_mb=None if limit is None else limit / _MIB,
    )
    return record


def _report(stats: RunStats, input_path: str, output_path: str, limit: int | None) -> str:
    return stats.format_report([("input", input_path), ("output", output_path)], memory_limit_bytes=limit)


#: set by a finished in-core run: nothing is left to clean up but the interpreter itself
_quick_exit = False


def run() -> None:
    """The ``hybrid-mesh`` entry point: :func:`main`, then, after an in-core run, an
    immediate exit with its code.

    By then the mesh file is complete and renamed and the logs are flushed; what is left
    is the interpreter's teardown, where numba and LLVM free their state module by module
    (0.2 s, about a tenth of meshing a million points)."""
    try:
        main(prog_name="hybrid-mesh")
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    if not _quick_exit:
        sys.exit(code)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or broken pipe: nothing more can be said
            pass
    os._exit(code)
