"""Out-of-core meshing: spatial slices with overlap bands, seam stitching, incremental output.

The file is read in passes over fixed-size chunks (bounds, a spacing sample, bucketing
into per-slice temporary files, copying vertices to the output); then the slices are
meshed, each holding only its core and its overlap bands, in one process or in several
worker processes. The result does not depend on how many processes run: every slice is
meshed by a pure function of its slice file and of files written by the slices it
depends on, and the faces are appended to the output strictly in slice order.

Seams (even / odd slices). Every core is at least ``MIN_CORE_OVERLAPS`` overlap widths
wide, so a point lies in at most two neighbouring slices and two slices of the same
parity never share a point.

* Even slices (0, 2, 4, ...) are meshed independently, from no faces, and write the
  faces they own: centroid in their core, and hole patches that lie wholly in it.
* Odd slices start from the faces both even neighbours wrote in their range
  (``initial_faces``), so pivoting continues across both seams from a decided mesh,
  and write the new faces whose centroid lies in their core widened by
  ``BACK_WINDOW`` overlaps on both sides (gaps and holes the even slices left at the
  seam, which they could not close without the points beyond), patches whole.

Every written face was decided together with every written face it can touch, so the
union is edge-manifold and consistently oriented.

Normals. Given normals are used as they are. Estimated normals are computed per slice
in a first pass, every slice at once and independently of the others (PCA and
minimum-spanning-tree propagation within the slice, see :mod:`~hybrid_mesher.normals`);
the driver then turns each connected neighbourhood component ("piece") of each slice as
a whole so that the pieces of all slices agree on the points they share (a maximum
spanning forest over the pieces, whose edges are the seams), and each group of pieces so joined faces up at its top, which is the
rule the in-core run applies to a whole piece. Odd slices take their even neighbours'
normals exactly where those wrote faces (behind the odd core and at the vertices of the
initial faces), so pivoting continues from those faces with the normals they were made
with, and orient the rest of their points again from those rows, along their own
spanning forest (under the ``up`` rule the normals it prescribes keep their sign too):
on scans the propagated orientation differs between two slices in places within a piece
(a wall reached from the ground through another edge), and a sign change where the
neighbour's decided rows end would leave a crack across the wall there.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, NamedTuple, Protocol

import numpy as np

from . import __version__, core, spacing
from .config import Settings
from .errors import ConfigError, HybridMesherError, InputError, OutputError, ReconstructionError
from .files import check_output_path
from .io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource, xyz
from .io.filters import PointFilter
from .io.inputs import open_source
from .io.ply_writer import PlyMeshWriter, output_target
from .slices import (
    SliceFile,
    SlicePlan,
    bucket_points,
    default_memory_limit,
    load_slice,
    plan_slices_from_histogram,
    scan_bounds,
    slice_workspace,
)
from .spacing import (
    NEAREST_REACH,
    PROFILE_QUERY,
    PROFILE_REACH,
    SpacingEstimate,
    log_chosen_diameter,
    profile_from_neighbours,
    profile_rows,
    rough_spacing,
    sample_rows,
    spacing_from_neighbours,
)
from .stats import PeakMemoryMonitor, RunStats, RunTimer, release_freed_memory_promptly

__all__ = [
    "StreamStats",
    "mesh_file_streaming",
    "SliceExecutor",
    "ProcessSliceExecutor",
    "needs_streaming",
    "estimate_spacing_streaming",
    "mesh_slice",
    "BYTES_PER_POINT",
    "BASELINE_BYTES",
    "WORKER_BASELINE_BYTES",
]

logger = logging.getLogger(__name__)

#: peak memory per point held in a slice while it is meshed (points, normals, neighbour
#: search, pivoting state, hole filling), measured on closed surfaces and scans
BYTES_PER_POINT = 850
#: memory the interpreter, numpy, scipy and the compiled kernels take before any data
BASELINE_BYTES = 220 * 2**20
#: resident memory of one worker process before it holds a slice (its own interpreter,
#: numpy, scipy and compiled kernels; shared library pages count in every process's RSS)
WORKER_BASELINE_BYTES = 190 * 2**20
#: width of the overlap band in largest ball diameters: pivoting needs one diameter of context,
#: normal estimation its neighbourhoods, and faces near a seam the mesh a little beyond
OVERLAP_DIAMETERS = 3.0
#: an odd slice also writes new faces this far (in overlaps) beyond both ends of its core:
#: gaps and holes its even neighbours left at the seam, which they could not close
#: without the points ahead
BACK_WINDOW = 0.5
#: smallest core width, in overlaps: a point then lies in at most two slices, and slices
#: of one parity (meshed at the same time) never share a point
MIN_CORE_OVERLAPS = 2.0
#: points whose nearest-neighbour distance gives the spacing (as in the in-core path)
SPACING_SAMPLE = spacing.SPACING_SAMPLE
#: faces remapped and appended to the output at a time
_FACE_CHUNK = 262_144

ProgressCallback = Callable[[str, int, int], None]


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


def estimate_spacing_streaming(
    source: PlyVertexSource,
    n_finite: int,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    sample: int = SPACING_SAMPLE,
) -> SpacingEstimate:
    """Median spacing and initial ball radius of sampled points, as
    :func:`hybrid_mesher.spacing.estimate_spacing_profile` measures them, without holding
    the cloud.

    The same points are sampled (the same pseudo-random choice among the finite rows in
    file order), so for a file without duplicate points both give the same values. A
    first pass reads the sampled points; the median distance among them, scaled by
    ``sqrt(m / n)``, is a rough spacing (at least about half the true one). A second
    pass collects every point within 4 rough spacings of a sampled point, and within
    ``PROFILE_REACH`` rough spacings of a profiled one, and the neighbours of the sampled
    points are found among those at full density.

    Parameters
    ----------
    source : PlyVertexSource
    n_finite : int
        Points with finite coordinates in the file.
    chunk_points : int
        Rows per read.
    sample : int
        Points whose nearest neighbour is measured.

    Returns
    -------
    SpacingEstimate
    """
    from scipy.spatial import cKDTree

    chosen = sample_rows(n_finite, sample)

    def finite_chunks():
        rank = 0  # rows counted among the finite ones, as the in-core path numbers them
        for _, chunk in source.iter_chunks(chunk_points):
            pts = xyz(chunk)
            pts = pts[np.isfinite(pts).all(axis=1)]
            yield rank, pts
            rank += len(pts)

    parts = []
    for rank, pts in finite_chunks():
        lo, hi = np.searchsorted(chosen, [rank, rank + len(pts)])
        parts.append(pts[chosen[lo:hi] - rank])
    centres = np.concatenate(parts)
    try:
        rough = rough_spacing(centres, n_finite)
    except InputError as exc:  # as in core, where duplicates are dropped first
        raise InputError(f"{source.name}: {exc}") from None
    profiled = centres[profile_rows(len(centres))]
    centre_tree = cKDTree(centres)
    profile_tree = cKDTree(profiled)

    def near(rough: float) -> tuple[np.ndarray, np.ndarray]:
        """Points within the reaches of a sampled and of a profiled point."""
        found, found_profile = [], []
        for _, pts in finite_chunks():
            dist, _ = centre_tree.query(pts, k=1, distance_upper_bound=NEAREST_REACH * rough, workers=-1)
            found.append(pts[dist <= NEAREST_REACH * rough])
            dist, _ = profile_tree.query(pts, k=1, distance_upper_bound=PROFILE_REACH * rough, workers=-1)
            found_profile.append(pts[dist <= PROFILE_REACH * rough])
        return np.concatenate(found), np.concatenate(found_profile)

    local, local_profile = near(rough)
    first = core.first_occurrences(local, np.arange(len(local)))
    if len(first) < len(local):
        # repeated points (exact duplicates are meshed once): the nearest distinct point,
        # and the density of distinct points; each centre's copies are all within reach
        copies = cKDTree(local).query_ball_point(centres, r=0.0, return_length=True, workers=-1)
        share = float(np.mean(1.0 / np.maximum(copies, 1)))  # distinct points per finite row
        if share < 0.5:
            # the rough spacing took the copies for density: measure again, farther
            rough = rough / np.sqrt(share)
            local, local_profile = near(rough)
            first = core.first_occurrences(local, np.arange(len(local)))
        local = local[first]
        local_profile = local_profile[core.first_occurrences(local_profile, np.arange(len(local_profile)))]
    reach = NEAREST_REACH * rough
    profile_reach = PROFILE_REACH * rough
    kk = min(8, len(local))
    d, _ = cKDTree(local).query(centres, k=kk, distance_upper_bound=reach, workers=-1)
    # a neighbour beyond the reach counts as far (it is above the median anyway)
    spacing = spacing_from_neighbours(d.reshape(len(centres), -1))
    if not np.isfinite(spacing):
        spacing = rough
    del local, d
    local = local_profile
    q = min(PROFILE_QUERY, len(local))
    dq, iq = cKDTree(local).query(profiled, k=q, distance_upper_bound=profile_reach, workers=-1)
    radius = profile_from_neighbours(profiled, local, iq.reshape(len(profiled), -1), dq.reshape(len(profiled), -1))
    return SpacingEstimate(spacing, radius)


class SliceMesh(NamedTuple):
    """Faces of one slice, as rows of the slice's points (see :func:`mesh_slice`)."""

    #: (m, 3) int64 new faces from ball pivoting (the initial ones are not repeated)
    pivoted: np.ndarray
    #: (p, 3) int64 hole-filling faces
    patches: np.ndarray
    #: (p,) int64 which hole each patch face closes; a hole's patch is written whole or not at all
    patch_label: np.ndarray
    #: (r,) int64 rows of ``pivoted`` that a patch replaces (flaps folded over a hole)
    replaced: np.ndarray
    #: (r,) int64 the patch replacing each of them: written only if that patch is not
    replaced_label: np.ndarray


def mesh_slice(
    points: np.ndarray,
    normals: np.ndarray,
    initial_faces: np.ndarray,
    settings: Settings,
) -> SliceMesh:
    """Mesh one slice: a pure function of its points, normals, decided faces and settings.

    Parameters
    ----------
    points : (n, 3) float64
        The slice's core and overlap points.
    normals : (n, 3) float64
        Oriented normals; used as they are, whatever ``settings.normals`` and
        ``settings.viewpoint`` say (they said how these were made).
    initial_faces : (f, 3) int
        Faces already decided, as rows of ``points``; they are never changed.
    settings : Settings
        With ``diameter`` set (the same for every slice).

    Returns
    -------
    SliceMesh
    """
    from .holes import fill_holes

    given = replace(settings, max_hole=0, normals="auto", viewpoint=None, orient="auto", insert_unreached=False)
    result = core.reconstruct(points, normals, settings=given, initial_faces=initial_faces)
    faces = result.faces.astype(np.int64)
    n_init = len(initial_faces)
    if n_init and not np.array_equal(faces[:n_init], initial_faces):
        raise AssertionError("initial faces were not kept in front of the result")
    empty = np.zeros((0, 3), np.int64)
    none = np.zeros(0, np.int64)
    if settings.max_hole == 0 or len(faces) == 0:
        return SliceMesh(faces[n_init:], empty, none, none, none)
    used = np.zeros(len(points), bool)
    used[faces.ravel()] = True
    along = result.normals
    if result.stats.height_field:  # (as in core: the hole filler agrees with +z)
        along = np.zeros_like(along)
        along[:, 2] = 1.0
    filled = fill_holes(
        points, along, faces, max_hole_edges=settings.max_hole, unreached=~used,
        removable=np.arange(len(faces)) >= n_init,
        max_width=core.hole_width_limit(settings, settings.diameters(settings.diameter)[-1]),
    )
    kept = len(faces) - len(filled.faces_removed)
    patches = np.asarray(filled.faces[kept:], np.int64)
    labels = np.asarray(filled.patch_labels, np.int64)
    if result.stats.height_field and len(patches):
        up = core.faces_up(points, patches)
        patches, labels = patches[up], labels[up]
    return SliceMesh(
        faces[n_init:], patches, labels,
        np.asarray(filled.faces_removed, np.int64) - n_init, np.asarray(filled.removed_patch, np.int64),
    )


def needs_streaming(input_path: str | Path, memory_limit: int | None = None) -> bool:
    """True when meshing the whole file in memory would exceed the memory budget.

    Parameters
    ----------
    input_path : path
        A PLY or LAS/LAZ file (only its header is read).
    memory_limit : int, optional
        Bytes; default :func:`~hybrid_mesher.slices.default_memory_limit`.
    """
    try:
        n = open_source(input_path).n_vertices
    except InputError:
        return False  # the in-core reader reports the problem
    limit = memory_limit if memory_limit is not None else default_memory_limit()
    return BASELINE_BYTES + n * BYTES_PER_POINT > limit


def _remap_output(global_index: np.ndarray, nonfinite: np.ndarray) -> np.ndarray:
    """Output vertex rows of input rows, given the sorted input rows that are not written."""
    return global_index - np.searchsorted(nonfinite, global_index, side="right")


# --------------------------------------------------------------------------- slice tasks
#
# The per-slice work runs in plain functions of a small picklable task; everything large
# (points, normals, faces) goes through files in the slice workspace, so that a task
# runs the same in this process and in a worker process.


@dataclass(frozen=True)
class _SliceTask:
    """What one slice's work needs besides its files (small, picklable)."""

    index: int
    plan: SlicePlan
    file: SliceFile
    work: Path
    settings: Settings
    #: "file" (normals from the input), "spool" (estimated in the first pass, turned by
    #: ``flips``) or "estimate" (here: one slice, or oriented towards the viewpoint)
    normals_mode: str
    #: threads for the neighbour searches and normal kernels (-1: all cores)
    threads: int = -1
    #: (pieces,) float64 sign of each piece of this slice (``normals_mode == "spool"``)
    flips: np.ndarray | None = None
    #: the input has no normals: the core points' normals go to the workspace for the output
    add_normals: bool = False
    #: subtracted from the coordinates (and the viewpoint) for normals and meshing, as the
    #: in-core run centres large ones: a cloud in projected coordinates is meshed as the
    #: same cloud near the origin (slice ranges stay in the file's coordinates)
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _path(work: Path, kind: str, i: int, j: int | None = None) -> Path:
    return work / (f"{kind}_{i:05d}.npy" if j is None else f"{kind}_{i:05d}_to_{j:05d}.npz")


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise OutputError(f"{path}: cannot read slice workspace file: {e}") from None


def _save(path: Path, array: np.ndarray | None = None, **arrays: np.ndarray) -> None:
    """Write a workspace file; a full disk or a removed workspace is an :class:`OutputError`.

    The file is written under a temporary name and renamed into place, so a task that
    dies while writing (and is run again, possibly elsewhere) never leaves half a file
    for the tasks and the driver that read it.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as f:
            if array is not None:
                np.save(f, array, allow_pickle=False)
            else:
                np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(f"{path}: cannot write slice workspace file: {e.strerror or e}") from None


def _ownership_window(plan: SlicePlan, i: int) -> tuple[float, float]:
    """``[lo, hi)`` along the axis in which slice ``i`` writes faces (open at the ends)."""
    lo, hi = plan.core_range(i)
    if i % 2:
        lo -= BACK_WINDOW * plan.overlap
        hi += BACK_WINDOW * plan.overlap
    if i == 0:
        lo = -np.inf
    if i == plan.n_slices - 1:
        hi = np.inf
    return lo, hi


def _normals_task(task: _SliceTask) -> dict[str, Any]:
    """First pass of a slice with estimated normals: normals, pieces, and what the seams compare.

    Every slice orients its own normals, independently of the others (so all slices of
    this pass run at once, however many there are): within each connected piece of its
    neighbourhood graph the orientation is propagated along a spanning tree, as in core.
    The driver then decides one sign per piece from what the pieces of neighbouring
    slices share (:func:`_resolve_orientation`), which joins the pieces of all slices
    as a spanning tree over the whole cloud would.

    Under the ``up`` rule (``task.settings.orient``) the orientation is decided point by
    point where normals are clearly not horizontal; the rest is joined across the seams
    as for ``outward``.

    Writes the slice's normals ``(n, 3) float64`` and piece labels ``(n,) int32`` to the
    workspace. Returns the number of pieces, what each piece votes on its side (the
    highest core points for ``outward``, the sum of the core points' ``n_z`` for ``up``)
    and, for each neighbour, the rows, pieces and normals of the points it shares with it.
    """
    t0 = time.perf_counter()
    i, plan, k = task.index, task.plan, task.settings.normal_neighbors
    from . import normals as normals_module

    data = load_slice(task.file)
    up = task.settings.orient == "up"
    read_s = time.perf_counter() - t0
    rows, pts = data.global_index, data.points
    out: dict[str, Any] = {"index": i, "n_pieces": 0, "read_s": read_s, "bands": {}}
    if len(rows) < 3:
        return out
    # the pieces within which the orientation is consistent come with the estimate
    nrm, pieces = normals_module.estimate_normals(
        _centred(pts, task), k=k, orient=task.settings.orient, workers=task.threads, return_pieces=True,
    )
    labels = np.unique(pieces, return_inverse=True)[1].astype(np.int32)
    del pieces
    _save(_path(task.work, "normals", i), nrm)
    _save(_path(task.work, "pieces", i), labels)
    out["n_pieces"] = int(labels.max()) + 1
    axis_c = pts[:, plan.axis]
    # the m highest core points of each piece vote on which way is out (as in the in-core
    # orientation); only core points, so that every point votes in exactly one slice
    m = min(k, len(rows) - 1) + 1
    c = np.flatnonzero(data.in_core)
    if up:
        # (the in-core rule: each piece faces up on balance)
        out["up"] = np.bincount(labels[c], nrm[c, 2], minlength=out["n_pieces"])
    else:
        o = c[np.lexsort((rows[c], pts[c, 2], labels[c]))]  # by piece, then height, then row
        top = o[_below_top(labels[o]) < m]
        out["top"] = (labels[top], pts[top, 2], rows[top], nrm[top, 2])
    for j in (i - 1, i + 1):
        if 0 <= j < plan.n_slices:
            lo, hi = plan.extended_range(j)
            band = (axis_c >= lo) & (axis_c <= hi)
            out["bands"][j] = (rows[band], labels[band], nrm[band])
    return out


def _below_top(group: np.ndarray) -> np.ndarray:
    """For rows sorted by group (then rank), how many rows of its group follow each one."""
    if len(group) == 0:
        return np.zeros(0, np.int64)
    last = np.r_[np.flatnonzero(group[1:] != group[:-1]), len(group) - 1]
    return np.repeat(last, np.diff(np.r_[-1, last])) - np.arange(len(group))


def _mesh_task(task: _SliceTask) -> dict[str, Any]:
    """Mesh one slice and write the faces it owns (input rows, ``(f, 3) int64``) to the workspace.

    An even slice also writes, for each odd neighbour, the faces it wrote in that
    neighbour's range and its normals of the points they share; an odd slice starts from
    those of both neighbours.
    """
    t0 = time.perf_counter()
    i, plan, settings = task.index, task.plan, task.settings
    odd = i % 2 == 1
    from . import normals as normals_module

    data = load_slice(task.file)
    read_s = time.perf_counter() - t0
    rows, pts = data.global_index, data.points
    n = len(rows)
    summary: dict[str, Any] = {
        "index": i, "points": n, "core": int(data.in_core.sum()), "faces": 0, "holes": 0, "failure": None,
        "read_s": read_s,
    }
    neighbours = [j for j in (i - 1, i + 1) if 0 <= j < plan.n_slices]
    new_faces = np.zeros((0, 3), np.int64)
    nrm = None
    if n >= 3:
        local = _centred(pts, task)
        viewpoint = None
        if settings.viewpoint is not None:
            viewpoint = np.asarray(settings.viewpoint, np.float64) - np.asarray(task.centre, np.float64)
        if task.normals_mode == "file":
            nrm = data.normals.astype(np.float64)
            if viewpoint is not None:  # as in core: given normals face the viewpoint too
                nrm = normals_module.orient_normals_towards(local, nrm, viewpoint)
        elif task.normals_mode == "spool":
            nrm = _load_npy(_path(task.work, "normals", i))
            nrm *= task.flips[_load_npy(_path(task.work, "pieces", i))][:, None]
        else:
            nrm = normals_module.estimate_normals(
                local, k=settings.normal_neighbors, viewpoint=viewpoint, orient=settings.orient, workers=task.threads
            )
        initial = np.zeros((0, 3), np.int64)
        if odd:
            initial = _start_from_neighbours(task, rows, pts, nrm, neighbours)
        try:
            sm = mesh_slice(local, nrm, initial, settings)
        except InputError as e:
            # a degenerate slice (collinear or duplicate points) yields no faces; the run
            # fails only when no slice can be meshed
            summary["failure"] = str(e)
        else:
            new_faces, summary["holes"] = _owned_faces(sm, pts, plan.axis, *_ownership_window(plan, i))
    summary["faces"] = len(new_faces)
    _save(_path(task.work, "faces", i), rows[new_faces])
    if task.add_normals and nrm is not None:
        # the normals this slice meshed its own points with; repeated points have none (0)
        core = data.in_core
        _save(_path(task.work, "vrows", i), rows[core])
        _save(_path(task.work, "vnormals", i), np.nan_to_num(nrm[core], nan=0.0).astype(np.float32))
    if not odd:
        c = pts[:, plan.axis]
        fc = pts[new_faces][:, :, plan.axis]
        for j in neighbours:
            lo, hi = plan.extended_range(j)
            reach = (fc.min(axis=1) >= lo) & (fc.max(axis=1) <= hi) if len(fc) else np.zeros(0, bool)
            shared = (c >= lo) & (c <= hi)
            normals = nrm[shared] if nrm is not None and task.normals_mode != "file" else np.zeros((0, 3))
            _save(
                _path(task.work, "seam", i, j), faces=rows[new_faces[reach]],
                rows=rows[shared] if len(normals) else np.zeros(0, np.int64), normals=normals,
            )
    summary["time_s"] = time.perf_counter() - t0
    return summary


def _centred(pts: np.ndarray, task: _SliceTask) -> np.ndarray:
    """A slice's points less the run's centre (the points themselves when it is 0)."""
    centre = np.asarray(task.centre, np.float64)
    return pts - centre if centre.any() else pts


def _start_from_neighbours(
    task: _SliceTask, rows: np.ndarray, pts: np.ndarray, nrm: np.ndarray, neighbours: list[int]
) -> np.ndarray:
    """Faces the even neighbours wrote in this odd slice's range, as local rows; adjusts ``nrm``.

    Where a neighbour wrote faces (its core, behind this slice's, and the vertices of
    those faces) this slice pivots with exactly the neighbour's normals. With normals
    estimated in the first pass (``spool``), the orientation of the rest of the slice
    then continues from those rows along the slice's own spanning forest
    (:func:`~hybrid_mesher.normals.continue_orientation`), so a sheet keeps the side
    its neighbours meshed it with however far it reaches into this slice; with normals
    oriented towards a viewpoint, the other points a neighbour shares are turned to
    agree with its normals, point by point.
    """
    plan = task.plan
    lo, hi = plan.core_range(task.index)
    seams = []
    for j in neighbours:
        path = _path(task.work, "seam", j, task.index)
        try:
            with np.load(path, allow_pickle=False) as z:
                seams.append((z["faces"], z["rows"], z["normals"]))
        except (OSError, ValueError, KeyError) as e:
            raise OutputError(f"{path}: cannot read slice workspace file: {e}") from None
    faces = np.concatenate([s[0] for s in seams]).astype(np.int64) if seams else np.zeros((0, 3), np.int64)
    if len(faces) and len(rows):
        loc = np.minimum(np.searchsorted(rows, faces), len(rows) - 1)
        initial = loc[(rows[loc] == faces).all(axis=1)]
    else:
        initial = np.zeros((0, 3), np.int64)
    kept = None
    if task.normals_mode != "file":
        vertex = np.zeros(len(rows), bool)
        vertex[initial.ravel()] = True
        # normals oriented over this slice's neighbour graph (not towards a viewpoint)
        kept = np.zeros(len(rows), bool) if task.normals_mode == "spool" else None
        for _, srows, snormals in seams:
            pos = np.minimum(np.searchsorted(rows, srows), max(len(rows) - 1, 0))
            ok = rows[pos] == srows
            p = pos[ok]
            c = pts[p, plan.axis]
            # where the neighbour wrote faces: its normals exactly; elsewhere this slice's own
            # (its neighbourhoods are whole there), continued from those or turned to agree
            # with the neighbour's, so that the orientation does not change sign at the seam
            take = (c < lo) | (c >= hi) | vertex[p]
            nrm[p[take]] = snormals[ok][take]
            if kept is not None:
                kept[p[take]] = True
                continue
            turn = ~take & (np.einsum("ij,ij->i", nrm[p], snormals[ok]) < 0)
            nrm[p[turn]] *= -1.0
    if kept is not None and kept.any():
        # the rest continues the neighbours' orientation along this slice's own spanning
        # forest, from the rows they decided (and, under the up rule, the rows it prescribes):
        # a sheet crossing the seam keeps one side however far it reaches into the slice,
        # as a spanning tree over the whole cloud would orient it
        from . import normals as normals_module

        nrm[:] = normals_module.continue_orientation(
            _centred(pts, task), nrm, kept, task.settings.normal_neighbors, rule=task.settings.orient,
            workers=task.threads,
        )
    return initial


def _owned_faces(sm: SliceMesh, pts: np.ndarray, axis: int, lo: float, hi: float) -> tuple[np.ndarray, int]:
    """The faces a slice writes: centroid in ``[lo, hi)``, hole patches wholly inside.

    Returns
    -------
    faces : (f, 3) int64
        Local rows.
    holes : int
        Holes whose patch is written.
    """
    pivoted, patches, patch_label, replaced, replaced_label = sm
    c = pts[pivoted].mean(axis=1)[:, axis] if len(pivoted) else np.zeros(0)
    keep = (c >= lo) & (c < hi)
    if not len(patches):
        return pivoted[keep], 0
    vc = pts[patches][:, :, axis]
    inside = ((vc >= lo) & (vc < hi)).all(axis=1)
    whole = np.bincount(patch_label, weights=~inside, minlength=patch_label.max() + 1) == 0
    holes = int(len(np.unique(patch_label[whole[patch_label]])))
    # a flap a written patch replaces is not written
    keep[replaced[whole[replaced_label]]] = False
    return np.concatenate([pivoted[keep], patches[whole[patch_label]]]), holes


# --------------------------------------------------------------------------- orientation


def _seam_votes(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agreement of two neighbouring slices' pieces on the points they share.

    Parameters
    ----------
    a, b : (rows (s,) int64, pieces (s,) int32, normals (s, 3) float64)
        The shared band as each slice sees it.

    Returns
    -------
    piece_a, piece_b : (e,) int64
        Pairs of pieces sharing points.
    vote : (e,) float64
        Shared points where their normals agree minus those where they disagree.
    """
    _, ia, ib = np.intersect1d(a[0], b[0], assume_unique=True, return_indices=True)
    if len(ia) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    agree = np.sign(np.einsum("ij,ij->i", a[2][ia], b[2][ib]))
    pa, pb = a[1][ia].astype(np.int64), b[1][ib].astype(np.int64)
    key = pa * (int(pb.max()) + 1) + pb
    uniq, inverse = np.unique(key, return_inverse=True)
    vote = np.bincount(inverse, weights=agree, minlength=len(uniq))
    return uniq // (int(pb.max()) + 1), uniq % (int(pb.max()) + 1), vote


def _resolve_orientation(
    n_pieces: list[int], votes: dict[int, tuple], tops: dict[int, tuple], m: int,
    ups: dict[int, np.ndarray] | None = None,
) -> list[np.ndarray]:
    """Signs turning every piece of every slice into one orientation that faces out (or up).

    Pieces of neighbouring slices that share points are joined along a maximum spanning
    forest of their agreement (strongest seams first), which fixes their relative signs;
    each joined group is then turned so that the normals of its ``m`` highest points
    face up on balance, as the in-core orientation turns a whole piece; or, under the
    ``up`` rule (``ups`` given), so that the sum of its normals' ``n_z`` is not negative.

    Parameters
    ----------
    n_pieces : list of int
        Pieces per slice.
    votes : dict
        ``i -> (pieces of slice i, pieces of slice i + 1, vote)`` from :func:`_seam_votes`.
    tops : dict
        ``i -> (pieces, z, rows, nz)`` of the highest core points of slice ``i``'s pieces.
    m : int
        Points that vote per group.
    ups : dict, optional
        ``i -> (pieces,) float64``: the sum of ``n_z`` over the core points of each piece
        of slice ``i`` (the ``up`` rule; ``tops`` is then not used).

    Returns
    -------
    list of (pieces,) float64
        ``+1`` or ``-1`` per piece of each slice.
    """
    offset = np.r_[0, np.cumsum(n_pieces)].astype(np.int64)
    n_nodes = int(offset[-1])
    us, vs, ws = [], [], []
    for i, (pa, pb, vote) in sorted(votes.items()):
        us.append(offset[i] + pa)
        vs.append(offset[i + 1] + pb)
        ws.append(vote)
    u = np.concatenate(us) if us else np.zeros(0, np.int64)
    v = np.concatenate(vs) if vs else np.zeros(0, np.int64)
    w = np.concatenate(ws) if ws else np.zeros(0)
    # Kruskal over piece pairs (a few per seam), strongest agreement or disagreement first,
    # with a union-find that carries each piece's sign relative to its root
    parent = list(range(n_nodes))
    parity = [1] * n_nodes
    size = [1] * n_nodes

    def find(x: int) -> tuple[int, int]:
        path = []
        while parent[x] != x:
            path.append(x)
            x = parent[x]
        p = 1
        for y in reversed(path):  # compress: every node on the path now hangs from the root
            p *= parity[y]
            parent[y], parity[y] = x, p
        return x, (parity[path[0]] if path else 1)

    for e in np.lexsort((v, u, -np.abs(w))):
        (ru, pu), (rv, pv) = find(int(u[e])), find(int(v[e]))
        if ru != rv:
            if size[ru] < size[rv]:
                ru, rv, pu, pv = rv, ru, pv, pu
            parent[rv] = ru
            parity[rv] = (1 if w[e] >= 0 else -1) * pu * pv
            size[ru] += size[rv]
    root = np.empty(n_nodes, np.int64)
    sign = np.empty(n_nodes, np.float64)
    for x in range(n_nodes):
        root[x], sign[x] = find(x)
    if ups is not None:
        nz = np.zeros(n_nodes)
        for i, up in ups.items():
            nz[offset[i]:offset[i] + len(up)] = up
        up_sum = np.bincount(root, weights=nz * sign, minlength=n_nodes)
        flips = sign * np.where(up_sum[root] < 0, -1.0, 1.0)
        return [flips[offset[i]:offset[i + 1]] for i in range(len(n_pieces))]
    # the group's m highest points (each point votes once: in the slice that owns it)
    node = np.concatenate([offset[i] + tops[i][0] for i in sorted(tops)]) if tops else np.zeros(0, np.int64)
    z = np.concatenate([tops[i][1] for i in sorted(tops)]) if tops else np.zeros(0)
    row = np.concatenate([tops[i][2] for i in sorted(tops)]) if tops else np.zeros(0, np.int64)
    nz = np.concatenate([tops[i][3] for i in sorted(tops)]) if tops else np.zeros(0)
    group = root[node]
    o = np.lexsort((row, z, group))
    voters = o[_below_top(group[o]) < m]
    up = np.bincount(group[voters], weights=(nz * sign[node])[voters], minlength=n_nodes)
    flips = sign * np.where(up[root] < 0, -1.0, 1.0)
    return [flips[offset[i]:offset[i + 1]] for i in range(len(n_pieces))]


# --------------------------------------------------------------------------- processes


#: seconds between a worker's checks that its parent is alive
_PARENT_POLL_S = 0.5


def _exit_with_parent(parent: int) -> None:
    """Watchdog thread of a worker: end the process as soon as its parent is gone."""
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)  # nobody is left to take the result; the work files are the parent's


def _init_worker(parent: int) -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the workers), and a
    parent killed outright (SIGKILL), which stops nothing, takes the workers with it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    release_freed_memory_promptly()
    if os.getppid() != parent:  # gone already
        os._exit(1)
    threading.Thread(target=_exit_with_parent, args=(parent,), name="hybrid-mesher-parent-watch", daemon=True).start()


#: name of the thread on which a Dask worker loads its kernels (see :mod:`~hybrid_mesher.distributed`)
_WARM_UP_THREAD = "hybrid-mesher-warm-up"


def _warm_up() -> None:
    """Load the compiled kernels of a worker (meshes a few points on a sphere)."""
    k = np.arange(64) + 0.5
    z = 1.0 - k / 32.0
    r = np.sqrt(1.0 - z * z)
    phi = k * 2.399963  # golden angle: evenly spread directions
    points = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    logging.getLogger(__name__.rpartition(".")[0]).setLevel(logging.ERROR)  # each task sets its own
    with warnings.catch_warnings(), contextlib.suppress(HybridMesherError):
        warnings.simplefilter("ignore")
        from . import normals as normals_module

        normals = normals_module.estimate_normals(points, k=8, workers=1, return_pieces=True)[0]
        mesh_slice(points, normals, np.zeros((0, 3), np.int64), Settings(diameter=0.6))


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    # a worker process started meanwhile inherits the ignored disposition through exec, so
    # a Ctrl-C during its start-up cannot kill it with a traceback
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _ListHandler(logging.Handler):
    def __init__(self, level: int) -> None:
        super().__init__(level)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.threadName == _WARM_UP_THREAD:
            return  # a worker loading its kernels meanwhile: not the task's to report
        record.msg, record.args = record.getMessage(), None  # plain text: picklable
        record.exc_info = record.exc_text = None
        self.records.append(record)


def _in_worker(fn: Callable[[_SliceTask], dict], task: _SliceTask, level: int) -> tuple[dict, list]:
    """Run a slice task in a worker process, returning its log records for the parent to emit."""
    pkg = logging.getLogger(__name__.rpartition(".")[0])
    handler = _ListHandler(level)
    pkg.addHandler(handler)
    pkg.setLevel(level)
    pkg.propagate = False

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        logger.debug("%s: %s (%s:%d)", category.__name__, message, os.path.basename(filename), lineno)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return fn(task), handler.records
    finally:
        pkg.removeHandler(handler)


class SliceExecutor(Protocol):
    """Where the slice tasks of a streamed run execute.

    The driver (:func:`mesh_file_streaming`) keeps at most ``capacity`` tasks in flight,
    submits each when its inputs are ready, and appends the results in slice order
    whatever order they finish in, so any executor gives the same output bytes. A task
    is a picklable function of one :class:`_SliceTask` whose inputs and outputs are files
    in the run's workspace: an executor whose workers see that folder can run it anywhere.
    Used as a context manager around the run.

    Attributes
    ----------
    capacity : int
        Tasks run at the same time.
    threads : int
        Threads each task may use (-1: all of the machine's).
    """

    capacity: int
    threads: int

    def __enter__(self) -> SliceExecutor: ...

    def __exit__(self, exc_type, exc, tb) -> None: ...

    # Optional: ``slice_memory`` (bytes one task may use: the slices are sized from it
    # instead of the memory limit), ``prepare(workspace)`` (called once the workspace
    # exists, before any task: check that the workers can use it) and ``abort()`` (the
    # run failed: stop the tasks in flight before the workspace is removed).

    def submit(self, fn: Callable[[_SliceTask], dict], task: _SliceTask) -> Future:
        """Start ``fn(task)``; the future's result is ``(fn(task), log records)``, the
        records (:class:`logging.LogRecord`) to be emitted here."""
        ...


class ProcessSliceExecutor:
    """Runs slice tasks here (``workers == 1``) or in a pool of worker processes.

    Worker processes are started with ``spawn``: a fork would copy this process's
    threads' state (the memory monitor, thread pools, locks held by them) and is unsafe
    with compiled kernels' runtimes. On an error or interrupt the workers are terminated,
    not waited for; on exit they are always gone.
    """

    def __init__(self, workers: int, name: str = "") -> None:
        self.workers = workers
        self.name = name
        self.threads = -1 if workers == 1 else max(1, (os.cpu_count() or 1) // workers)
        self._pool: ProcessPoolExecutor | None = None
        self._level = logging.getLogger(__name__).getEffectiveLevel()

    def __enter__(self) -> ProcessSliceExecutor:
        if self.workers > 1:
            with _sigint_ignored():
                self._pool = ProcessPoolExecutor(
                    self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                    initargs=(os.getpid(),),
                )
                # start every worker now: they load their libraries while this process buckets
                for _ in range(self.workers):
                    self._pool.submit(_warm_up)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def abort(self) -> None:
        """Stop the running tasks (the run failed) instead of waiting for them."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # stop the running tasks instead of waiting for them: Python 3.14 has
        # terminate_workers(); before, only the executor's own table of processes
        if hasattr(pool, "terminate_workers"):
            with contextlib.suppress(Exception):
                pool.terminate_workers()
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            with contextlib.suppress(Exception):
                p.terminate()
        for p in processes:
            with contextlib.suppress(Exception):
                p.join(10)
        with contextlib.suppress(Exception):
            pool.shutdown(wait=True)

    @property
    def capacity(self) -> int:
        return self.workers

    def submit(self, fn: Callable[[_SliceTask], dict], task: _SliceTask) -> Future:
        if self._pool is None:
            future: Future = Future()
            future.set_result((fn(task), []))  # errors and interrupts propagate here
            return future
        try:
            return self._pool.submit(_in_worker, fn, task, self._level)
        except BrokenProcessPool:
            raise _worker_died(self.name) from None


def _worker_died(name: str) -> ReconstructionError:
    return ReconstructionError(f"{name}: a worker process meshing a slice died (killed, or out of memory)")


def _result(future: Future, name: str) -> dict:
    try:
        result, records = future.result()
    except BrokenProcessPool:
        raise _worker_died(name) from None
    for record in records:
        logging.getLogger(record.name).handle(record)
    return result


# --------------------------------------------------------------------------- the run


def _plan(bounds, overlap: float, n_slices: int | None, limit: int, workers: int,
          slice_memory: int | None = None, min_slices: int = 1) -> tuple[SlicePlan, int]:
    """The slice plan and the number of processes to mesh it with.

    With a slice count given it is the plan (with cores at least ``MIN_CORE_OVERLAPS``
    overlaps wide). With ``slice_memory`` (an executor's workers: bytes one task may
    use) each slice fits in it besides a worker's baseline, and there are at least
    ``min_slices`` when the cloud is long enough. Otherwise the memory limit is shared
    by all processes: each worker's baseline, and ``workers`` slices at the same time;
    when that leaves too little room, fewer workers are used.
    """
    common = {"bytes_per_point": BYTES_PER_POINT, "overlap": overlap, "min_core": MIN_CORE_OVERLAPS * overlap}
    if n_slices is not None:
        return plan_slices_from_histogram(bounds, n_slices=n_slices, **common), workers
    if slice_memory is not None:
        room = slice_memory - WORKER_BASELINE_BYTES
        if room <= 0:
            raise ConfigError(
                f"the workers' memory limit leaves {slice_memory / 2**20:.0f} MiB per task, less than a worker's "
                f"own {WORKER_BASELINE_BYTES // 2**20} MiB"
            )
        try:
            plan = plan_slices_from_histogram(bounds, memory_limit_bytes=room, **common)
        except ConfigError as e:
            raise ConfigError(str(e).replace(
                f"--memory-limit of {room} bytes",
                f"the workers' memory limit ({room} bytes per task after a worker's own "
                f"{WORKER_BASELINE_BYTES // 2**20} MiB)", 1,
            )) from None
        if plan.n_slices < min_slices:
            # a worker's memory may hold the whole cloud: smaller slices, so that every
            # worker has one in each round (the even slices, then the odd ones)
            plan = max(plan, plan_slices_from_histogram(bounds, n_slices=min_slices, **common),
                       key=lambda p: p.n_slices)
        return plan, workers
    if limit <= BASELINE_BYTES:
        raise ConfigError(
            f"--memory-limit of {limit} bytes is too small: the program itself needs about "
            f"{BASELINE_BYTES // 2**20} MiB"
        )
    error: str | None = None
    for w in range(workers, 0, -1):
        room = limit - BASELINE_BYTES - (w * WORKER_BASELINE_BYTES if w > 1 else 0)
        if room <= 0:
            continue
        share = max(1, room // w)
        try:
            plan = plan_slices_from_histogram(bounds, memory_limit_bytes=share, **common)
        except ConfigError as e:
            # the planner speaks of the room it was given: name the limit the user gave,
            # and that room (the last try, one process, had the most)
            error = str(e).replace(
                f"--memory-limit of {share} bytes",
                f"--memory-limit of {limit} bytes ({share} left for a slice after the program's own "
                f"{BASELINE_BYTES // 2**20} MiB)", 1,
            )
            continue
        if w < workers:
            logger.info("%d worker processes: the memory limit has no room for %d", w, workers)
        return plan, w
    assert error is not None
    raise ConfigError(error)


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
        :func:`~hybrid_mesher.slices.default_memory_limit`.
    workers : int
        Processes meshing slices at the same time; 1 meshes them in this process. The
        output is the same for every value once the slicing is fixed (``n_slices``);
        when the memory limit decides it, more workers share it and may need more
        slices. A caller's script that runs this with ``workers > 1`` must guard its
        top level with ``if __name__ == "__main__":`` (worker processes import it).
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
        Where the slice tasks run (default: a :class:`ProcessSliceExecutor` of ``workers``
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
        raise ConfigError(f"--workers must be a positive integer, got {workers!r}")
    timer = RunTimer()
    stats = StreamStats()
    in_path, out_path = Path(input_path), Path(output_path)
    try:
        if out_path.resolve() == in_path.resolve():
            raise OutputError(f"{output_path}: output path is the input file")
    except OSError:
        pass
    # before any work, and before the slice workspace is made next to the output
    check_output_path(input_path, output_path)
    with contextlib.ExitStack() as stack:
        if executor is not None:
            # before the passes over the file: a cluster that cannot be reached is said at once
            executor = stack.enter_context(executor)
        monitor = stack.enter_context(PeakMemoryMonitor())
        settings = _run_streaming(
            in_path, out_path, output_path, input_path, settings, stats, timer, n_slices=n_slices,
            memory_limit=memory_limit, workers=workers, ascii=ascii, chunk_points=chunk_points, progress=progress,
            after_slice=after_slice, point_filter=point_filter, executor=executor, workspace=workspace,
        )
    stats.points += stats.points_filtered  # (the rows above were numbered after filtering)
    stats.record(timer, monitor)
    logger.info(
        "%s: %d points, %d triangles, %d slices, peak %.0f MB", output_path, stats.points, stats.triangles,
        stats.slices, stats.peak_memory_mb,
    )
    return stats


def _run_streaming(in_path: Path, out_path: Path, output_path, input_path, settings: Settings, stats: StreamStats,
                   timer: RunTimer, *, n_slices, memory_limit, workers, ascii, chunk_points, progress, after_slice,
                   point_filter, executor: SliceExecutor | None, workspace) -> Settings:
    """The body of :func:`mesh_file_streaming` (its executor, if given, entered); fills ``stats``."""
    with timer.phase("read"):
        source = open_source(input_path, point_filter)
        for name in getattr(source, "list_properties", ()):  # (as read_cloud says it in core)
            logger.warning("%s: vertex list property '%s' is not carried over to the output", source.name, name)
        bounds = scan_bounds(source, chunk_points)
    if settings.normals == "input" and not source.has_normals:
        raise InputError(f"{source.name}: --normals input was given but the input has no normals (nx, ny, nz)")
    use_normals = source.has_normals and settings.normals != "estimate"
    if use_normals and bounds.bad_normals:
        problem = f"{bounds.bad_normals} input normals are zero or not finite"
        if settings.normals == "input":
            raise InputError(f"{source.name}: --normals input was given but {problem}")
        logger.warning("%s: %s; estimating all normals", source.name, problem)
        use_normals = False  # as in core: all of them estimated
    stats.points = bounds.n_points
    stats.points_filtered = getattr(source, "n_filtered", 0)
    stats.points_dropped = bounds.n_nonfinite
    if bounds.n_finite < 3:
        raise InputError(f"{source.name}: too few usable points: {bounds.n_finite} (at least 3 are needed)")
    core.check_diameter(settings.diameter, float(np.linalg.norm(np.asarray(bounds.hi) - np.asarray(bounds.lo))))
    if settings.diameter is None:
        with timer.phase("read"):
            measured = estimate_spacing_streaming(source, bounds.n_finite, chunk_points)
        settings = settings.with_chosen_diameter(measured.diameter)
        log_chosen_diameter(measured)
    diameters = settings.diameters(settings.diameter)
    stats.diameter = settings.diameter
    stats.diameters = diameters
    # the band must hold every point a seam triangle's ball can touch, plus the
    # neighbourhoods of the normals near the seam
    overlap = OVERLAP_DIAMETERS * diameters[-1]
    limit = memory_limit if memory_limit is not None else default_memory_limit()
    plan, workers = _plan(bounds, overlap, n_slices, limit, int(workers),
                          getattr(executor, "slice_memory", None) if executor is not None else None,
                          2 * int(getattr(executor, "capacity", 1) or 1))
    stats.slices = plan.n_slices
    if n_slices is not None and plan.n_slices < n_slices:
        length = float(bounds.hi[plan.axis] - bounds.lo[plan.axis])
        logger.warning(
            "%s: %d slice%s instead of %d: slice cores must be at least %.4g wide (%g overlap bands) "
            "and the cloud is %.4g long along %s", source.name, plan.n_slices, "s" if plan.n_slices > 1 else "",
            n_slices, MIN_CORE_OVERLAPS * overlap, MIN_CORE_OVERLAPS, length, "xyz"[plan.axis],
        )
    if use_normals:
        stats.normals_source = "input"
        stats.orientation = "input" if settings.viewpoint is None else "viewpoint"
    else:
        stats.normals_source = "estimated"
        stats.orientation, height_field = _orientation_rule(source, bounds, settings, chunk_points, timer)
        if stats.orientation in ("up", "outward"):
            # every slice follows the rule, and the height-field decision, of the whole cloud
            settings = replace(settings, orient=stats.orientation, height_field=height_field)
    stats.height_field = bool(settings.height_field)  # (slices told so mesh it so)
    normals_mode = (
        "file" if use_normals
        else "spool" if plan.n_slices > 1 and settings.viewpoint is None else "estimate"
    )
    # no more processes than slices can run at once: every slice in the normals pass,
    # otherwise the even slices
    concurrent = plan.n_slices if normals_mode == "spool" else (plan.n_slices + 1) // 2
    stats.workers = max(1, min(workers, concurrent))
    logger.info(
        "%d slices along %s, overlap %.6g, %d worker process%s", plan.n_slices, "xyz"[plan.axis], overlap,
        stats.workers, "es" if stats.workers > 1 else "",
    )
    # next to the file written (the target of a symbolic link), on the same disk
    target = Path(output_target(out_path))
    folder = Path(workspace) if workspace is not None else target.parent
    if workspace is not None and not folder.is_dir():
        raise OutputError(f"{workspace}: cannot make the slice workspace: no such folder")
    _check_free_space(output_path, folder, source, bounds)
    try:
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
                files = bucket_points(source, plan, work, chunk_points)
            base = _SliceTask(0, plan, files[0], work, settings, normals_mode, runner.threads,
                              add_normals=not source.has_normals, centre=_run_centre(bounds))
            comments = [f"generated by hybrid_mesher {__version__}"]
            if source.has_normals:
                stats.triangles = _mesh_into_writer(
                    source, bounds, out_path, base, files, runner, stats, timer, progress, after_slice, ascii,
                    comments, chunk_points,
                )
            else:
                # the vertices carry normals only known once the slices are meshed: the
                # faces wait in the workspace, and the vertices are written first at the end
                spool = _FaceSpool(work / "faces_out.bin")
                try:
                    _mesh_slices(source.name, base, files, runner, spool, np.zeros(0, np.int64), stats, timer,
                                 progress, after_slice)
                finally:
                    spool.close()
                if spool.faces_written == 0:
                    raise ReconstructionError(f"{source.name}: {core.no_triangle_message(stats.diameters)}")
                with timer.phase("write"):
                    stats.triangles = _write_with_normals(
                        source, bounds, out_path, work, plan.n_slices, spool, ascii, comments, chunk_points
                    )
    except OutputError as e:
        # a slice workspace file that cannot be written: the output cannot be
        raise _workspace_error(e, output_path) from None
    return settings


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


def _run_centre(bounds) -> tuple[float, float, float]:
    """The rounded middle of the bounding box for coordinates beyond 1e3 (as the in-core
    run centres them), else 0."""
    lo, hi = np.asarray(bounds.lo, np.float64), np.asarray(bounds.hi, np.float64)
    if max(np.abs(lo).max(), np.abs(hi).max()) <= 1e3:
        return (0.0, 0.0, 0.0)
    return tuple(float(c) for c in np.round(0.5 * (lo + hi), 0))


def _orientation_rule(
    source: PlyVertexSource, bounds, settings: Settings, chunk_points: int, timer: RunTimer
) -> tuple[str, bool | None]:
    """The rule estimated normals follow in every slice: ``settings.orient`` or the viewpoint,
    or for ``auto`` the rule the in-core run chooses, decided once for the whole cloud on
    the same rows (``sample_rows(n_finite, AUTO_SAMPLE)`` of the finite points, in file order);
    under the ``up`` rule, whether the cloud is meshed as a height field, decided alike.

    Returns
    -------
    rule : str
        ``"up"``, ``"outward"`` or ``"viewpoint"``.
    height_field : bool or None
        ``settings.height_field`` when given or when the rule is not ``up``, else
        :func:`~hybrid_mesher.normals.is_height_field` of the sample.
    """
    from . import normals as normals_module

    rule = normals_module.check_orient(settings.orient, settings.viewpoint)
    if rule not in ("auto", "up") or (rule == "up" and settings.height_field is not None):
        return rule, settings.height_field
    chosen = sample_rows(bounds.n_finite, normals_module.AUTO_SAMPLE)
    parts = []
    rank = 0  # rows counted among the finite ones, as the in-core path numbers them
    with timer.phase("read"):
        for _, chunk in source.iter_chunks(chunk_points):
            pts = xyz(chunk)
            pts = pts[np.isfinite(pts).all(axis=1)]
            lo, hi = np.searchsorted(chosen, [rank, rank + len(pts)])
            parts.append(pts[chosen[lo:hi] - rank])
            rank += len(pts)
    sample = np.concatenate(parts) - np.asarray(_run_centre(bounds), np.float64)  # as the slices are meshed
    # repeated points are meshed once, as in core (copies would make neighbourhoods of one point)
    sample = sample[core.first_occurrences(sample, np.arange(len(sample)))]
    if rule == "auto":
        rule, balance = normals_module.choose_orientation(sample, settings.normal_neighbors)
        logger.info("%s: normals face %s (surface balance %.2f)", source.name, rule, balance)
    height_field = settings.height_field
    if rule == "up" and height_field is None:
        height_field = normals_module.is_height_field(sample, settings.normal_neighbors)
    return rule, height_field


#: bytes of workspace and output per finite point besides the vertex row and slice record
#: (faces twice: the slices' and the output's)
_FREE_SPACE_PER_POINT = 2 * 2 * 3 * 8


def _check_free_space(output_path, folder: Path, source: PlyVertexSource, bounds) -> None:
    """Refuse, before any work, a run whose slice workspace and output cannot fit on the
    output's disk (where its free space can be known).

    Raises
    ------
    OutputError
    """
    import shutil

    from .slices import record_dtype

    try:
        free = shutil.disk_usage(folder if str(folder) else ".").free
    except OSError:
        return
    per_point = record_dtype(source.has_normals).itemsize + source.vertex_dtype.itemsize + 12 + _FREE_SPACE_PER_POINT
    need = bounds.n_finite * per_point
    if free < need:
        raise OutputError(
            f"{output_path}: cannot write: not enough free space next to it ({free / 2**20:.1f} MiB free, "
            f"about {need / 2**20:.1f} MiB needed for the slice workspace and the mesh)"
        )


def _workspace_error(e: OutputError, output_path) -> OutputError:
    """A slice workspace file that cannot be written means the output cannot be: say so
    of the output (the workspace is an implementation detail); other errors as they are."""
    message = str(e)
    if ": cannot write slice" not in message:
        return e
    problem = message.rsplit(": ", 1)[-1].strip()
    problem = problem[:1].lower() + problem[1:]
    return OutputError(f"{output_path}: cannot write: {problem}")


def _mesh_into_writer(source: PlyVertexSource, bounds, out_path: Path, base: _SliceTask, files, runner, stats,
                      timer: RunTimer, progress, after_slice, ascii: bool, comments: list[str],
                      chunk_points: int) -> int:
    """Write the input's vertices, then mesh the slices appending their faces. Returns the faces written."""
    writer = PlyMeshWriter(out_path, source.vertex_dtype, bounds.n_finite, ascii=ascii, comments=comments)
    with writer:
        # the vertex copy also collects the rows that are not written, for face remapping
        skipped = []
        with timer.phase("write"):
            for start, chunk in source.iter_chunks(chunk_points):
                if bounds.n_nonfinite:
                    ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
                    skipped.append(start + np.flatnonzero(~ok))
                    chunk = chunk[ok]
                writer.write_vertices(chunk)
        nonfinite = np.concatenate(skipped).astype(np.int64) if skipped else np.zeros(0, np.int64)
        _mesh_slices(source.name, base, files, runner, writer, nonfinite, stats, timer, progress, after_slice)
        if writer.faces_written == 0:  # (inside: the output is discarded)
            raise ReconstructionError(f"{source.name}: {core.no_triangle_message(stats.diameters)}")
    return writer.faces_written


class _FaceSpool:
    """Faces (input rows, int64) kept in a workspace file until the vertices in front of
    them can be written; takes the writer's place for :func:`_append`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.faces_written = 0
        try:
            self._file = open(path, "wb")
        except OSError as e:
            raise OutputError(f"{path}: cannot write slice workspace file: {e.strerror or e}") from None

    def write_faces(self, faces: np.ndarray) -> None:
        try:
            self._file.write(np.ascontiguousarray(faces, dtype="<i8").view(np.uint8))
        except OSError as e:
            raise OutputError(f"{self.path}: cannot write slice workspace file: {e.strerror or e}") from None
        self.faces_written += len(faces)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._file.close()

    def chunks(self) -> Iterator[np.ndarray]:
        """The faces back, ``(k, 3) int64`` at a time."""
        row = 3 * 8
        try:
            with open(self.path, "rb") as f:
                while True:
                    data = f.read(_FACE_CHUNK * row)
                    if not data:
                        return
                    if len(data) % row:
                        raise OSError("short read")
                    yield np.frombuffer(data, dtype="<i8").reshape(-1, 3)
        except OSError as e:
            raise OutputError(f"{self.path}: cannot read slice workspace file: {e.strerror or e}") from None


def _write_with_normals(source: PlyVertexSource, bounds, out_path: Path, work: Path, n_slices: int,
                        spool: _FaceSpool, ascii: bool, comments: list[str], chunk_points: int) -> int:
    """Write the input's finite vertices with float32 ``nx, ny, nz`` added (those each
    slice meshed its core points with, as in core), then the spooled faces. Returns the
    faces written."""
    from .files import _output_vertices

    rows, normals = [], []
    for i in range(n_slices):
        if _path(work, "vrows", i).exists():
            rows.append(np.load(_path(work, "vrows", i), mmap_mode="r", allow_pickle=False))
            normals.append(np.load(_path(work, "vnormals", i), mmap_mode="r", allow_pickle=False))
    empty = _output_vertices(np.zeros(0, source.vertex_dtype), np.zeros((0, 3), np.float32))[0]
    with PlyMeshWriter(out_path, empty.dtype, bounds.n_finite, ascii=ascii, comments=comments) as writer:
        skipped = []
        for start, chunk in source.iter_chunks(chunk_points):
            end = start + len(chunk)
            nrm = np.zeros((len(chunk), 3), np.float32)
            for r, v in zip(rows, normals):
                lo, hi = np.searchsorted(r, [start, end])
                if hi > lo:
                    nrm[np.asarray(r[lo:hi]) - start] = v[lo:hi]
            if bounds.n_nonfinite:
                ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
                skipped.append(start + np.flatnonzero(~ok))
                chunk, nrm = chunk[ok], nrm[ok]
            writer.write_vertices(_output_vertices(chunk, nrm)[0])
        del rows, normals
        nonfinite = np.concatenate(skipped).astype(np.int64) if skipped else np.zeros(0, np.int64)
        for faces in spool.chunks():
            writer.write_faces(_remap_output(faces, nonfinite))
    return writer.faces_written


def _mesh_slices(
    name: str,
    base: _SliceTask,
    files: list[SliceFile],
    runner: SliceExecutor,
    writer: PlyMeshWriter,
    nonfinite: np.ndarray,
    stats: StreamStats,
    timer: RunTimer,
    progress: ProgressCallback | None,
    after_slice: Callable[[int], None] | None,
) -> None:
    """Run the slice tasks as their inputs become ready; append the faces in slice order.

    The order in which tasks finish never reaches the output: each task's result is a
    function of its inputs only, and slice ``i``'s faces are appended once slices
    ``0 .. i`` are all done.
    """
    plan, work = base.plan, base.work
    s = plan.n_slices

    def task(i: int, **kw: Any) -> _SliceTask:
        return replace(base, index=i, file=files[i], **kw)

    stats.slice_points = [f.n_points for f in files]
    used = np.zeros(stats.points, bool)
    failures: dict[int, str] = {}
    in_flight: dict[Future, tuple[str, int]] = {}
    # first pass (estimated normals on several slices): normals per slice, then one orientation
    normals_todo = list(range(s)) if base.normals_mode == "spool" else []
    normals_done = 0
    n_pieces: list[int] = [0] * s
    bands: dict[int, dict] = {}
    votes: dict[int, tuple] = {}
    tops: dict[int, tuple] = {}
    ups: dict[int, np.ndarray] = {}
    flips: list[np.ndarray] | None = None if normals_todo else []
    mesh_todo = list(range(s))
    meshed: dict[int, dict] = {}
    next_out = 0

    def ready(i: int) -> bool:
        if flips is None:
            return False
        return i % 2 == 0 or all(j in meshed for j in (i - 1, i + 1) if j < s)

    while True:
        while len(in_flight) < runner.capacity:
            if normals_todo:  # (no slice's normals wait for another's)
                i = normals_todo.pop(0)
                in_flight[runner.submit(_normals_task, task(i))] = ("normals", i)
                continue
            i = next((i for i in mesh_todo if ready(i)), None)
            if i is None:
                break
            mesh_todo.remove(i)
            t = task(i, flips=flips[i] if base.normals_mode == "spool" else None)
            in_flight[runner.submit(_mesh_task, t)] = ("mesh", i)
        if not in_flight:
            break
        done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
        for future in sorted(done, key=lambda f: in_flight[f]):
            kind, i = in_flight.pop(future)
            result = _result(future, name)
            timer.add("read", result["read_s"])
            if kind == "normals":
                normals_done += 1
                n_pieces[i] = result["n_pieces"]
                if "top" in result:
                    tops[i] = result["top"]
                if "up" in result:
                    ups[i] = result["up"]
                bands[i] = result["bands"]
                for a, b in ((i - 1, i), (i, i + 1)):
                    if a in bands and b in bands:
                        if b in bands[a] and a in bands[b] and n_pieces[a] and n_pieces[b]:
                            votes[a] = _seam_votes(bands[a].pop(b), bands[b].pop(a))
                if progress:
                    progress("normals", normals_done, s)
                if normals_done == s:
                    m = base.settings.normal_neighbors + 1
                    flips = _resolve_orientation(
                        n_pieces, votes, tops, m, ups if base.settings.orient == "up" else None
                    )
                    bands.clear()
                    logger.debug(
                        "orientation: %d pieces in %d slices, %d seam pairs", sum(n_pieces), s,
                        sum(len(v[2]) for v in votes.values()),
                    )
                continue
            meshed[i] = result
            if result["failure"]:
                failures[i] = result["failure"]
            for path in (_path(work, "normals", i), _path(work, "pieces", i)):
                path.unlink(missing_ok=True)
            if i % 2:
                for j in (i - 1, i + 1):
                    _path(work, "seam", j, i).unlink(missing_ok=True)
            while next_out in meshed:
                _append(next_out, meshed[next_out], work, writer, nonfinite, used, timer, s)
                stats.holes_filled += meshed[next_out]["holes"]
                next_out += 1
                if progress:
                    progress("slices", next_out, s)
                if after_slice:
                    after_slice(next_out - 1)
    stats.points_used = int(used.sum())
    if failures and not used.any() and len(files) == 1:
        # one slice: its problem is the cloud's (with more, a slice's own problem, e.g.
        # collinear points in it, says nothing of the cloud: no triangle is reported)
        raise InputError(f"{name}: {failures[max(failures)]}")


def _append(i: int, summary: dict, work: Path, writer: PlyMeshWriter, nonfinite: np.ndarray,
            used: np.ndarray, timer: RunTimer, s: int) -> None:
    """Append slice ``i``'s faces to the output (in chunks, remapped to output rows)."""
    path = _path(work, "faces", i)
    with timer.phase("write"):
        faces = np.load(path, mmap_mode="r", allow_pickle=False)
        for start in range(0, len(faces), _FACE_CHUNK):
            chunk = np.asarray(faces[start:start + _FACE_CHUNK])
            used[chunk.ravel()] = True
            writer.write_faces(_remap_output(chunk, nonfinite))
        del faces
        writer.flush()
    path.unlink(missing_ok=True)
    if summary["failure"]:
        logger.debug("slice %d/%d not meshed: %s", i + 1, s, summary["failure"])
    logger.info(
        "slice %d/%d: %d points (%d in core), %d faces written, %.2f s",
        i + 1, s, summary["points"], summary["core"], summary["faces"], summary.get("time_s", 0.0),
    )
