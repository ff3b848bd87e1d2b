"""The streamed run, file to file: passes over the input, the slice tasks, the output.

The file is read in passes over fixed-size chunks (bounds, a spacing sample, bucketing
into per-slice files in a workspace, copying vertices to the output); then the slices
are meshed by the tasks of :mod:`~hybrid_mesher.streaming.tasks`, in the order the
:class:`~hybrid_mesher.streaming.scheduler.TaskGraph` allows, on an executor, and each
slice's faces are appended to the output as soon as slices ``0 .. i`` are done.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Hashable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from .. import core
from ..config import Settings
from ..errors import ConfigError, InputError, OutputError, OutputIsInputError, literal
from ..files import check_output_path, header_comments, output_vertices
from ..io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource
from ..io.filters import PointFilter
from ..io.inputs import open_source
from ..io.ply_writer import PlyMeshWriter, output_target
from ..normals_policy import NormalsPolicy
from ..spacing import log_chosen_diameter
from ..stats import PeakMemoryMonitor, ProgressCallback, RunStats, RunTimer
from .bounds import Bounds, scan_bounds
from .executors import ProcessSliceExecutor, SliceExecutor
from .orientation import OrientationVotes, orientation_rule
from .plan import BASELINE_BYTES, BYTES_PER_POINT, MIN_CORE_OVERLAPS, OVERLAP_DIAMETERS, SlicePlan
from .plan import default_memory_limit, needs_streaming, plan_run, run_centre
from .sampling import estimate_spacing_streaming
from .scheduler import TaskGraph
from .tasks import MeshResult, NormalsMode, NormalsResult, SliceTask, mesh_task, normals_task
from .workspace import FACE_CHUNK, FaceSpool, SliceFile, Workspace, WorkspaceError, bucket_points, check_free_space
from .workspace import slice_workspace

__all__ = ["ProgressCallback", "StreamStats", "mesh_file_streaming", "needs_streaming"]

logger = logging.getLogger(__name__)

@dataclass
class StreamStats(RunStats):
    """What one streamed run did: :class:`~hybrid_mesher.stats.RunStats` plus the slice sizes.

    Attributes
    ----------
    diameter : float
        Initial ball diameter.
    slice_points : list of int
        Points (core and overlap) held by each slice.
    workers : int
        Processes that meshed the slices (1: the calling process itself).
    """

    diameter: float = 0.0
    slice_points: list[int] = field(default_factory=list)
    workers: int = 1


def _remap_output(global_index: np.ndarray, nonfinite: np.ndarray) -> np.ndarray:
    """Output vertex rows of input rows, given the sorted input rows that are not written."""
    return global_index - np.searchsorted(nonfinite, global_index, side="right")


# --------------------------------------------------------------------------- meshing the slices


class FaceSink(Protocol):
    """Where the slices' faces are appended: the output writer, or a :class:`FaceSpool`."""

    faces_written: int

    def write_faces(self, faces: np.ndarray) -> None: ...

    def flush(self) -> None: ...


@dataclass
class _Output:
    """Where the slices' faces go, in slice order, and what the run counts of them."""

    name: str
    workspace: Workspace
    writer: FaceSink
    nonfinite: np.ndarray
    stats: StreamStats
    timer: RunTimer
    progress: ProgressCallback | None
    after_slice: Callable[[int], None] | None
    n_slices: int
    used: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    meshed: dict[int, MeshResult] = field(default_factory=dict)
    failures: dict[int, str] = field(default_factory=dict)
    next_out: int = 0

    def add(self, result: MeshResult) -> None:
        """A slice is meshed: its files that are no longer needed go, and every slice
        whose predecessors are all done is appended."""
        i, work = result.index, self.workspace
        self.meshed[i] = result
        if result.failure:
            self.failures[i] = result.failure
        work.remove("normals", i)
        work.remove("pieces", i)
        if i % 2:
            for j in (i - 1, i + 1):
                work.remove("seam", j, i)
        while self.next_out in self.meshed:
            self._append(self.meshed[self.next_out])
            self.stats.holes_filled += self.meshed[self.next_out].holes
            self.next_out += 1
            if self.progress:
                self.progress("slices", self.next_out, self.n_slices)
            if self.after_slice:
                self.after_slice(self.next_out - 1)

    def _append(self, result: MeshResult) -> None:
        """Append slice ``i``'s faces to the output (in chunks, remapped to output rows)."""
        i = result.index
        with self.timer.phase("write"):
            faces = self.workspace.faces(i)
            for start in range(0, len(faces), FACE_CHUNK):
                chunk = np.asarray(faces[start:start + FACE_CHUNK])
                self.used[chunk.ravel()] = True
                self.writer.write_faces(_remap_output(chunk, self.nonfinite))
            del faces
            self.writer.flush()
        self.workspace.remove("faces", i)
        if result.failure:
            logger.debug("slice %d/%d not meshed: %s", i + 1, self.n_slices, result.failure)
        logger.info(
            "slice %d/%d: %d points (%d in core), %d faces written, %.2f s",
            i + 1, self.n_slices, result.points, result.core, result.faces, result.time_s,
        )


def slice_graph(base: SliceTask, files: list[SliceFile], orientation: Callable[[], list[np.ndarray]],
                flips: Callable[[], list[np.ndarray]], name: str = "") -> TaskGraph:
    """The steps of a streamed run and what each needs.

    With normals estimated on several slices (``NormalsMode.SPOOL``): every slice's
    normals (needing nothing), the orientation of all of them (in the driver), then the
    slices; otherwise the slices alone. An even slice needs nothing else, an odd one its
    two even neighbours, so the longest chain is three steps however many slices there are.

    Parameters
    ----------
    base : SliceTask
        The fields every slice's task shares.
    files : list of SliceFile
        One per slice.
    orientation : callable
        The ``("orientation", 0)`` step: ``() ->`` the signs per piece of every slice,
        once every slice's normals are in.
    flips : callable
        ``() ->`` that step's result (asked for by the slices that need it).
    name : str
        Names the run in messages.

    Returns
    -------
    TaskGraph
    """
    s = len(files)
    graph = TaskGraph(name)
    spool = base.normals_mode == NormalsMode.SPOOL
    after: tuple[Hashable, ...] = ()
    if spool:
        for i in range(s):
            graph.add(("normals", i), (), lambda i=i: (normals_task, replace(base, index=i, file=files[i])))
        after = (("orientation", 0),)
        graph.add(after[0], [("normals", i) for i in range(s)], orientation, local=True)
    for i in range(s):
        needs = after + tuple(("mesh", j) for j in (i - 1, i + 1) if i % 2 and j < s)

        def make(i: int = i) -> tuple[Callable[[SliceTask], MeshResult], SliceTask]:
            return mesh_task, replace(base, index=i, file=files[i], flips=flips()[i] if spool else None)

        graph.add(("mesh", i), needs, make)
    return graph


def _mesh_slices(name: str, base: SliceTask, files: list[SliceFile], runner: SliceExecutor, writer: FaceSink,
                 nonfinite: np.ndarray, stats: StreamStats, timer: RunTimer, progress: ProgressCallback | None,
                 after_slice: Callable[[int], None] | None) -> None:
    """Run the slice tasks as their inputs become ready; append the faces in slice order.

    The order in which tasks finish never reaches the output: each task's result is a
    function of its inputs only, and slice ``i``'s faces are appended once slices
    ``0 .. i`` are all done.
    """
    s = len(files)
    stats.slice_points = [f.n_points for f in files]
    out = _Output(name, base.workspace, writer, nonfinite, stats, timer, progress, after_slice, s,
                  used=np.zeros(stats.points, bool))
    votes = OrientationVotes(s, base.settings)
    decided: list[list[np.ndarray]] = []

    def on_done(key: Hashable, result: Any) -> None:
        if key == ("orientation", 0):
            decided.append(result)
        elif isinstance(result, NormalsResult):
            timer.add("read", result.read_s)
            votes.add(result.index, result.n_pieces, result.bands, result.top, result.up)
            if progress:
                progress("normals", votes.done, s)
        elif isinstance(result, MeshResult):
            timer.add("read", result.read_s)
            out.add(result)

    graph = slice_graph(base, files, votes.flips, lambda: decided[0], name)
    graph.run(runner, on_done)
    stats.points_used = int(out.used.sum())
    if out.failures and not out.used.any() and len(files) == 1:
        # one slice: its problem is the cloud's (with more, a slice's own problem, e.g.
        # collinear points in it, says nothing of the cloud: no triangle is reported)
        raise InputError(f"{name}: {out.failures[max(out.failures)]}")


# --------------------------------------------------------------------------- writing the output


def _copy_vertices(source: PlyVertexSource, bounds: Bounds, writer: PlyMeshWriter, chunk_points: int,
                   vertex_normals: Callable[[int, int], np.ndarray] | None = None) -> np.ndarray:
    """Copy the input's finite vertices to the output (with ``vertex_normals(start, end)``
    added when given); the sorted input rows that are not written, for face remapping.

    Returns
    -------
    (k,) int64
    """
    skipped = []
    for start, chunk in source.iter_chunks(chunk_points):
        nrm = None if vertex_normals is None else vertex_normals(start, start + len(chunk))
        if bounds.n_nonfinite:
            ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
            skipped.append(start + np.flatnonzero(~ok))
            chunk = chunk[ok]
            nrm = None if nrm is None else nrm[ok]
        writer.write_vertices(chunk if nrm is None else output_vertices(chunk, nrm)[0])
    return np.concatenate(skipped).astype(np.int64) if skipped else np.zeros(0, np.int64)


def _mesh_into_writer(source: PlyVertexSource, bounds: Bounds, out_path: Path, base: SliceTask,
                      files: list[SliceFile], runner: SliceExecutor, stats: StreamStats, timer: RunTimer,
                      progress: ProgressCallback | None, after_slice: Callable[[int], None] | None, ascii: bool,
                      comments: list[str], chunk_points: int) -> int:
    """Write the input's vertices, then mesh the slices appending their faces. Returns the faces written."""
    writer = PlyMeshWriter(out_path, source.vertex_dtype, bounds.n_finite, ascii=ascii, comments=comments)
    with writer:
        with timer.phase("write"):
            nonfinite = _copy_vertices(source, bounds, writer, chunk_points)
        _mesh_slices(source.name, base, files, runner, writer, nonfinite, stats, timer, progress, after_slice)
        if writer.faces_written == 0:  # (inside: the output is discarded)
            raise core.no_triangle_error(source.name, stats.diameters)
    return writer.faces_written


def _write_with_normals(source: PlyVertexSource, bounds: Bounds, out_path: Path, work: Workspace, n_slices: int,
                        spool: FaceSpool, ascii: bool, comments: list[str], chunk_points: int) -> int:
    """Write the input's finite vertices with float32 ``nx, ny, nz`` added (those each
    slice meshed its core points with, as in core), then the spooled faces. Returns the
    faces written."""
    saved = [v for v in (work.vertex_normals(i) for i in range(n_slices)) if v is not None]

    def vertex_normals(start: int, end: int) -> np.ndarray:
        nrm = np.zeros((end - start, 3), np.float32)
        for r, v in saved:
            lo, hi = np.searchsorted(r, [start, end])
            if hi > lo:
                nrm[np.asarray(r[lo:hi]) - start] = v[lo:hi]
        return nrm

    empty = output_vertices(np.zeros(0, source.vertex_dtype), np.zeros((0, 3), np.float32))[0]
    with PlyMeshWriter(out_path, empty.dtype, bounds.n_finite, ascii=ascii, comments=comments) as writer:
        nonfinite = _copy_vertices(source, bounds, writer, chunk_points, vertex_normals)
        del saved
        for faces in spool.chunks():
            writer.write_faces(_remap_output(faces, nonfinite))
    return writer.faces_written


# --------------------------------------------------------------------------- the run


def mesh_file_streaming(
    input_path: str | Path,
    output_path: str | Path,
    settings: Settings | None = None,
    *,
    n_slices: int | None = None,
    memory_limit: int | None = None,
    workers: int = 1,
    ascii: bool = False,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    progress: ProgressCallback | None = None,
    after_slice: Callable[[int], None] | None = None,
    point_filter: PointFilter | None = None,
    executor: SliceExecutor | None = None,
    workspace: str | Path | None = None,
) -> StreamStats:
    """Mesh a point cloud (PLY, LAS or LAZ) into a PLY mesh without holding the whole cloud in memory.

    Parameters
    ----------
    input_path, output_path : path
    settings : Settings, optional
    n_slices : int, optional
        Force this many slices (fewer when the cloud is too short for cores of
        ``MIN_CORE_OVERLAPS`` overlaps); otherwise the memory limit decides.
    memory_limit : int, optional
        Bytes the run may use, all processes together; default
        :func:`~hybrid_mesher.streaming.plan.default_memory_limit`.
    workers : int
        Processes meshing slices at the same time; 1 meshes them in this process. The
        output is the same for every value once ``n_slices`` fixes the slicing (more
        workers share the memory limit, and may need more slices). A script that runs
        this with ``workers > 1`` must guard its top level with ``if __name__ == "__main__":``.
    ascii : bool
        Write ASCII PLY.
    chunk_points : int
        Rows read per chunk in every pass.
    progress : callable(stage, done, total), optional
    after_slice : callable(slice index), optional
        Called after each slice's faces are appended (for tests and progress bars).
    point_filter : PointFilter, optional
        Mesh and write only the points it keeps, as :func:`~hybrid_mesher.files.mesh_file` does.
    executor : SliceExecutor, optional
        Where the slice tasks run (default: a
        :class:`~hybrid_mesher.streaming.executors.ProcessSliceExecutor` of ``workers``
        processes); the output does not depend on it. A given executor is entered
        before the file is read (a cluster that cannot be reached fails the run at
        once), and with its ``slice_memory`` it sizes the slices unless ``n_slices`` does.
    workspace : path, optional
        Folder in which the slice workspace is made (default: the output's folder); the
        executor's workers must see it at the same path.

    Returns
    -------
    StreamStats

    Raises
    ------
    InputError, OutputError, ConfigError, ReconstructionError
    """
    settings = settings or Settings()
    if int(workers) != workers or workers < 1:
        raise ConfigError.naming(f"$workers must be a positive integer, got {literal(repr(workers))}")
    timer, stats = RunTimer(), StreamStats()
    _check_paths(input_path, output_path)
    options = _Options(n_slices, memory_limit, int(workers), ascii, chunk_points, progress, after_slice,
                       point_filter, workspace)
    with contextlib.ExitStack() as stack:
        if executor is not None:
            # before the passes over the file: a cluster that cannot be reached is said at once
            executor = stack.enter_context(executor)
        monitor = stack.enter_context(PeakMemoryMonitor())
        _run_streaming(input_path, output_path, settings, stats, timer, options, executor)
    stats.points += stats.points_filtered  # (the rows above were numbered after filtering)
    stats.record(timer, monitor)
    logger.info(
        "%s: %d points, %d triangles, %d slices, peak %.0f MB", output_path, stats.points, stats.triangles,
        stats.slices, stats.peak_memory_mb,
    )
    return stats


def _check_paths(input_path: str | Path, output_path: str | Path) -> None:
    """Refuse an output that is the input or cannot be written: before any work, and
    before the slice workspace is made next to the output.

    Raises
    ------
    OutputError
    """
    try:
        if Path(output_path).resolve() == Path(input_path).resolve():
            raise OutputIsInputError.of(output_path, "output path is the input file")
    except OSError:
        pass
    check_output_path(input_path, output_path)


@dataclass(frozen=True)
class _Options:
    """The options of :func:`mesh_file_streaming` besides the settings and the executor."""

    n_slices: int | None
    memory_limit: int | None
    workers: int
    ascii: bool
    chunk_points: int
    progress: ProgressCallback | None
    after_slice: Callable[[int], None] | None
    point_filter: PointFilter | None
    workspace: str | Path | None


def _read_bounds(input_path: str | Path, settings: Settings, stats: StreamStats, timer: RunTimer,
                 options: _Options) -> tuple[PlyVertexSource, Bounds, bool]:
    """The bounds pass, and whether the input's normals are used. Fills the point counts.

    Raises
    ------
    InputError
    """
    with timer.phase("read"):
        source = open_source(input_path, options.point_filter)
        for name in getattr(source, "list_properties", ()):  # (as read_cloud says it in core)
            logger.warning("%s: vertex list property '%s' is not carried over to the output", source.name, name)
        bounds = scan_bounds(source, options.chunk_points)
    policy = NormalsPolicy.from_settings(settings)
    try:
        use_normals = policy.uses_input(source.has_normals)
    except InputError as e:
        raise e.at(source.name) from None
    # as in core: all of them estimated when some are unusable
    use_normals = use_normals and policy.input_usable(bounds.bad_normals, source.name)
    stats.points = bounds.n_points
    stats.points_filtered = getattr(source, "n_filtered", 0)
    stats.points_dropped = bounds.n_nonfinite
    if bounds.n_finite < 3:
        raise InputError(f"{source.name}: too few usable points: {bounds.n_finite} (at least 3 are needed)")
    return source, bounds, use_normals


def _plan_slices(source: PlyVertexSource, bounds: Bounds, settings: Settings, stats: StreamStats,
                 timer: RunTimer, options: _Options, executor: SliceExecutor | None) -> tuple[Settings, SlicePlan, int]:
    """The ball diameters (from the spacing unless given) and the slice plan.

    Returns
    -------
    settings : Settings
        With the diameter chosen.
    plan : SlicePlan
    workers : int
        Processes the memory limit has room for.
    """
    core.check_diameter(settings.diameter, float(np.linalg.norm(np.asarray(bounds.hi) - np.asarray(bounds.lo))))
    if settings.diameter is None:
        with timer.phase("read"):
            measured = estimate_spacing_streaming(source, bounds.n_finite, options.chunk_points)
        settings = settings.with_chosen_diameter(measured.diameter)
        log_chosen_diameter(measured)
    diameters = settings.diameters(settings.diameter)
    stats.diameter = settings.diameter
    stats.diameters = diameters
    # the band must hold every point a seam triangle's ball can touch, plus the
    # neighbourhoods of the normals near the seam
    overlap = OVERLAP_DIAMETERS * diameters[-1]
    limit = options.memory_limit if options.memory_limit is not None else default_memory_limit()
    plan, workers = plan_run(bounds, overlap, options.n_slices, limit, options.workers,
                             getattr(executor, "slice_memory", None) if executor is not None else None,
                             2 * int(getattr(executor, "capacity", 1) or 1))
    stats.slices = plan.n_slices
    if options.n_slices is not None and plan.n_slices < options.n_slices:
        length = float(bounds.hi[plan.axis] - bounds.lo[plan.axis])
        logger.warning(
            "%s: %d slice%s instead of %d: slice cores must be at least %.4g wide (%g overlap bands) "
            "and the cloud is %.4g long along %s", source.name, plan.n_slices, "s" if plan.n_slices > 1 else "",
            options.n_slices, MIN_CORE_OVERLAPS * overlap, MIN_CORE_OVERLAPS, length, "xyz"[plan.axis],
        )
    return settings, plan, workers


def _run_streaming(input_path: str | Path, output_path: str | Path, settings: Settings, stats: StreamStats,
                   timer: RunTimer, options: _Options, executor: SliceExecutor | None) -> None:
    """The body of :func:`mesh_file_streaming` (its executor, if given, entered); fills ``stats``."""
    source, bounds, use_normals = _read_bounds(input_path, settings, stats, timer, options)
    settings, plan, workers = _plan_slices(source, bounds, settings, stats, timer, options, executor)
    if use_normals:
        stats.normals_source = "input"
        stats.orientation = "input" if settings.viewpoint is None else "viewpoint"
    else:
        stats.normals_source = "estimated"
        stats.orientation, height_field = orientation_rule(source, bounds, settings, options.chunk_points, timer)
        if stats.orientation in ("up", "outward"):
            # every slice follows the rule, and the height-field decision, of the whole cloud
            settings = replace(settings, orient=stats.orientation, height_field=height_field)
    stats.height_field = bool(settings.height_field)  # (slices told so mesh it so)
    normals_mode = (
        NormalsMode.FILE if use_normals
        else NormalsMode.SPOOL if plan.n_slices > 1 and settings.viewpoint is None else NormalsMode.ESTIMATE
    )
    # no more processes than slices can run at once: every slice in the normals pass,
    # otherwise the even slices
    concurrent = plan.n_slices if normals_mode == NormalsMode.SPOOL else (plan.n_slices + 1) // 2
    stats.workers = max(1, min(workers, concurrent))
    logger.info(
        "%d slices along %s, overlap %.6g, %d worker process%s", plan.n_slices, "xyz"[plan.axis], plan.overlap,
        stats.workers, "es" if stats.workers > 1 else "",
    )
    # next to the file written (the target of a symbolic link), on the same disk
    folder = Path(options.workspace) if options.workspace is not None else Path(output_target(Path(output_path))).parent
    if options.workspace is not None and not folder.is_dir():
        raise OutputError(f"{options.workspace}: cannot make the slice workspace: no such folder")
    check_free_space(output_path, folder, source, bounds)
    try:
        _mesh_in_workspace(source, bounds, Path(output_path), folder, settings, plan, normals_mode, stats, timer,
                           options, executor)
    except WorkspaceError as e:
        # a slice workspace file that cannot be written: the output cannot be
        raise e.for_output(output_path) from None


def _mesh_in_workspace(source: PlyVertexSource, bounds: Bounds, out_path: Path, folder: Path, settings: Settings,
                       plan: SlicePlan, normals_mode: NormalsMode, stats: StreamStats, timer: RunTimer,
                       options: _Options, executor: SliceExecutor | None) -> None:
    """Bucket the points into a new workspace in ``folder``, mesh the slices, write the output."""
    own = executor is None
    if own:
        executor = ProcessSliceExecutor(stats.workers, source.name)
    else:
        stats.workers = executor.capacity
    with slice_workspace(folder if str(folder) else None) as work, \
            (executor if own else contextlib.nullcontext(executor)) as runner, \
            _aborting(runner):
        prepare = getattr(runner, "prepare", None)
        if prepare is not None:
            prepare(work)
        with timer.phase("read"):
            files = bucket_points(source, plan, work, options.chunk_points)
        workspace = Workspace(work)
        base = SliceTask(0, plan, files[0], workspace, settings, normals_mode, runner.threads,
                         add_normals=not source.has_normals, centre=run_centre(bounds))
        comments = header_comments()
        if source.has_normals:
            stats.triangles = _mesh_into_writer(
                source, bounds, out_path, base, files, runner, stats, timer, options.progress, options.after_slice,
                options.ascii, comments, options.chunk_points,
            )
            return
        # the vertices carry normals only known once the slices are meshed: the
        # faces wait in the workspace, and the vertices are written first at the end
        spool = FaceSpool(work / "faces_out.bin")
        try:
            _mesh_slices(source.name, base, files, runner, spool, np.zeros(0, np.int64), stats, timer,
                         options.progress, options.after_slice)
        finally:
            spool.close()
        if spool.faces_written == 0:
            raise core.no_triangle_error(source.name, stats.diameters)
        with timer.phase("write"):
            stats.triangles = _write_with_normals(
                source, bounds, out_path, workspace, plan.n_slices, spool, options.ascii, comments,
                options.chunk_points,
            )


@contextlib.contextmanager
def _aborting(runner: SliceExecutor) -> Iterator[None]:
    """On an error, stop the executor's tasks (its ``abort()``) before the workspace goes."""
    try:
        yield
    except BaseException:
        abort = getattr(runner, "abort", None)
        if abort is not None:
            with contextlib.suppress(Exception):
                abort()
        raise
