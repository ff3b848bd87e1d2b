"""Hole filling as a whole: a first round over every small loop, then flaps and stubborn
loops, and the output mesh written from the input rows that stay."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, InputError
from ..topology import boundary_walk, copy_kept_rows, leading_room, open_boundary_edges, rows_within_rings, vertex_mask
from .flaps import remove_flaps
from .rings import LOCAL_RINGS, RING_ROUNDS, open_up_round
from .rounds import fill_round
from .state import FillState

__all__ = ["HoleFillResult", "boundary_cycles", "check_inputs", "fill_holes"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class HoleFillResult:
    """Output of :func:`fill_holes`.

    Attributes
    ----------
    faces : (m', 3) int32 or int64
        The input faces except ``faces_removed``, unchanged and in their order, followed by
        the patch faces; int32 when the input faces are (the mesh is not copied to int64).
    holes_found : int
        Closed boundary loops (simple cycles) in the input mesh, of any size.
    holes_filled : int
        Loops closed: by their own patch, or as the outer rim of a fragment lying inside a
        patched hole (the patch joins the fragment to the surrounding surface).
    points_added : int
        Unreached points that became vertices of a patch.
    faces_added : int
        ``len(faces) - len(input faces)``.
    holes_too_large : int
        Loops left open because they have more than ``max_hole_edges`` edges.
    patch_labels : (faces_added,) int64
        For each added face, which patch (``0 .. patches - 1``, in output order) it belongs to;
        a patch is the whole fill of one hole, to be kept or dropped as a unit.
    faces_removed : (r,) int64
        Input faces removed as flaps hanging into a hole (indices into the input faces).
    removed_patch : (r,) int64
        The patch that replaces each removed face: dropping that patch means keeping the face.
    unreached : (n,) bool or None
        The points no output face uses, when ``unreached`` was given (found without a pass
        over the whole mesh).
    """

    faces: np.ndarray
    holes_found: int
    holes_filled: int
    points_added: int
    faces_added: int
    holes_too_large: int = 0
    patch_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    faces_removed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    removed_patch: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    unreached: np.ndarray | None = None


def check_inputs(points, normals, faces, unreached):
    """The arrays of :func:`fill_holes` as it works on them (float64 points, float32 or
    float64 normals, int32 or int64 faces, bool mask), or :class:`InputError` naming the one that does not fit."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {points.shape}")
    n = len(points)
    faces = np.asarray(faces)
    if faces.size == 0:
        faces = np.zeros((0, 3), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"faces must be an (m, 3) integer array, got {faces.dtype} {faces.shape}")
    if faces.dtype != np.int32:
        faces = faces.astype(np.int64, copy=False)  # (int32 stays: a large mesh is not copied)
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise InputError(f"face indices must lie in [0, {n}), got [{faces.min()}, {faces.max()}]")
    if normals is not None:
        normals = np.asarray(normals)
        if normals.dtype not in (np.float32, np.float64):  # (float32 stays: not copied)
            normals = normals.astype(np.float64)
        if normals.shape != points.shape:
            raise InputError(f"normals must have shape {points.shape}, got {normals.shape}")
    if unreached is not None:
        unreached = np.asarray(unreached, dtype=bool)
        if unreached.shape != (n,):
            raise InputError(f"unreached must have shape ({n},), got {unreached.shape}")
    return points, normals, faces, unreached


def boundary_cycles(points: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Closed boundary loops of a mesh as simple vertex cycles.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (m, 3) int
        Consistently oriented triangles.

    Returns
    -------
    list of (k,) int64
        Vertex indices of each loop in walk order: the edge ``loop[i] -> loop[i + 1]`` is a
        boundary half-edge as it appears in its face, so the hole lies on its right. No vertex
        repeats within a loop; loops touching at a vertex are separate entries.
    """
    points, _, faces, _ = check_inputs(points, None, faces, None)
    b = boundary_walk(points, faces)
    out = []
    for i in np.flatnonzero(b.cycle_closed):
        out.append(b.b_from[b.cycle_edges[b.cycle_starts[i] : b.cycle_starts[i + 1]]])
    return out


def fill_holes(
    points: np.ndarray, normals: np.ndarray | None, faces: np.ndarray, *, max_hole_edges: int,
    unreached: np.ndarray | None = None, removable: np.ndarray | None = None, insert_later: bool = False,
    max_width: float | None = None, boundary_vertices: np.ndarray | None = None, overwrite_faces: bool = False,
) -> HoleFillResult:
    """Close the small holes of a triangle mesh with Delaunay patches.

    Loops that cannot be patched as they are get a second chance without the flaps hanging
    into them (a face with two edges on the loop whose tip has no other face, typically folded
    over the hole): the flap is removed, its tip becomes an unreached point, and the shorter
    loop is filled. A flap is removed only when that second patch succeeds.

    Parameters
    ----------
    points : (n, 3) float64
        Vertex positions (the whole point cloud; faces index into it).
    normals : (n, 3) float32 or float64, or None
        Unit point normals. Used to keep unreached points of the far side of thin parts out
        of a patch, and to orient a loop whose faces give no normal.
    faces : (m, 3) int
        Consistently oriented triangles (counter-clockwise seen from the normals' side).
    max_hole_edges : int
        Largest loop closed, counted in boundary edges; 0 disables filling. Larger loops,
        usually real openings of the scanned object, stay open.
    unreached : (n,) bool or None
        Points the surface did not reach (no face uses them); those lying inside a hole,
        near its plane and facing its way become vertices of the patch.
    removable : (m,) bool or None
        Which input faces may be removed as flaps (default: all); faces already written
        elsewhere must stay.
    insert_later : bool
        The caller inserts the unreached points into the mesh afterwards: small loops near
        them need not take them (their patches stay on the compiled path).
    max_width : float or None
        Loops wider than this (twice their area over their perimeter: the radius of a round
        hole, the width of a crack) stay open: a point-free opening wider than the largest
        ball is part of the object (a scan's base, an edge), not a gap the balls missed.
    boundary_vertices : (k,) int or None
        Every vertex on the boundary of ``faces`` (more may be given), as a mesher that
        tracked its front knows them: the work then follows the holes, not the mesh size.
        None: found here, in one pass over all edges.
    overwrite_faces : bool
        The caller gives ``faces`` up: the output goes over it (and after, in room it leads).

    Returns
    -------
    HoleFillResult
        ``faces`` holds the input faces except ``faces_removed``, in their order, then the
        patches in loop order.

    Raises
    ------
    InputError
        When array shapes do not match or a face index is out of range.
    ConfigError
        When ``max_hole_edges`` is negative.
    """
    if max_hole_edges < 0:
        raise ConfigError(f"max_hole_edges must be 0 or more, got {max_hole_edges}")
    points, normals, faces, unreached = check_inputs(points, normals, faces, unreached)
    removable = _check_removable(removable, len(faces))
    near = _boundary_mask(faces, len(points), boundary_vertices)
    region_rows, s = _local_state(faces, near, unreached, removable)
    b, patches, joined, failed, points_added, eligible = fill_round(
        points, normals, s.faces, s.unreached, max_hole_edges, insert_later=insert_later, max_width=max_width, near=near
    )
    for i, why in sorted(failed.items()):
        logger.debug("hole %d (%d edges at vertex %d) left open: %s", i, b.cycle_starts[i + 1] - b.cycle_starts[i],
                     b.b_from[b.cycle_edges[b.cycle_starts[i]]], why)
    s.patches = [patches[i] for i in sorted(patches)]
    s.filled = len(patches) + len(joined)
    s.points_added = points_added
    if failed:
        remove_flaps(points, normals, s, b, failed, max_hole_edges, insert_later)
        _open_up_stubborn(points, normals, s, max_hole_edges, max_width, insert_later)
    unreached_out = _unreached_after(s) if unreached is not None else None
    out, removed = _output_faces(faces, region_rows, s, overwrite_faces)
    result = _result(b, joined, max_hole_edges, s, out, removed, unreached_out)
    _log_summary(result, int(eligible.sum()), max_hole_edges, int((~b.cycle_closed).sum()))
    return result


def _open_up_stubborn(points, normals, s: FillState, max_hole_edges: int, max_width, insert_later: bool) -> None:
    """Up to ``RING_ROUNDS`` rounds of :func:`open_up_round` on ``s``: each after the first
    looks only at the loops through what the one before changed."""
    changed = None
    for _ in range(RING_ROUNDS):
        changed = open_up_round(points, normals, s, max_hole_edges, max_width, insert_later, changed)
        if changed is None:
            return


def _result(b, joined, max_hole_edges: int, s: FillState, out, removed, unreached_out) -> HoleFillResult:
    """What :func:`fill_holes` returns, from the first round's boundary ``b`` and the state."""
    sizes = np.diff(b.cycle_starts)
    too_large = b.cycle_closed & (sizes > max_hole_edges)
    too_large[list(joined)] = False
    labels = np.repeat(np.arange(len(s.patches), dtype=np.int64), [len(t) for t in s.patches])
    return HoleFillResult(
        faces=out, holes_found=int(b.cycle_closed.sum()), holes_filled=s.filled, points_added=s.points_added,
        faces_added=len(labels), holes_too_large=int(too_large.sum()), patch_labels=labels, faces_removed=removed,
        removed_patch=s.removed_label, unreached=unreached_out,
    )


def _check_removable(removable, m: int) -> np.ndarray | None:
    """The ``removable`` mask of :func:`fill_holes` as a (m,) bool array (or None)."""
    if removable is None:
        return None
    removable = np.asarray(removable, dtype=bool)
    if removable.shape != (m,):
        raise InputError(f"removable must have shape ({m},), got {removable.shape}")
    return removable


def _boundary_mask(faces: np.ndarray, n: int, boundary_vertices) -> np.ndarray:
    """(n,) bool: the vertices on the boundary of ``faces`` (those given, when given)."""
    if boundary_vertices is None:
        return vertex_mask(n, open_boundary_edges(faces, n))
    boundary_vertices = np.asarray(boundary_vertices, np.int64)
    if len(boundary_vertices) and (boundary_vertices.min() < 0 or boundary_vertices.max() >= n):
        raise InputError(f"boundary_vertices must lie in [0, {n})")
    return vertex_mask(n, boundary_vertices)


def _local_state(faces: np.ndarray, near: np.ndarray, unreached, removable) -> tuple[np.ndarray, FillState]:
    """The faces a few rings from the boundary, taken out once: every round looks only at
    those, so that the work follows the holes, not the mesh. A vertex no local face uses
    keeps its state (used or not) throughout. Returns their rows in ``faces`` and the state."""
    n = len(near)
    region_rows = rows_within_rings(near, faces, LOCAL_RINGS)
    used_anywhere = vertex_mask(n, faces)
    if unreached is not None:
        unreached = unreached & ~used_anywhere  # (a point some face uses is reached)
    local = faces[region_rows]
    used_outside = used_anywhere
    used_outside[local.ravel()] = False
    del used_anywhere
    if removable is not None:
        removable = removable[region_rows]
    return region_rows, FillState(n, local, removable, near, used_outside, unreached)


def _unreached_after(s: FillState) -> np.ndarray:
    """(n,) bool: the points no output face uses."""
    out = ~s.used_outside
    out[s.faces.ravel()] = False
    for t in s.patches:
        out[t.ravel()] = False
    return out


def _output_faces(given: np.ndarray, region_rows: np.ndarray, s: FillState, in_place: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The output faces in one array, written from the input rows that stay (no third copy
    of a large mesh beside the input and the output; with ``in_place``, over the input
    and after it, where it leads an array with room), and the input rows removed."""
    s.faces = None  # (the local copy goes before the output is allocated)
    removed = region_rows[s.removed]  # rows of the input
    stays = np.ones(len(given), bool)
    stays[removed] = False
    n_stay = int(np.count_nonzero(stays))
    size = n_stay + sum(len(t) for t in s.patches)
    room = leading_room(given) if in_place else None
    if room is not None and len(room) >= size:
        out = room[:size]  # (a row is written at or before the place it is read from)
    else:
        out = np.empty((size, 3), given.dtype)
    copy_kept_rows(given, stays, out)
    del stays
    if s.patches:
        np.concatenate(s.patches, out=out[n_stay:], casting="same_kind")
    return out, removed


def _log_summary(result: HoleFillResult, eligible: int, max_hole_edges: int, open_chains: int) -> None:
    logger.info(
        "hole filling: %d boundary loops, %d within %d edges, %d filled with %d faces, %d unreached points inserted,"
        " %d flaps removed",
        result.holes_found, eligible, max_hole_edges, result.holes_filled, result.faces_added, result.points_added,
        len(result.faces_removed),
    )
    if open_chains:
        logger.info("hole filling: %d boundary chains could not be closed into loops", open_chains)
