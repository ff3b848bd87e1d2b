"""The slice tasks of a streamed run: plain functions of a small picklable task.

Everything large (points, normals, faces) goes through files in the run's
:class:`~hybrid_mesher.streaming.workspace.Workspace`, so that a task runs the same in
the driver, in a worker process and on a cluster's worker; a task returns a small
dataclass (:class:`NormalsResult`, :class:`MeshResult`) that says what it did.

* :func:`normals_task` (estimated normals on several slices, the first pass): a slice's
  normals, oriented within each of its pieces, and what its seams compare.
* :func:`mesh_task`: mesh a slice (an odd one from the faces its even neighbours wrote
  at the seams) and write the faces it owns.
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .. import core
from .. import normals as normals_module
from ..config import Settings
from ..errors import InputError
from ..normals_policy import NormalsPolicy, meshing_normals, resolve_normals
from .orientation import Band, TopPoints, below_top
from .plan import SlicePlan
from .workspace import Seam, SliceData, SliceFile, Workspace, load_slice

__all__ = [
    "BACK_WINDOW",
    "MeshResult",
    "NormalsMode",
    "NormalsResult",
    "SliceMesh",
    "SliceTask",
    "mesh_slice",
    "mesh_task",
    "normals_task",
    "owned_faces",
    "ownership_window",
    "start_from_neighbours",
]

logger = logging.getLogger(__name__)

#: an odd slice also writes new faces this far (in overlaps) beyond both ends of its core:
#: gaps and holes its even neighbours left at the seam, which they could not close
#: without the points ahead
BACK_WINDOW = 0.5


class NormalsMode(str, enum.Enum):
    """Where a slice's normals come from."""

    #: the input's normals
    FILE = "file"
    #: estimated in the first pass, every slice by itself, then turned by the driver's ``flips``
    SPOOL = "spool"
    #: estimated by the mesh task itself (one slice, or oriented towards the viewpoint)
    ESTIMATE = "estimate"


@dataclass(frozen=True)
class SliceTask:
    """What one slice's work needs besides its files (small, picklable).

    Attributes
    ----------
    index : int
        The slice.
    plan : SlicePlan
    file : SliceFile
        Its points.
    workspace : Workspace
    settings : Settings
        With the diameter chosen, and the run's orientation rule.
    normals_mode : NormalsMode
    threads : int
        Threads for the neighbour searches and normal kernels (-1: all cores).
    flips : (pieces,) float64 or None
        Sign of each piece of this slice (``NormalsMode.SPOOL``).
    add_normals : bool
        The input has no normals: the core points' normals go to the workspace for the output.
    centre : (3,) tuple of float
        Subtracted from the coordinates (and the viewpoint) for normals and meshing, as the
        in-core run centres large ones: a cloud in projected coordinates is meshed as the
        same cloud near the origin (slice ranges stay in the file's coordinates).
    """

    index: int
    plan: SlicePlan
    file: SliceFile
    workspace: Workspace
    settings: Settings
    normals_mode: NormalsMode
    threads: int = -1
    flips: np.ndarray | None = None
    add_normals: bool = False
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SliceResult:
    """What every task tells the driver about its slice: ``index``, the slice, and
    ``read_s``, the seconds spent reading its file."""

    index: int
    read_s: float


@dataclass(frozen=True)
class NormalsResult(SliceResult):
    """What :func:`normals_task` tells the driver about one slice: the fields of
    :class:`SliceResult`, then

    Attributes
    ----------
    n_pieces : int
        Pieces of the slice's neighbourhood graph (0: fewer than 3 points).
    bands : dict
        ``j -> Band``: the points shared with neighbour ``j``.
    top : TopPoints or None
        The highest core points of each piece (``outward`` rule).
    up : (n_pieces,) float64 or None
        The sum of ``n_z`` over each piece's core points (``up`` rule).
    """

    n_pieces: int = 0
    bands: dict[int, Band] = field(default_factory=dict)
    top: TopPoints | None = None
    up: np.ndarray | None = None


@dataclass(frozen=True)
class MeshResult(SliceResult):
    """What :func:`mesh_task` tells the driver about one slice: the fields of
    :class:`SliceResult`, then

    Attributes
    ----------
    points : int
        Points the slice held (core and overlap).
    core : int
        Of those, points of its core.
    faces : int
        Faces it wrote.
    holes : int
        Holes whose patch it wrote.
    failure : str or None
        Why the slice could not be meshed (collinear or repeated points).
    time_s : float
        Seconds the task took.
    """

    points: int
    core: int
    faces: int = 0
    holes: int = 0
    failure: str | None = None
    time_s: float = 0.0


class SliceMesh(NamedTuple):
    """Faces of one slice, as rows of the slice's points (see :func:`mesh_slice`).

    Attributes
    ----------
    pivoted : (m, 3) int64
        New faces from ball pivoting (the initial ones are not repeated).
    patches : (p, 3) int64
        Hole-filling faces.
    patch_label : (p,) int64
        Which hole each patch face closes; a hole's patch is written whole or not at all.
    replaced : (r,) int64
        Rows of ``pivoted`` that a patch replaces (flaps folded over a hole).
    replaced_label : (r,) int64
        The patch replacing each of them: written only if that patch is not.
    """

    pivoted: np.ndarray
    patches: np.ndarray
    patch_label: np.ndarray
    replaced: np.ndarray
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
    prepared = core.prepare_points(points, normals)
    core.check_diameter(settings.diameter, prepared.diagonal)
    policy = NormalsPolicy.as_given(settings)
    resolved = resolve_normals(prepared.points, prepared.take_normals(), policy, prepared.centre)
    along, height_field = meshing_normals(prepared.points, resolved, policy)
    diameters = core.choose_diameters(prepared.points, settings)
    n_init = len(initial_faces)
    pivoted = core.pivot_surface(prepared.points, along, diameters, settings,
                                 initial_faces=prepared.local_faces(initial_faces))
    del along
    faces = prepared.input_faces(pivoted.faces).astype(np.int64)
    del pivoted
    if n_init and not np.array_equal(faces[:n_init], initial_faces):
        raise AssertionError("initial faces were not kept in front of the result")
    empty = np.zeros((0, 3), np.int64)
    none = np.zeros(0, np.int64)
    if settings.max_hole == 0 or len(faces) == 0:
        return SliceMesh(faces[n_init:], empty, none, none, none)
    return _slice_patches(points, prepared.input_normals(resolved.normals), faces, n_init, height_field,
                          settings, diameters[-1])


def _slice_patches(points: np.ndarray, normals: np.ndarray, faces: np.ndarray, n_init: int, height_field: bool,
                   settings: Settings, largest_diameter: float) -> SliceMesh:
    """The hole-filling stage of a slice: its patches, labelled by hole, and the pivoted
    faces they replace (the initial ``n_init`` faces are never removed)."""
    used = np.zeros(len(points), bool)
    used[faces.ravel()] = True
    along = normals
    if height_field:  # (as in core: the hole filler agrees with +z)
        along = np.zeros_like(along)
        along[:, 2] = 1.0
    filled = core.close_holes(points, along, faces, settings, largest_diameter, unreached=~used,
                              insert_later=False, removable=np.arange(len(faces)) >= n_init)
    kept = len(faces) - len(filled.faces_removed)
    patches = np.asarray(filled.faces[kept:], np.int64)
    labels = np.asarray(filled.patch_labels, np.int64)
    if height_field and len(patches):
        up = core.faces_up(points, patches)
        patches, labels = patches[up], labels[up]
    return SliceMesh(
        faces[n_init:], patches, labels,
        np.asarray(filled.faces_removed, np.int64) - n_init, np.asarray(filled.removed_patch, np.int64),
    )


def ownership_window(plan: SlicePlan, i: int) -> tuple[float, float]:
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


def _centred(pts: np.ndarray, task: SliceTask) -> np.ndarray:
    """A slice's points less the run's centre (the points themselves when it is 0)."""
    centre = np.asarray(task.centre, np.float64)
    return pts - centre if centre.any() else pts


def normals_task(task: SliceTask) -> NormalsResult:
    """First pass of a slice with estimated normals: normals, pieces, and what the seams compare.

    Every slice orients its own normals, independently of the others (so all slices of
    this pass run at once, however many there are): within each connected piece of its
    neighbourhood graph the orientation is propagated along a spanning tree, as in core.
    The driver then decides one sign per piece from what the pieces of neighbouring
    slices share (:func:`~hybrid_mesher.streaming.orientation.resolve_orientation`),
    which joins the pieces of all slices as a spanning tree over the whole cloud would.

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
    data = load_slice(task.file)
    read_s = time.perf_counter() - t0
    rows, pts = data.global_index, data.points
    if len(rows) < 3:
        return NormalsResult(i, read_s)
    # the pieces within which the orientation is consistent come with the estimate
    nrm, pieces = normals_module.estimate_normals(
        _centred(pts, task), k=k, orient=task.settings.orient, workers=task.threads, return_pieces=True,
    )
    labels = np.unique(pieces, return_inverse=True)[1].astype(np.int32)
    del pieces
    task.workspace.save_normals(i, nrm, labels)
    n_pieces = int(labels.max()) + 1
    # the m highest core points of each piece vote on which way is out (as in the in-core
    # orientation); only core points, so that every point votes in exactly one slice
    m = min(k, len(rows) - 1) + 1
    c = np.flatnonzero(data.in_core)
    top = up = None
    if task.settings.orient == "up":
        # (the in-core rule: each piece faces up on balance)
        up = np.bincount(labels[c], nrm[c, 2], minlength=n_pieces)
    else:
        o = c[np.lexsort((rows[c], pts[c, 2], labels[c]))]  # by piece, then height, then row
        t = o[below_top(labels[o]) < m]
        top = TopPoints(labels[t], pts[t, 2], rows[t], nrm[t, 2])
    axis_c = pts[:, plan.axis]
    bands = {}
    for j in (i - 1, i + 1):
        if 0 <= j < plan.n_slices:
            lo, hi = plan.extended_range(j)
            band = (axis_c >= lo) & (axis_c <= hi)
            bands[j] = Band(rows[band], labels[band], nrm[band])
    return NormalsResult(i, read_s, n_pieces, bands, top, up)


def _slice_normals(task: SliceTask, data: SliceData, local: np.ndarray) -> np.ndarray:
    """The normals a slice is meshed with, before an odd slice takes its neighbours'."""
    settings = task.settings
    viewpoint = None
    if settings.viewpoint is not None:
        viewpoint = np.asarray(settings.viewpoint, np.float64) - np.asarray(task.centre, np.float64)
    if task.normals_mode == NormalsMode.FILE:
        nrm = data.normals.astype(np.float64)
        if viewpoint is not None:  # as in core: given normals face the viewpoint too
            nrm = normals_module.orient_normals_towards(local, nrm, viewpoint)
        return nrm
    if task.normals_mode == NormalsMode.SPOOL:
        nrm, pieces = task.workspace.load_normals(task.index)
        nrm *= task.flips[pieces][:, None]
        return nrm
    return normals_module.estimate_normals(
        local, k=settings.normal_neighbors, viewpoint=viewpoint, orient=settings.orient, workers=task.threads
    )


def mesh_task(task: SliceTask) -> MeshResult:
    """Mesh one slice and write the faces it owns (input rows, ``(f, 3) int64``) to the workspace.

    An even slice also writes, for each odd neighbour, the faces it wrote in that
    neighbour's range and its normals of the points they share; an odd slice starts from
    those of both neighbours.
    """
    t0 = time.perf_counter()
    i, plan = task.index, task.plan
    data = load_slice(task.file)
    read_s = time.perf_counter() - t0
    rows, pts = data.global_index, data.points
    neighbours = [j for j in (i - 1, i + 1) if 0 <= j < plan.n_slices]
    new_faces = np.zeros((0, 3), np.int64)
    nrm = None
    holes, failure = 0, None
    if len(rows) >= 3:
        local = _centred(pts, task)
        nrm = _slice_normals(task, data, local)
        initial = np.zeros((0, 3), np.int64)
        if i % 2:
            initial = start_from_neighbours(task, rows, pts, nrm, neighbours)
        try:
            sm = mesh_slice(local, nrm, initial, task.settings)
        except InputError as e:
            # a degenerate slice (collinear or duplicate points) yields no faces; the run
            # fails only when no slice can be meshed
            failure = str(e)
        else:
            new_faces, holes = owned_faces(sm, pts, plan.axis, *ownership_window(plan, i))
    task.workspace.save_faces(i, rows[new_faces])
    if task.add_normals and nrm is not None:
        # the normals this slice meshed its own points with; repeated points have none (0)
        core_rows = data.in_core
        task.workspace.save_vertex_normals(
            i, rows[core_rows], np.nan_to_num(nrm[core_rows], nan=0.0).astype(np.float32)
        )
    if i % 2 == 0:
        _write_seams(task, rows, pts, nrm, new_faces, neighbours)
    return MeshResult(i, read_s, len(rows), int(data.in_core.sum()), len(new_faces), holes, failure,
                      time.perf_counter() - t0)


def _write_seams(task: SliceTask, rows: np.ndarray, pts: np.ndarray, nrm: np.ndarray | None,
                 new_faces: np.ndarray, neighbours: list[int]) -> None:
    """An even slice's seams: for each odd neighbour, the faces written in its range and
    (with estimated normals) the normals of the points they share."""
    plan = task.plan
    c = pts[:, plan.axis]
    fc = pts[new_faces][:, :, plan.axis]
    for j in neighbours:
        lo, hi = plan.extended_range(j)
        reach = (fc.min(axis=1) >= lo) & (fc.max(axis=1) <= hi) if len(fc) else np.zeros(0, bool)
        shared = (c >= lo) & (c <= hi)
        normals = nrm[shared] if nrm is not None and task.normals_mode != NormalsMode.FILE else np.zeros((0, 3))
        shared_rows = rows[shared] if len(normals) else np.zeros(0, np.int64)
        task.workspace.save_seam(task.index, j, Seam(rows[new_faces[reach]], shared_rows, normals))


def start_from_neighbours(
    task: SliceTask, rows: np.ndarray, pts: np.ndarray, nrm: np.ndarray, neighbours: list[int]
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

    Parameters
    ----------
    task : SliceTask
    rows : (n,) int64
        Input rows of the slice's points, increasing.
    pts : (n, 3) float64
    nrm : (n, 3) float64
        The slice's normals; changed in place.
    neighbours : list of int
        The slice's neighbours.

    Returns
    -------
    (f, 3) int64
    """
    plan = task.plan
    lo, hi = plan.core_range(task.index)
    seams = [task.workspace.load_seam(j, task.index) for j in neighbours]
    faces = np.concatenate([s.faces for s in seams]).astype(np.int64) if seams else np.zeros((0, 3), np.int64)
    if len(faces) and len(rows):
        loc = np.minimum(np.searchsorted(rows, faces), len(rows) - 1)
        initial = loc[(rows[loc] == faces).all(axis=1)]
    else:
        initial = np.zeros((0, 3), np.int64)
    if task.normals_mode == NormalsMode.FILE:
        return initial
    vertex = np.zeros(len(rows), bool)
    vertex[initial.ravel()] = True
    # normals oriented over this slice's neighbour graph (not towards a viewpoint)
    kept = np.zeros(len(rows), bool) if task.normals_mode == NormalsMode.SPOOL else None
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
        nrm[:] = normals_module.continue_orientation(
            _centred(pts, task), nrm, kept, task.settings.normal_neighbors, rule=task.settings.orient,
            workers=task.threads,
        )
    return initial


def owned_faces(sm: SliceMesh, pts: np.ndarray, axis: int, lo: float, hi: float) -> tuple[np.ndarray, int]:
    """The faces a slice writes: centroid in ``[lo, hi)``, hole patches wholly inside.

    Parameters
    ----------
    sm : SliceMesh
    pts : (n, 3) float64
        The slice's points.
    axis : int
        The plan's axis.
    lo, hi : float
        The slice's ownership window (:func:`ownership_window`).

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
