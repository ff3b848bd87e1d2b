"""File to file: read a PLY point cloud, reconstruct a mesh in core, write a PLY mesh."""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from . import __version__
from .config import Settings
from .errors import InputError, OutputError, OutputIsInputError, ReconstructionError
from .io.filters import PointFilter
from .io.inputs import read_input
from .io.ply_reader import NORMAL_PROPERTIES, point_arrays
from .io.ply_writer import PlyMeshWriter, output_target
from .normals_policy import NormalsPolicy, unusable_normals
from .stats import PeakMemoryMonitor, ProgressCallback, RunStats, RunTimer

__all__ = [
    "MeshFileStats",
    "mesh_file",
    "check_output_path",
    "header_comments",
    "measured_run",
    "output_vertices",
    "said_of",
    "unusable_normals",
]

logger = logging.getLogger(__name__)


@dataclass
class MeshFileStats(RunStats):
    """What one :func:`mesh_file` run did: a :class:`~hybrid_mesher.stats.RunStats` plus file details.

    ``points`` counts the input's vertices, ``points_filtered`` those a
    :class:`~hybrid_mesher.io.filters.PointFilter` left out, ``points_dropped`` those
    with a non-finite coordinate (neither meshed nor written) and ``points_used`` those in at
    least one triangle (as in the streamed run). ``io_time_s`` holds ``"read"`` and
    ``"write"`` seconds.

    Attributes
    ----------
    input, output : str
        The files read and written.
    vertices_written : int
        Vertices in the output (input points minus the dropped ones, plus any the
        reconstruction added).
    normals_added : bool
        True when the input had no normals and float32 ``nx, ny, nz`` were added.
    reconstruct_time_s : float
        Wall seconds spent in :func:`~hybrid_mesher.core.reconstruct`.
    reconstruction : dict
        The reconstruction's own statistics (passes, holes, ...), as a dict.
    """

    input: str = ""
    output: str = ""
    vertices_written: int = 0
    normals_added: bool = False
    reconstruct_time_s: float = 0.0
    reconstruction: dict[str, Any] = field(default_factory=dict)


_warm_up_lock = threading.Lock()
_warm_up_thread: threading.Thread | None = None


def _warm_up_pivot() -> None:
    """Load the pivot's compiled kernels (and numba) when they are cached; any failure is
    left to the real call. Nothing is compiled here on a first run: the run compiles what
    it needs in its own thread, which costs less (measured: about 1.5 CPU-s less system
    time, in CPython's mapping and unmapping of frame-stack chunks)."""
    try:
        from . import kernels
        from .fragments import warm_up as warm_up_fragments
        from .pivot import run_pass, warm_up

        if not kernels.dispatcher_is_cached(run_pass):
            return
        with kernels.quiet_thread():  # its tiny passes are not the run's
            warm_up()  # (not the kernel for given faces: loaded when needed)
            warm_up_fragments()
    except Exception:  # the pivot loads its kernels itself when called, and reports its own errors
        logger.debug("pivot warm-up failed", exc_info=True)


def _start_warm_up() -> None:
    """Start :func:`_warm_up_pivot` in a daemon thread, once per process.

    Importing numba and loading the cached kernels is a fixed cost of about half a
    second before the first pivot; done in the background it overlaps the checks and
    copies before the pivot (mostly numpy, which releases the interpreter lock). A
    daemon thread never delays exit.
    """
    global _warm_up_thread
    with _warm_up_lock:
        if _warm_up_thread is None:
            _warm_up_thread = threading.Thread(target=_warm_up_pivot, name="hybrid-mesher-warm-up", daemon=True)
            _warm_up_thread.start()


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_output_path(input_path: str | os.PathLike, output_path: str | os.PathLike) -> None:
    """Fail early, before any work, when the output cannot be written.

    Raises
    ------
    OutputError
        ``output_path`` is empty, the input file, a directory, an existing file that
        is not a regular one (a device, a FIFO), or its folder (that of its target,
        for a symbolic link) is missing or not writable.
    """
    out = os.fspath(output_path)
    if out != "" and _same_file(os.fspath(input_path), out):
        raise OutputIsInputError.of(out, "output path is the input file")
    target = output_target(out)
    folder = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(folder):
        raise OutputError(f"{out}: output folder does not exist")
    if not os.access(folder, os.W_OK):
        raise OutputError(f"{out}: cannot write: permission denied")


def header_comments(*lines: str) -> list[str]:
    """The header comments of a mesh written by any path: the generator, then ``lines``."""
    return [f"generated by hybrid_mesher {__version__}", *lines]


@contextlib.contextmanager
def measured_run(stats: RunStats) -> Iterator[RunTimer]:
    """The phase timer of a file-to-file run, under the peak-memory monitor; both are
    recorded in ``stats`` when the run ends."""
    timer = RunTimer()
    with PeakMemoryMonitor() as monitor:
        yield timer
    stats.record(timer, monitor)


@contextlib.contextmanager
def said_of(path: str) -> Iterator[None]:
    """Input and reconstruction errors of the arrays read from ``path`` said of that file
    (the library below speaks of arrays)."""
    try:
        yield
    except (InputError, ReconstructionError) as e:
        raise e.at(path) from None


def output_vertices(vertex: np.ndarray, normals: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """The output vertex layout of every path: the input's vertex properties, plus float32
    ``nx, ny, nz`` when it had none (and the computed normals in its own ``nx``/``ny``/``nz``
    when it had only some).

    Parameters
    ----------
    vertex : (n,) structured ndarray
        The input's vertex rows written.
    normals : (n', 3) float, optional
        The computed normals of those rows (n' >= n); ``None``: the input's are kept.

    Returns
    -------
    vertex : (n,) structured ndarray
    normals_added : bool
    """
    names = vertex.dtype.names
    if normals is None or all(n in names for n in NORMAL_PROPERTIES):
        return vertex, False
    # None or only some of nx, ny, nz: all three get the computed values (an input nx, ny
    # beside a computed nz would be no direction), the missing ones as float32
    extra = [n for n in NORMAL_PROPERTIES if n not in names]
    dtype = np.dtype([(n, vertex.dtype.fields[n][0]) for n in names] + [(n, "<f4") for n in extra])
    out = np.empty(len(vertex), dtype=dtype)
    for name in names:
        if name not in NORMAL_PROPERTIES:
            out[name] = vertex[name]
    for k, name in enumerate(NORMAL_PROPERTIES):
        # points the reconstruction skipped (exact duplicates) have no normal: write 0
        column = np.nan_to_num(normals[: len(vertex), k], nan=0.0)
        if out.dtype[name].kind != "f":
            column = np.rint(column)  # an integer property: -1, 0 or 1 at best
        out[name] = column
    return out, True


@dataclass(frozen=True)
class _VertexSource:
    """A binary input whose vertex rows can be read again in chunks, and its state then."""

    reader: Any  # io.chunked.PlyVertexSource
    size: int
    mtime_ns: int


def _vertex_source(path: str) -> _VertexSource | None:
    """The input as a chunked vertex source, or None when its rows cannot be read so
    (then the vertex element stays in memory)."""
    from .io.chunked import PlyVertexSource

    try:
        st = os.stat(path)
        return _VertexSource(PlyVertexSource(path), st.st_size, st.st_mtime_ns)
    except (InputError, OSError):
        return None


def _write_from_source(
    source: _VertexSource,
    out_path: str,
    vertex_dtype: np.dtype,
    n_used: int,
    added_normals: np.ndarray | None,
    faces: np.ndarray,
    ascii: bool,
    comments: list[str],
) -> tuple[int, bool]:
    """Write the mesh with the input's finite vertex rows read again chunk by chunk
    (the same bytes as from the vertex element in memory). Returns (vertices written,
    normals added)."""
    st = os.stat(source.reader.path)
    changed = InputError.of(source.reader.name, "the file changed while it was being meshed")
    if (st.st_size, st.st_mtime_ns) != (source.size, source.mtime_ns):
        raise changed
    empty, normals_added = output_vertices(np.zeros(0, vertex_dtype), None if added_normals is None else added_normals[:0])
    written = 0
    with PlyMeshWriter(out_path, empty.dtype, n_used, ascii=ascii, comments=comments) as w:
        for _, chunk in source.reader.iter_chunks(warn=False):  # (read_cloud has warned)
            ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
            if not ok.all():
                chunk = chunk[ok]
            rows = None if added_normals is None else added_normals[written : written + len(chunk)]
            w.write_vertices(output_vertices(chunk, rows)[0])
            written += len(chunk)
        if written != n_used:
            raise changed
        w.write_faces(faces)
    return written, normals_added


@dataclass
class _Arrays:
    """What an in-core run meshes and writes.

    ``vertex`` is ``None`` when the rows are read again from ``source`` for the output
    (then ``points`` and ``normals`` are the only copy, and ``copy`` is False)."""

    points: np.ndarray
    normals: np.ndarray | None
    vertex: np.ndarray | None
    vertex_dtype: np.dtype
    source: _VertexSource | None
    has_normals: bool
    copy: bool = True


def _read(in_path: str, point_filter: PointFilter | None, stats: MeshFileStats) -> tuple[Any, bool]:
    """Read the input (and apply the filter); returns the cloud and whether it was filtered."""
    cloud = read_input(in_path)
    stats.points = len(cloud)
    filtered = point_filter is not None and point_filter.active
    if filtered:
        kept = point_filter.apply(cloud.vertex, in_path)
        cloud = replace(cloud, vertex=kept, points=None, normals=None)
        cloud.points, cloud.normals = point_arrays(kept)
    stats.points_filtered = stats.points - len(cloud.points)
    return cloud, filtered


def _meshed_arrays(cloud: Any, filtered: bool, in_path: str, settings: Settings, stats: MeshFileStats) -> _Arrays:
    """The finite rows of the cloud, and the normals to mesh with (counts in ``stats``)."""
    # points and normals are views of the vertex rows (for the usual layouts): the
    # vertex element is the only copy of the cloud held here (reconstruct makes its
    # own float64 one)
    points, normals, vertex = cloud.points, cloud.normals, cloud.vertex
    # a binary file's vertex rows are read again, chunk by chunk, when the output is
    # written: the reconstruction then works on the only copy of the cloud in memory
    # (filtered rows are not the file's rows, and LAS/LAZ are not read twice)
    source = _vertex_source(in_path) if cloud.format.startswith("binary") and not filtered else None
    finite = np.isfinite(points).all(axis=1)
    stats.points_dropped = int(len(finite) - np.count_nonzero(finite))
    if stats.points_dropped:
        logger.warning("%s: %d points with non-finite coordinates are not meshed and not written",
                       in_path, stats.points_dropped)
        vertex = vertex[finite]
        points, normals = point_arrays(vertex)
    del finite
    stats.points_used = len(points)
    has_normals = normals is not None
    policy = NormalsPolicy.from_settings(settings)
    if has_normals and policy.mode != "estimate":
        if not policy.input_usable(int(np.count_nonzero(unusable_normals(normals))), in_path):
            normals = None  # the output keeps them as read; the mesh uses estimated ones
    elif has_normals:
        normals = None  # (not meshed with)
    arrays = _Arrays(points, normals, vertex, vertex.dtype, source, has_normals)
    if source is not None:
        arrays.points = np.array(points, dtype=np.float64, order="C")
        arrays.normals = None if normals is None else np.array(normals, np.float32, order="C")
        arrays.vertex, arrays.copy = None, False
    return arrays


def _reconstruct(arrays: _Arrays, in_path: str, settings: Settings, progress: ProgressCallback | None,
                 workers: int) -> Any:
    """:func:`~hybrid_mesher.core.reconstruct` of the arrays (given up here), its errors said
    of the file; a run that made no triangle fails."""
    from .core import no_triangle_error, reconstruct

    with said_of(in_path):
        result = reconstruct(arrays.points, arrays.normals, settings=settings, progress=progress, workers=workers,
                             copy=arrays.copy)
    arrays.points = arrays.normals = None
    if len(result.faces) == 0:
        raise no_triangle_error(in_path, [float(p.diameter) for p in result.stats.passes])
    return result


def _write_mesh(arrays: _Arrays, result: Any, out_path: str, ascii: bool, stats: MeshFileStats) -> None:
    """Write the input's vertex rows (plus the computed normals where it had none) and the faces."""
    faces = np.asarray(result.faces)
    # the result's normals are written only where the input has none
    added_normals = None if arrays.has_normals else np.asarray(result.normals)
    comments = header_comments()
    if arrays.source is None:
        out_vertex, stats.normals_added = output_vertices(arrays.vertex, added_normals)
        with PlyMeshWriter(out_path, out_vertex.dtype, len(out_vertex), ascii=ascii, comments=comments) as w:
            w.write_vertices(out_vertex)
            w.write_faces(faces)
        stats.vertices_written = len(out_vertex)
    else:
        stats.vertices_written, stats.normals_added = _write_from_source(
            arrays.source, out_path, arrays.vertex_dtype, stats.points_used, added_normals, faces, ascii, comments
        )
    stats.triangles = int(len(faces))


def _record(stats: MeshFileStats, timer: RunTimer, rstats: Any) -> None:
    """The reconstruction's time and its own statistics, in ``stats``."""
    stats.reconstruct_time_s = timer.phases.get("reconstruct", 0.0)
    stats.reconstruction = asdict(rstats)
    stats.diameters = [float(p.diameter) for p in rstats.passes]
    stats.points_reached = [int(p.points_reached) for p in rstats.passes]
    stats.points_inserted = int(rstats.points_inserted)
    stats.holes_filled = int(rstats.holes_filled)
    stats.normals_source = str(rstats.normals_source)
    stats.orientation = str(rstats.orientation)
    stats.height_field = bool(rstats.height_field)
    stats.points_used = int(rstats.points_used)


def mesh_file(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike,
    settings: Settings | None = None,
    *,
    ascii: bool = False,
    progress: ProgressCallback | None = None,
    workers: int = 1,
    point_filter: PointFilter | None = None,
) -> MeshFileStats:
    """Mesh a point cloud (PLY, LAS or LAZ) into a PLY triangle mesh, in core.

    The output's vertex element carries the input's vertex properties in input
    order (float32 ``nx, ny, nz`` are added when the input has no normals); points
    with a non-finite coordinate are neither meshed nor written, and are counted.
    The output is written through a temporary file and appears only when complete.

    Parameters
    ----------
    input_path : str or path-like
        PLY point cloud (faces, if any, are ignored), or LAS/LAZ (see
        :mod:`hybrid_mesher.io.las`).
    output_path : str or path-like
        PLY mesh to write; must differ from ``input_path``.
    settings : Settings, optional
        Reconstruction options; defaults to ``Settings()``.
    ascii : bool
        Write ASCII PLY instead of binary little-endian.
    progress : callable(stage, done, total), optional
        Passed on to the reconstruction.
    workers : int
        Threads of the reconstruction (the output does not depend on it).
    point_filter : PointFilter, optional
        Mesh and write only the points it keeps (``--classes``, ``--returns``); the
        others are counted in ``points_filtered``.

    Returns
    -------
    MeshFileStats

    Raises
    ------
    InputError
        The input cannot be read or has too few usable points.
    ReconstructionError
        Meshing failed on valid input.
    OutputError
        The output cannot be written.
    ConfigError
        Contradictory settings found by the reconstruction.

    All messages are one line; input and reconstruction errors start with the
    input path, output errors with the output path. The first call in a process also
    loads the pivot's compiled kernels in a daemon thread once the input is read.
    """
    settings = settings if settings is not None else Settings()
    in_path, out_path = os.fspath(input_path), os.fspath(output_path)
    stats = MeshFileStats(input=in_path, output=out_path)
    check_output_path(in_path, out_path)
    with measured_run(stats) as timer:
        with timer.phase("read"):
            cloud, filtered = _read(in_path, point_filter, stats)
        # only now: an unreadable input is reported without waiting on it, and the
        # short read itself gains little (both need the interpreter lock)
        _start_warm_up()
        arrays = _meshed_arrays(cloud, filtered, in_path, settings, stats)
        del cloud
        with timer.phase("reconstruct"):
            result = _reconstruct(arrays, in_path, settings, progress, workers)
        with timer.phase("write"):
            _write_mesh(arrays, result, out_path, ascii, stats)
    _record(stats, timer, result.stats)
    logger.info(
        "%s: %d vertices, %d triangles (read %.2f s, reconstruct %.2f s, write %.2f s)", out_path,
        stats.vertices_written, stats.triangles, stats.io_time_s["read"], stats.reconstruct_time_s,
        stats.io_time_s["write"],
    )
    return stats
