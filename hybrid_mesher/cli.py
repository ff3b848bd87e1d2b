"""The ``hybrid-mesh`` command: parse options, call :func:`hybrid_mesher.files.mesh_file`, report."""

from __future__ import annotations

import logging
import math
import sys
import time

import click

from . import __version__
from .config import NORMAL_MODES, Settings
from .errors import ConfigError, HybridMesherError
from .files import mesh_file
from .slices import parse_size
from .streaming import mesh_file_streaming, needs_streaming

__all__ = ["main"]

logger = logging.getLogger(__name__)

_PACKAGE_LOGGER = "hybrid_mesher"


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
    """Marks the handler this command installed, so repeated calls replace it."""


def _configure_logging(verbosity: int) -> None:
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


def _progress_logger():
    """A progress callback that logs each new stage once (at INFO)."""
    last = {"stage": None}

    def progress(stage: str, done: int, total: int) -> None:
        if stage != last["stage"]:
            last["stage"] = stage
            logger.info("%s ...", stage)

    return progress


def _one_line(message: str) -> str:
    return " ".join(str(message).split())


@click.command(
    name="hybrid-mesh",
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Mesh the PLY point cloud INPUT into the PLY triangle mesh OUTPUT.",
)
@click.argument("input_path", metavar="INPUT", type=click.Path(dir_okay=True, path_type=str))
@click.option(
    "-o",
    "--output",
    "output_path",
    required=True,
    type=click.Path(path_type=str),
    help="Output PLY mesh (written only when complete).",
)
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
@click.option(
    "--normals",
    type=click.Choice(NORMAL_MODES),
    default="auto",
    show_default=True,
    help="auto: use the input's nx,ny,nz if present, else estimate; input: require them; estimate: ignore them.",
)
@click.option(
    "--viewpoint",
    type=_Viewpoint(),
    default=None,
    help="Orient estimated normals towards this scanner position.",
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
    help="Memory budget such as 512MB or 2GB; slices are sized to fit it "
    "[default: half the available memory]. Clouds that do not fit are streamed.",
)
@click.option("--no-rotate", is_flag=True, help="Do not pivot the ball on the other side of an edge (3D rotation).")
@click.option("--ascii", "ascii_out", is_flag=True, help="Write ASCII PLY instead of binary little-endian.")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for more).")
@click.option("-q", "--quiet", count=True, help="Less log output: -q hides warnings and the summary.")
@click.version_option(__version__, "--version", prog_name="hybrid-mesh", message="%(prog)s %(version)s")
@click.pass_context
def main(
    ctx: click.Context,
    input_path: str,
    output_path: str,
    diameter: float | None,
    max_diameter: float | None,
    normals: str,
    viewpoint: tuple[float, float, float] | None,
    max_hole: int,
    no_rotate: bool,
    ascii_out: bool,
    n_slices: int | None,
    memory_limit: str | None,
    verbose: int,
    quiet: int,
) -> None:
    """Exit codes: 0 success, 1 bad input or failed run, 2 usage error."""
    verbosity = verbose - quiet
    _configure_logging(verbosity)
    try:
        settings = Settings(
            diameter=diameter,
            max_diameter=max_diameter,
            normals=normals,
            viewpoint=viewpoint,
            max_hole=max_hole,
            rotate_ball=not no_rotate,
        )
    except ConfigError as e:
        raise click.UsageError(_one_line(e), ctx) from None

    t0 = time.perf_counter()
    try:
        limit = parse_size(memory_limit) if memory_limit is not None else None
        if n_slices is not None or limit is not None or needs_streaming(input_path):
            stats = mesh_file_streaming(
                input_path, output_path, settings, n_slices=n_slices, memory_limit=limit, ascii=ascii_out,
                progress=_progress_logger(),
            )
        else:
            stats = mesh_file(input_path, output_path, settings, ascii=ascii_out, progress=_progress_logger())
    except ConfigError as e:
        raise click.UsageError(_one_line(e), ctx) from None
    except HybridMesherError as e:
        raise click.ClickException(_one_line(e)) from None
    except MemoryError:
        raise click.ClickException(f"{input_path}: out of memory") from None
    wall = time.perf_counter() - t0

    if verbosity >= 0:
        dropped = (
            f" ({stats.points_dropped} non-finite dropped)" if stats.points_dropped else ""
        )
        click.echo(
            f"{output_path}: {stats.points} points{dropped}, {stats.triangles} triangles, {wall:.2f} s",
            err=True,
        )
