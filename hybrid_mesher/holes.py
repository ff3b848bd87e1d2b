"""Delaunay hole filling: close small boundary loops of a ball-pivoting mesh with planar patches.

A *hole* is a closed boundary loop: a cycle of boundary half-edges (edges used by a single
face), walked so that the hole lies on the right of every edge. Loops with at most
``max_hole_edges`` boundary edges are closed:

1. the loop is projected on its best-fit plane (PCA of its vertices, oriented by the faces
   around it) together with the unreached points lying in the hole, and triangulated with
   :class:`scipy.spatial.Delaunay`; the triangles inside the polygon form the patch when
   every loop edge is one of their edges;
2. otherwise a minimum-area dynamic-programming triangulation of the loop polygon is used,
   which never needs a projection and never uses a diagonal the mesh already has.

A patch is accepted only when it is an oriented disk whose border is exactly the loop
(traversed against the existing faces), none of its interior edges exists in the mesh, all its
triangles face the side of the loop's average face normal and none folds back onto the face
across a loop edge. So filling never creates non-manifold edges, duplicate faces or orientation
conflicts; a loop that admits no such patch stays open. Outer rims of open surfaces are left
alone by the normal test (a patch over them would face the wrong way).

Surface lying inside a hole (a fragment the ball left, possibly hanging on the loop by one
vertex) is not covered: its outer rim becomes an inner border of the Delaunay patch, which joins
the fragment to the surrounding surface. A hole with surface only partly inside stays open.

``max_hole_edges`` counts boundary edges (about the hole's perimeter in point spacings); the
command line default is ``Settings.max_hole``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from .config import TOLERANCES
from .errors import ConfigError, InputError
from .hashing import key_in_sorted, table_slot
from .kernels import JIT_HELPER, JIT_KERNEL
from .topology import copy_kept_rows, directed_edges, faces_touching, half_edge_twins, keep_rows_in_place, open_half_edges, vertex_mask

__all__ = ["HoleFillResult", "fill_holes", "boundary_cycles"]

logger = logging.getLogger(__name__)

#: a patch triangle and the existing face across a loop edge must not fold back onto each other:
#: the cosine between their normals must be at least this (-0.9 ~ a dihedral opening of 25 degrees)
RIM_MIN_COS = -0.9
#: unreached points farther than this fraction of the loop radius from the loop plane are not inserted
PLANE_DISTANCE_FACTOR = 0.5
#: weight of the squared edge lengths in the dynamic-programming cost (area + w * sum of l^2): only
#: breaks ties between triangulations of (nearly) equal area towards short diagonals
SHAPE_WEIGHT = 0.01
#: loops longer than this are not triangulated by the O(k^3) dynamic programme (Delaunay only)
MAX_DP_EDGES = 400
#: loops of up to this many edges without other surface near them are closed in compiled
#: batches by their minimum-area triangulation; longer ones (rare) by Delaunay in Python
BATCH_MAX_EDGES = 24
#: a fan walk around a vertex gives up after this many faces (only reached on broken topology)
_FAN_MAX_STEPS = 1024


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


# --------------------------------------------------------------------------------------------
# boundary loops
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Boundary:
    """Half-edge view of a mesh's boundary (internal)."""

    n_vertices: int
    edge_keys: np.ndarray  # (e,) int64 sorted undirected edge keys lo * n + hi
    b_from: np.ndarray  # (b,) int64 global vertex each boundary half-edge leaves
    b_to: np.ndarray  # (b,) int64 global vertex it enters
    b_face: np.ndarray  # (b,) int64 face owning it
    b_area: np.ndarray  # (b, 3) float64 area vector (2 * area * unit normal) of that face
    cycle_edges: np.ndarray  # (c,) int64 boundary edge ids, cycles concatenated in walk order
    cycle_starts: np.ndarray  # (n_cycles + 1,) int64 offsets into cycle_edges
    cycle_closed: np.ndarray  # (n_cycles,) bool False for chains the walk could not close


@numba.njit(**JIT_HELPER)
def _next_by_fan(cur, b_he, he_next, he_twin, he_bid):
    """Boundary edge leaving the end vertex of ``cur`` in the same face fan (-1 if none)."""
    h = he_next[b_he[cur]]
    for _ in range(_FAN_MAX_STEPS):
        bid = he_bid[h]
        if bid >= 0:
            return bid
        t = he_twin[h]
        if t < 0:
            return -1
        h = he_next[t]
    return -1


@numba.njit(**JIT_HELPER)
def _next_by_angle(cur, start, used, b_from, b_to, out_ptr, out_ids, vpos, b_area):
    """Unused boundary edge leaving the end of ``cur`` with the smallest clockwise turn from
    the reversed incoming edge, in the tangent plane of the incoming edge's face (-1 if none)."""
    # (in scalars: array expressions would each compile a loop of their own)
    v = b_to[cur]
    u = b_from[cur]
    nx = b_area[cur, 0]
    ny = b_area[cur, 1]
    nz = b_area[cur, 2]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn > 0.0:
        nx = nx / nn
        ny = ny / nn
        nz = nz / nn
    ax = vpos[u, 0] - vpos[v, 0]
    ay = vpos[u, 1] - vpos[v, 1]
    az = vpos[u, 2] - vpos[v, 2]
    h = ax * nx + ay * ny + az * nz
    ax = ax - h * nx
    ay = ay - h * ny
    az = az - h * nz
    best = -1
    best_turn = 10.0
    for q in range(out_ptr[v], out_ptr[v + 1]):
        c = out_ids[q]
        if used[c] and c != start:
            continue
        w = b_to[c]
        bx = vpos[w, 0] - vpos[v, 0]
        by = vpos[w, 1] - vpos[v, 1]
        bz = vpos[w, 2] - vpos[v, 2]
        h = bx * nx + by * ny + bz * nz
        bx = bx - h * nx
        by = by - h * ny
        bz = bz - h * nz
        cx = ay * bz - az * by
        cy = az * bx - ax * bz
        cz = ax * by - ay * bx
        ccw = math.atan2(cx * nx + cy * ny + cz * nz, ax * bx + ay * by + az * bz)
        turn = -ccw if ccw < 0.0 else 2.0 * math.pi - ccw  # clockwise angle in (0, 2 pi]
        if turn < best_turn:
            best_turn = turn
            best = c
    return best


@numba.njit(**JIT_KERNEL)
def _walk_cycles(start_order, b_from, b_to, b_he, he_next, he_twin, he_bid, out_ptr, out_ids, vpos, b_area):
    """Chain boundary half-edges into cycles and split each at repeated vertices.

    ``b_from``/``b_to`` are compact boundary-vertex ids; walks start from edges in
    ``start_order``. At each vertex the successor of an incoming edge is the outgoing boundary
    edge of the same face fan (exact on an oriented edge-manifold mesh); where that fails, the
    smallest clockwise turn decides. A closed walk that passes a vertex twice is cut there into
    simple cycles; a walk that gets stuck is returned as an open chain.
    """
    nb = b_from.shape[0]
    used = np.zeros(nb, np.bool_)
    seq = np.empty(nb, np.int64)
    starts = np.empty(nb + 1, np.int64)
    closed = np.empty(nb, np.bool_)
    walk = np.empty(nb, np.int64)
    stack = np.empty(nb, np.int64)
    pos = np.full(vpos.shape[0], -1, np.int64)
    n_cycles = 0
    n_seq = 0
    for s in start_order:
        if used[s]:
            continue
        length = 0
        cur = s
        is_closed = False
        while True:
            used[cur] = True
            walk[length] = cur
            length += 1
            nxt = _next_by_fan(cur, b_he, he_next, he_twin, he_bid)
            if nxt < 0 or (used[nxt] and nxt != s) or b_from[nxt] != b_to[cur]:
                nxt = _next_by_angle(cur, s, used, b_from, b_to, out_ptr, out_ids, vpos, b_area)
            if nxt < 0:
                break
            if nxt == s:
                is_closed = True
                break
            cur = nxt
        if not is_closed:
            starts[n_cycles] = n_seq
            for i in range(length):
                seq[n_seq] = walk[i]
                n_seq += 1
            closed[n_cycles] = False
            n_cycles += 1
            continue
        top = 0
        for i in range(length):
            e = walk[i]
            a = b_from[e]
            p = pos[a]
            if p >= 0:
                # the walk came back to a: edges since its first visit form a simple cycle
                starts[n_cycles] = n_seq
                for j in range(p, top):
                    seq[n_seq] = stack[j]
                    n_seq += 1
                    pos[b_from[stack[j]]] = -1
                closed[n_cycles] = True
                n_cycles += 1
                top = p
            stack[top] = e
            pos[a] = top
            top += 1
        starts[n_cycles] = n_seq
        for j in range(top):
            seq[n_seq] = stack[j]
            n_seq += 1
            pos[b_from[stack[j]]] = -1
        closed[n_cycles] = True
        n_cycles += 1
    starts[n_cycles] = n_seq
    return seq, starts[: n_cycles + 1].copy(), closed[:n_cycles].copy()


def _boundary(points: np.ndarray, faces: np.ndarray, near: np.ndarray | None = None) -> _Boundary:
    """Half-edge structure of the boundary and its cycles (vectorized apart from the walk).

    ``near`` ((n,) bool), when given, holds every vertex of the boundary (and may hold
    more): only the faces touching those are looked at. Every edge at such a vertex lies
    in those faces, so the boundary, and the edge keys at those vertices, come out as over
    the whole mesh, in time that follows the holes rather than the mesh.
    """
    if near is None:
        return _boundary_of(points, faces)
    rows = np.flatnonzero(faces_touching(near, faces))
    b = _boundary_of(points, faces[rows], near)
    return replace(b, b_face=rows[b.b_face])


def _within_a_ring(near: np.ndarray, faces: np.ndarray, patches: list[np.ndarray]) -> np.ndarray:
    """(m,) bool: the faces with a vertex at most one edge away from ``near`` (through
    ``faces`` or ``patches``). Every face a round of opening up or of flap removal can
    change or must check lies among those and ``patches``."""
    reach = near | vertex_mask(len(near), faces[faces_touching(near, faces)], *patches)
    return faces_touching(reach, faces)


def _boundary_half_edges(faces: np.ndarray, n: int) -> np.ndarray:
    """(b, 2) int64: the edges of ``faces`` (m, 3) used by one face only."""
    if len(faces) == 0:
        return np.zeros((0, 2), np.int64)
    once = np.flatnonzero(open_half_edges(faces.astype(np.int64, copy=False), max(n, 1)))
    k, j = np.divmod(once, len(faces))
    return np.column_stack([faces[j, k], faces[j, (k + 1) % 3]])


def _boundary_of(points: np.ndarray, faces: np.ndarray, near: np.ndarray | None = None) -> _Boundary:
    faces = faces.astype(np.int64, copy=False)  # (the kernels take int64: one version of each)
    n = len(points)
    m = len(faces)
    nk = np.int64(max(n, 1))
    is_boundary = open_half_edges(faces, max(n, 1)).reshape(3, m)  # half-edge k * m + j
    lo = np.minimum(faces, np.roll(faces, -1, axis=1)).T  # (3, m): edge k of face j
    hi = np.maximum(faces, np.roll(faces, -1, axis=1)).T
    if near is None:
        ukeys = np.unique(lo * nk + hi)
    else:
        # faces touching ``near`` only: an edge away from it may have its other face left
        # out; the edges indexed are those between two ``near`` vertices (the only ones a
        # patch between loop vertices could repeat)
        both = near[lo] & near[hi]
        is_boundary &= both
        ukeys = np.unique(lo[both] * nk + hi[both])
    del lo, hi
    if not is_boundary.any():
        empty = np.zeros(0, np.int64)
        no_cycles = np.zeros(1, np.int64), np.zeros(0, bool)
        return _Boundary(n, ukeys, empty, empty, empty, np.zeros((0, 3)), empty, *no_cycles)

    # the walk only turns around boundary vertices: keep the faces touching one
    on_boundary = np.zeros(n, bool)
    on_boundary[faces[is_boundary.any(axis=0)]] = True
    sel = np.flatnonzero(on_boundary[faces].any(axis=1))
    ms = len(sel)
    ds = directed_edges(faces[sel])  # local half-edge h = k * ms + j is edge k of face sel[j]
    b_he = np.flatnonzero(is_boundary[:, sel].ravel())  # same (k, face) order as topology.boundary_edges

    # twins: the unique half-edge running the other way, when this one is unique too
    he_twin = half_edge_twins(ds[:, 0] * nk + ds[:, 1], ds[:, 1] * nk + ds[:, 0])
    he_next = (np.arange(3 * ms, dtype=np.int64) + ms) % (3 * ms)
    he_bid = np.full(3 * ms, -1, dtype=np.int64)
    he_bid[b_he] = np.arange(len(b_he))

    b_from = ds[b_he, 0]
    b_to = ds[b_he, 1]
    b_face = sel[b_he % ms]
    f = faces[b_face]
    b_area = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])

    verts, local = np.unique(np.concatenate([b_from, b_to]), return_inverse=True)
    lf, lt = local[: len(b_he)].astype(np.int64), local[len(b_he) :].astype(np.int64)
    out_ids = np.argsort(lf, kind="stable").astype(np.int64)
    out_degree = np.bincount(lf, minlength=len(verts))
    out_ptr = np.concatenate([[0], np.cumsum(out_degree)]).astype(np.int64)
    # open chains (only where orientation conflicts unbalance a vertex) are walked first, from
    # their surplus ends, so that they do not swallow the closed loops they touch
    surplus = out_degree > np.bincount(lt, minlength=len(verts))
    start_order = np.argsort(~surplus[lf], kind="stable").astype(np.int64)
    seq, starts, closed = _walk_cycles(
        start_order, lf, lt, b_he.astype(np.int64), he_next, he_twin, he_bid, out_ptr, out_ids,
        np.ascontiguousarray(points[verts]), b_area,
    )
    return _Boundary(n, ukeys, b_from, b_to, b_face, b_area, seq, starts, closed)


def _check_inputs(points, normals, faces, unreached):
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
        normals = np.asarray(normals, dtype=np.float64)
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
    points, _, faces, _ = _check_inputs(points, None, faces, None)
    b = _boundary(points, faces)
    out = []
    for i in np.flatnonzero(b.cycle_closed):
        out.append(b.b_from[b.cycle_edges[b.cycle_starts[i] : b.cycle_starts[i + 1]]])
    return out


# --------------------------------------------------------------------------------------------
# planar geometry kernels
# --------------------------------------------------------------------------------------------


@numba.njit(**JIT_HELPER)
def _segments_touch(ax, ay, bx, by, cx, cy, dx, dy, tol):
    """Do the closed segments a-b and c-d share a point? (orientations below ``tol`` count as 0)"""
    if max(ax, bx) < min(cx, dx) or max(cx, dx) < min(ax, bx):
        return False
    if max(ay, by) < min(cy, dy) or max(cy, dy) < min(ay, by):
        return False
    d1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    d2 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
    d3 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
    d4 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
    d1 = 0.0 if abs(d1) < tol else d1
    d2 = 0.0 if abs(d2) < tol else d2
    d3 = 0.0 if abs(d3) < tol else d3
    d4 = 0.0 if abs(d4) < tol else d4
    if d1 * d2 > 0.0 or d3 * d4 > 0.0:
        return False
    if d1 == 0.0 and d2 == 0.0 and d3 == 0.0 and d4 == 0.0:
        # collinear: they touch only if their extents overlap along the line
        if abs(bx - ax) + abs(dx - cx) >= abs(by - ay) + abs(dy - cy):
            return not (max(ax, bx) <= min(cx, dx) or max(cx, dx) <= min(ax, bx))
        return not (max(ay, by) <= min(cy, dy) or max(cy, dy) <= min(ay, by))
    return True


@numba.njit(**JIT_KERNEL)
def _polygon_is_simple(p, tol):
    """True when no two non-adjacent edges of the closed polygon ``p`` (k, 2) touch or cross."""
    k = p.shape[0]
    for i in range(k):
        i1 = (i + 1) % k
        for j in range(i + 2, k):
            if i == 0 and j == k - 1:
                continue
            j1 = (j + 1) % k
            if _segments_touch(p[i, 0], p[i, 1], p[i1, 0], p[i1, 1], p[j, 0], p[j, 1], p[j1, 0], p[j1, 1], tol):
                return False
    return True


@numba.njit(**JIT_KERNEL)
def _polygons_touch(p, pid, q, qid, tol):
    """True when an edge of the closed polygon ``p`` touches an edge of ``q`` (both (k, 2)),
    except edges that share an end vertex (same id in ``pid`` and ``qid``) there."""
    for i in range(p.shape[0]):
        i1 = (i + 1) % p.shape[0]
        for j in range(q.shape[0]):
            j1 = (j + 1) % q.shape[0]
            if pid[i] == qid[j] or pid[i] == qid[j1] or pid[i1] == qid[j] or pid[i1] == qid[j1]:
                continue  # adjacent through a shared vertex: simplicity at that vertex is checked apart
            if _segments_touch(p[i, 0], p[i, 1], p[i1, 0], p[i1, 1], q[j, 0], q[j, 1], q[j1, 0], q[j1, 1], tol):
                return True
    return False


def _area2(p: np.ndarray) -> float:
    """Twice the signed area of the closed polygon ``p`` (k, 2); positive when counter-clockwise."""
    x, y = p[:, 0], p[:, 1]
    return float(x @ np.r_[y[1:], y[:1]] - np.r_[x[1:], x[:1]] @ y)


@numba.njit(**JIT_KERNEL)
def _points_in_polygon(q, p):
    """Crossing-number test of points ``q`` (s, 2) against the closed polygon ``p`` (k, 2)."""
    k = p.shape[0]
    out = np.zeros(q.shape[0], np.bool_)
    for s in range(q.shape[0]):
        x, y = q[s, 0], q[s, 1]
        inside = False
        for i in range(k):
            ax, ay = p[i, 0], p[i, 1]
            bx, by = p[(i + 1) % k, 0], p[(i + 1) % k, 1]
            if (ay > y) != (by > y):
                if x < ax + (y - ay) * (bx - ax) / (by - ay):
                    inside = not inside
        out[s] = inside
    return out


@numba.njit(**JIT_HELPER)
def _triangle_weight(p, i, m, j, k, nref, rim_normals, min_quality, rim_min_cos, shape_weight):
    """Cost of the patch triangle (j, m, i) of loop polygon ``p``; inf when it is unacceptable."""
    ax, ay, az = p[j, 0], p[j, 1], p[j, 2]
    ux, uy, uz = p[m, 0] - ax, p[m, 1] - ay, p[m, 2] - az
    vx, vy, vz = p[i, 0] - ax, p[i, 1] - ay, p[i, 2] - az
    wx, wy, wz = p[i, 0] - p[m, 0], p[i, 1] - p[m, 1], p[i, 2] - p[m, 2]
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    n2 = nx * nx + ny * ny + nz * nz
    l1 = ux * ux + uy * uy + uz * uz
    l2 = vx * vx + vy * vy + vz * vz
    l3 = wx * wx + wy * wy + wz * wz
    # squared sine of the smallest angle = |n|^2 / (product of the two longest squared edges)
    lmin = min(l1, min(l2, l3))
    longest = l1 * l2 * l3 / lmin if lmin > 0.0 else 0.0
    if longest <= 0.0 or n2 < min_quality * longest:
        return np.inf
    nlen = math.sqrt(n2)
    if nx * nref[0] + ny * nref[1] + nz * nref[2] <= 0.0:
        return np.inf
    # loop edges of this triangle: (i, i+1), (m, m+1) and the closing edge (k-1, 0)
    for e in (i if m == i + 1 else -1, m if j == m + 1 else -1, k - 1 if (i == 0 and j == k - 1) else -1):
        if e >= 0:
            r = rim_normals[e]
            if (nx * r[0] + ny * r[1] + nz * r[2]) < rim_min_cos * nlen:
                return np.inf
    return 0.5 * nlen + shape_weight * (l1 + l2 + l3)


@numba.njit(**JIT_KERNEL)
def _dp_triangulation(p, nref, rim_normals, forbidden, min_quality, rim_min_cos, shape_weight):
    """Minimum-area triangulation of the closed 3-D polygon ``p`` (k, 3).

    Triangles are emitted as (j, m, i) so they run against the loop; ``forbidden[i, j]`` bans
    the diagonal i-j. Returns a (k - 2, 3) array of polygon positions, or (0, 3) if no
    triangulation satisfies the constraints.
    """
    k = p.shape[0]
    cost = np.full((k, k), np.inf)
    best = np.full((k, k), -1, np.int64)
    for i in range(k - 1):
        cost[i, i + 1] = 0.0
    for gap in range(2, k):
        for i in range(k - gap):
            j = i + gap
            if gap < k - 1 and forbidden[i, j]:
                continue
            bc = np.inf
            bm = -1
            for m in range(i + 1, j):
                c = cost[i, m] + cost[m, j]
                if c == np.inf:
                    continue
                w = _triangle_weight(p, i, m, j, k, nref, rim_normals, min_quality, rim_min_cos, shape_weight)
                if c + w < bc:
                    bc = c + w
                    bm = m
            cost[i, j] = bc
            best[i, j] = bm
    if cost[0, k - 1] == np.inf:
        return np.zeros((0, 3), np.int64)
    tris = np.empty((k - 2, 3), np.int64)
    t = 0
    stack = np.empty((k, 2), np.int64)
    stack[0, 0] = 0
    stack[0, 1] = k - 1
    top = 1
    while top > 0:
        top -= 1
        i, j = stack[top, 0], stack[top, 1]
        if j - i < 2:
            continue
        m = best[i, j]
        tris[t, 0] = j
        tris[t, 1] = m
        tris[t, 2] = i
        t += 1
        stack[top, 0] = i
        stack[top, 1] = m
        stack[top + 1, 0] = m
        stack[top + 1, 1] = j
        top += 2
    return tris


@numba.njit(**JIT_KERNEL)
def _fill_batch(P, loop_vertices, loop_starts, loop_nref, rim_normals, edge_keys, n, added, min_quality, rim_min_cos, shape_weight, tris, ok):
    """Close loops by their minimum-area triangulation, one after the other.

    Loop ``l`` is ``loop_vertices[loop_starts[l]:loop_starts[l + 1]]`` (distinct vertices, the
    hole on the right of every edge) with the area vector ``loop_nref[l]`` of the faces around
    it and the unit normals ``rim_normals`` of the face across each loop edge. A patch may not
    use a diagonal that is already an edge of the mesh (``edge_keys``, sorted ``lo * n + hi``)
    or of an earlier patch (``added``, a hash table that accepted patches extend). Patch
    triangles face ``loop_nref``, are not degenerate and do not fold back over a loop edge, so
    every accepted patch is an oriented disk bordered by its loop that keeps the mesh an
    oriented manifold. Patch faces go to ``tris`` from row ``loop_starts[l] - 2 * l``;
    ``ok[l]`` says whether loop ``l`` was closed."""
    for l in range(loop_starts.shape[0] - 1):
        s0 = loop_starts[l]
        k = loop_starts[l + 1] - s0
        nref = loop_nref[l]
        p = np.empty((k, 3))
        for i in range(k):
            v = loop_vertices[s0 + i]
            p[i, 0] = P[v, 0]
            p[i, 1] = P[v, 1]
            p[i, 2] = P[v, 2]
        # any patch's area vector is the reversed loop's Newell vector: it must face nref too
        wx = 0.0
        wy = 0.0
        wz = 0.0
        for i in range(k):
            a = p[(k - i) % k]
            b = p[(2 * k - i - 1) % k]
            wx += a[1] * b[2] - a[2] * b[1]
            wy += a[2] * b[0] - a[0] * b[2]
            wz += a[0] * b[1] - a[1] * b[0]
        if wx * nref[0] + wy * nref[1] + wz * nref[2] <= 0.0:
            ok[l] = False
            continue
        forbidden = np.zeros((k, k), np.bool_)
        for i in range(k):
            vi = loop_vertices[s0 + i]
            for j in range(i + 2, k):
                if i == 0 and j == k - 1:
                    continue
                vj = loop_vertices[s0 + j]
                key = min(vi, vj) * n + max(vi, vj)
                forbidden[i, j] = key_in_sorted(edge_keys, key) or added[table_slot(added, key)] == key
        local = _dp_triangulation(p, nref, rim_normals[s0 : s0 + k], forbidden, min_quality, rim_min_cos, shape_weight)
        if local.shape[0] == 0:
            ok[l] = False
            continue
        ok[l] = True
        row = s0 - 2 * l
        for t in range(k - 2):
            for c in range(3):
                tris[row + t, c] = loop_vertices[s0 + local[t, c]]
            # interior edges (diagonals) of the patch: taken from now on
            for c in range(3):
                x = local[t, c]
                y = local[t, (c + 1) % 3]
                if (y - x) % k != 1 and (x - y) % k != 1:
                    vx = loop_vertices[s0 + x]
                    vy = loop_vertices[s0 + y]
                    key = min(vx, vy) * n + max(vx, vy)
                    added[table_slot(added, key)] = key


# --------------------------------------------------------------------------------------------
# filling
# --------------------------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays; for the small arrays of one loop several
    times faster than ``np.cross``, whose set-up dominates at that size."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _plane_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows e1, e2 with e1 x e2 = n (CCW in the plane = facing n)."""
    e1, e2 = _plane_bases(n[None, :])
    return np.concatenate([e1, e2])


def _plane_bases(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane basis of each unit row of ``n`` (r, 3): rows e1 (r, 3) and e2 (r, 3) with
    e1 x e2 = n, e1 in the plane of n and the x axis (the y axis where n is near x)."""
    a = np.zeros_like(n)
    x_ok = np.abs(n[:, 0]) < 0.9
    a[x_ok, 0] = 1.0
    a[~x_ok, 1] = 1.0
    e1 = _unit(a - (a * n).sum(axis=1)[:, None] * n)
    return e1, _cross(n, e1)


def _triangle_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a = points[tris[:, 0]]
    return _cross(points[tris[:, 1]] - a, points[tris[:, 2]] - a)


def _sin2_min_angle(points: np.ndarray, tris: np.ndarray, normals: np.ndarray) -> np.ndarray:
    p = points[tris]
    l2 = np.sort(((p - np.roll(p, -1, axis=1)) ** 2).sum(axis=2), axis=1)
    longest = l2[:, 1] * l2[:, 2]
    return np.divide((normals**2).sum(axis=1), longest, out=np.zeros(len(tris)), where=longest > 0)


class _Filler:
    """State shared by the loops of one :func:`fill_holes` call (internal)."""

    def __init__(self, points, normals, faces, boundary: _Boundary, unreached):
        self.points = points
        self.normals = normals
        self.b = boundary
        self.n = np.int64(max(len(points), 1))
        self.edge_keys = boundary.edge_keys
        self.added_edges: set[int] = set()
        self.min_quality = TOLERANCES.min_triangle_quality
        if unreached is not None:
            free = unreached.copy()
            free[faces.ravel()] = False  # a point some face uses is reached whatever the mask says
            self.free_idx = np.flatnonzero(free)
        else:
            self.free_idx = np.zeros(0, np.int64)
        self.taken = np.zeros(len(self.free_idx), bool)
        self.tree = cKDTree(points[self.free_idx]) if len(self.free_idx) else None
        # Surface lying inside a hole (a fragment, an island) has an outer rim: a loop running
        # against its faces. Index the vertices of such rims and of open chains, each with the
        # summed area vector of its boundary edges' faces.
        seq, starts = boundary.cycle_edges, boundary.cycle_starts
        lengths = np.diff(starts)
        if len(seq):
            pf, pt = points[boundary.b_from[seq]], points[boundary.b_to[seq]]
            newell = -np.add.reduceat(np.cross(pf, pt), starts[:-1], axis=0)  # of the reversed loops
            outer = (newell * np.add.reduceat(boundary.b_area[seq], starts[:-1], axis=0)).sum(axis=1) <= 0
            outer |= ~boundary.cycle_closed
        else:
            outer = np.zeros(0, bool)
        on_rim = np.repeat(outer, lengths)
        rim_edges = seq[on_rim]
        self.rim_from = boundary.b_from[rim_edges]
        self.rim_cycle = np.repeat(np.arange(len(lengths)), lengths)[on_rim]
        self.rim_idx, inv = np.unique(self.rim_from, return_inverse=True)
        self.rim_dir = np.zeros((len(self.rim_idx), 3))
        np.add.at(self.rim_dir, inv, boundary.b_area[rim_edges])
        self.rim_tree = cKDTree(points[self.rim_idx]) if len(self.rim_idx) else None

    # --- mesh edge index ---------------------------------------------------------------------

    def edges_exist(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        key = np.minimum(a, b) * self.n + np.maximum(a, b)
        if len(self.edge_keys):
            i = np.minimum(np.searchsorted(self.edge_keys, key), len(self.edge_keys) - 1)
            hit = self.edge_keys[i] == key
        else:
            hit = np.zeros(len(key), bool)
        if self.added_edges:
            hit |= np.fromiter((x in self.added_edges for x in key.tolist()), bool, len(key))
        return hit

    def accept(self, tris: np.ndarray, cand_pos: np.ndarray) -> None:
        d = directed_edges(tris)
        self.added_edges.update((np.minimum(d[:, 0], d[:, 1]) * self.n + np.maximum(d[:, 0], d[:, 1])).tolist())
        self.taken[cand_pos] = True

    # --- patch checks ------------------------------------------------------------------------

    def patch_problem(self, tris, e_from, e_to, nref, rim_normals, n_islands=0) -> str | None:
        """Why ``tris`` is not an oriented disk with ``n_islands`` holes, bordered exactly by the
        reversed loop edges ``e_from -> e_to``, that fits the mesh; None when it is."""
        if len(tris) == 0:
            return "empty patch"
        tn = _triangle_normals(self.points, tris)
        if (_sin2_min_angle(self.points, tris, tn) < self.min_quality).any():
            return "degenerate triangle"
        if (tn @ nref <= 0).any():
            return "triangle facing away from the loop normal"
        n = self.n
        d = directed_edges(tris)
        dkey = d[:, 0] * n + d[:, 1]
        ukey, uinv, ucount = np.unique(np.minimum(d[:, 0], d[:, 1]) * n + np.maximum(d[:, 0], d[:, 1]),
                                       return_inverse=True, return_counts=True)
        if len(np.unique(dkey)) != len(dkey) or (ucount > 2).any():
            return "patch not an oriented manifold"
        rev = e_to * n + e_from
        border = dkey[ucount[uinv] == 1]
        if len(border) != len(rev) or not np.array_equal(np.sort(border), np.sort(rev)):
            return "patch border is not the loop"
        if len(np.unique(tris)) - len(ukey) + len(tris) != 1 - n_islands:  # Euler characteristic
            return "patch not a disk"
        inner = ukey[ucount == 2]
        if self.edges_exist(inner // n, inner % n).any():
            return "patch edge already in the mesh"
        # no fold-back onto the face across each loop edge
        order = np.argsort(dkey)
        face_of_rev = order[np.searchsorted(dkey[order], rev)] % len(tris)
        cos = (_unit(tn[face_of_rev]) * rim_normals).sum(axis=1)
        if (cos < RIM_MIN_COS).any():
            return "patch folds back onto a neighbouring face"
        return None

    # --- what lies inside a loop ---------------------------------------------------------------

    def _near_plane(self, tree, idx, loop, centre, radius, n):
        """Positions in ``idx`` of the points near the loop's plane and sphere, loop excluded."""
        near = np.asarray(
            tree.query_ball_point(centre, radius * math.hypot(1.0, PLANE_DISTANCE_FACTOR), return_sorted=True),
            dtype=np.int64,
        )
        near = near[~np.isin(idx[near], loop)]
        return near[np.abs((self.points[idx[near]] - centre) @ n) <= PLANE_DISTANCE_FACTOR * radius]

    def candidates(self, loop, centre, radius, n, basis, poly2):
        """Free unreached points inside the projected loop and near its plane."""
        if self.tree is None:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        near = self._near_plane(self.tree, self.free_idx, loop, centre, radius, n)
        near = near[~self.taken[near]]
        if self.normals is not None:
            near = near[self.normals[self.free_idx[near]] @ n > 0]  # not the far side of a thin part
        q2 = (self.points[self.free_idx[near]] - centre) @ basis.T
        inside = _points_in_polygon(q2, poly2)
        return near[inside], q2[inside]

    def islands(self, loop, centre, radius, n, basis, poly2, tol):
        """Outer rims of surface lying inside the projected loop, near its plane and facing its
        way: a list of (cycle id, vertices (k,), 2-D polygon (k, 2)), or None when such a rim is
        only partly inside, shares more than one vertex with the loop or touches another rim
        (the loop cannot be patched)."""
        if self.rim_tree is None:
            return []
        near = self._near_plane(self.rim_tree, self.rim_idx, loop, centre, radius, n)
        near = near[self.rim_dir[near] @ n > 0]
        hit = near[_points_in_polygon((self.points[self.rim_idx[near]] - centre) @ basis.T, poly2)]
        out = []
        b = self.b
        for c in np.unique(self.rim_cycle[np.isin(self.rim_from, self.rim_idx[hit])]).tolist():
            if not b.cycle_closed[c]:
                return None
            v = b.b_from[b.cycle_edges[b.cycle_starts[c] : b.cycle_starts[c + 1]]]
            x = self.points[v] - centre
            q = x @ basis.T
            shared = np.isin(v, loop)  # an island may hang on the loop by one vertex
            if shared.sum() > 1 or any(np.isin(v, o[1]).any() for o in out):
                return None
            if (np.abs(x @ n) > PLANE_DISTANCE_FACTOR * radius).any():
                return None
            if not _points_in_polygon(q[~shared], poly2).all():
                return None
            if _area2(q) <= 0 or not _polygon_is_simple(q, tol) or _polygons_touch(q, v, poly2, loop, tol):
                return None
            if any(_polygons_touch(q, v, o[2], o[1], tol) for o in out):
                return None
            out.append((c, v, q))
        return out

    # --- one loop ------------------------------------------------------------------------------

    def delaunay_patch(self, ids, pts2, poly2, island_polys, cand_pos, q2):
        """Triangles of the Delaunay triangulation of the loop (and island) vertices ``ids`` at
        ``pts2`` plus candidates, inside the loop and outside the islands; None if qhull fails."""
        ids, first = np.unique(ids, return_index=True)  # a vertex shared with an island once
        pts = np.concatenate([pts2[first], q2])
        try:
            simplices = Delaunay(pts).simplices
        except (QhullError, ValueError):
            return None
        cen = pts[simplices].mean(axis=1)
        keep = _points_in_polygon(cen, poly2)
        for isl in island_polys:
            keep &= ~_points_in_polygon(cen, isl)
        s = simplices[keep]
        a, b, c = pts[s[:, 0]], pts[s[:, 1]], pts[s[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        s = np.where((cross < 0)[:, None], s[:, [0, 2, 1]], s)  # CCW in the plane = facing the normal
        return np.concatenate([ids, self.free_idx[cand_pos]])[s]

    def fill(self, loop, nref, rim_normals):
        """Patch one loop: (triangles (t, 3), candidate positions used, island cycle ids closed
        with it), or the reason why it stays open."""
        p = self.points[loop]
        k = len(loop)
        nref_len = np.linalg.norm(nref)
        if nref_len == 0:
            return "no loop normal"
        nref = nref / nref_len
        # any patch's total area vector is the loop's Newell vector: it must face nref too
        rp = p[::-1]
        if _cross(rp, np.r_[rp[1:], rp[:1]]).sum(axis=0) @ nref <= 0:
            return "loop runs against its faces (outer rim or fold)"
        centre = p.mean(axis=0)
        radius = float(np.linalg.norm(p - centre, axis=1).max())
        d = p - centre
        _, vec = np.linalg.eigh(d.T @ d)  # the scatter matrix: same eigenvectors as the covariance
        n_pca = vec[:, 0] if vec[:, 0] @ nref >= 0 else -vec[:, 0]
        tol = 1e-12 * radius * radius
        plane = None
        for n in [n_pca] if abs(n_pca @ nref) > 0.999 else [n_pca, nref]:
            basis = _plane_basis(n)
            poly2 = (p - centre) @ basis.T
            # the loop must run clockwise (hole on its right) and not overlap itself
            if _area2(poly2) < 0 and _polygon_is_simple(poly2, tol):
                plane = n, basis, poly2
                break
        if plane is None:  # no simple projection: the island test still needs one
            n, basis = nref, _plane_basis(nref)
            poly2 = (p - centre) @ basis.T
        else:
            n, basis, poly2 = plane
        islands = self.islands(loop, centre, radius, n, basis, poly2, tol)
        if islands is None or (islands and plane is None):
            return "other surface inside the loop"
        e_from = np.concatenate([loop] + [v for _, v, _ in islands])
        e_to = np.concatenate([np.roll(loop, -1)] + [np.roll(v, -1) for _, v, _ in islands])
        rims = np.concatenate([rim_normals] + [_unit(self._rim_area(c)) for c, _, _ in islands])
        problem = "projected loop not simple"
        if plane is not None:
            island_polys = [q for _, _, q in islands]
            cand_pos, q2 = self.candidates(loop, centre, radius, n, basis, poly2)
            for q in island_polys:  # points covered by an island are not in the hole
                outside = ~_points_in_polygon(q2, q)
                cand_pos, q2 = cand_pos[outside], q2[outside]
            attempts = [(cand_pos, q2)]
            if len(cand_pos):
                # points inside an edge's diametral circle can keep Delaunay from using that edge
                a, b = poly2[None, :, :], np.roll(poly2, -1, axis=0)[None, :, :]
                enc = (((a - q2[:, None, :]) * (b - q2[:, None, :])).sum(axis=2) < 0).any(axis=1)
                if enc.any() and not enc.all():
                    attempts.append((cand_pos[~enc], q2[~enc]))
                attempts.append((cand_pos[:0], q2[:0]))
            pts2 = np.concatenate([poly2] + island_polys)
            for cp, q in attempts:
                tris = self.delaunay_patch(e_from, pts2, poly2, island_polys, cp, q)
                if tris is None:
                    problem = "Delaunay failed"
                else:
                    problem = self.patch_problem(tris, e_from, e_to, nref, rims, len(islands))
                if problem is None:
                    used = np.isin(self.free_idx[cp], tris)
                    return tris, cp[used], [c for c, _, _ in islands]
        if islands:
            return f"Delaunay: {problem}; the fallback cannot keep the surface inside the loop"
        if k > MAX_DP_EDGES:
            return f"Delaunay: {problem}; too long for the minimum-area triangulation"
        ii, jj = np.triu_indices(k, 2)
        keep = ~((ii == 0) & (jj == k - 1))
        ii, jj = ii[keep], jj[keep]
        forbidden = np.zeros((k, k), dtype=np.bool_)
        forbidden[ii, jj] = self.edges_exist(loop[ii], loop[jj])
        local = _dp_triangulation(
            np.ascontiguousarray(p), nref, np.ascontiguousarray(rim_normals), forbidden,
            self.min_quality, RIM_MIN_COS, SHAPE_WEIGHT,
        )
        if len(local) == 0:
            return f"Delaunay: {problem}; no minimum-area triangulation within the constraints"
        tris = loop[local]
        dp_problem = self.patch_problem(tris, e_from, e_to, nref, rim_normals)
        if dp_problem is not None:
            return f"Delaunay: {problem}; minimum-area triangulation: {dp_problem}"
        return tris, np.zeros(0, np.int64), []

    def _rim_area(self, c: int) -> np.ndarray:
        return self.b.b_area[self.b.cycle_edges[self.b.cycle_starts[c] : self.b.cycle_starts[c + 1]]]


def _fill_triangles(points, b: _Boundary, edges: np.ndarray, filler: _Filler) -> np.ndarray:
    """Vectorized test of the three-edge loops ``edges`` (t, 3): True where the single
    reversed triangle closes the loop."""
    loop = b.b_from[edges]
    tris = loop[:, [0, 2, 1]]
    tn = _triangle_normals(points, tris)
    nref = b.b_area[edges].sum(axis=1)
    ok = (np.einsum("ij,ij->i", tn, nref) > 0) & (_sin2_min_angle(points, tris, tn) >= filler.min_quality)
    rim = _unit(b.b_area[edges])
    ok &= (np.einsum("ij,ikj->ik", _unit(tn), rim) >= RIM_MIN_COS).all(axis=1)
    return ok


def _loop_edges(b: _Boundary, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The boundary edges of the cycles ``ids`` (k,), one run per cycle: edge ids (e,), run
    offsets (k + 1,) and the position in ``ids`` of each edge's cycle (e,)."""
    starts, sizes = b.cycle_starts[ids], np.diff(b.cycle_starts)[ids]
    pos = np.repeat(starts - np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes) + np.arange(sizes.sum())
    return b.cycle_edges[pos], np.concatenate([[0], np.cumsum(sizes)]), np.repeat(np.arange(len(ids)), sizes)


def _run_against_faces(points: np.ndarray, b: _Boundary, ids: np.ndarray) -> np.ndarray:
    """(k,) bool: which cycles ``ids`` run against their faces (a fragment's outer rim, a
    fold): any patch's area vector is the reversed loop's Newell vector, and it does not
    face the loop's faces. Cycles whose faces give no normal are not judged here."""
    edges, offsets, loop_of = _loop_edges(b, ids)
    pf, pt = points[b.b_from[edges]], points[b.b_to[edges]]
    centre = np.add.reduceat(pf, offsets[:-1], axis=0) / np.diff(offsets)[:, None]
    newell = np.add.reduceat(_cross(pf - centre[loop_of], pt - centre[loop_of]), offsets[:-1], axis=0)
    nref = np.add.reduceat(b.b_area[edges], offsets[:-1], axis=0)
    return ((newell * nref).sum(axis=1) >= 0) & nref.any(axis=1)


def _fill_simple_loops(
    points, b: _Boundary, candidates: np.ndarray, filler: _Filler, insert_later: bool = False
) -> tuple[np.ndarray, list]:
    """Close, in compiled code, the candidate loops that need nothing but their own vertices:
    no repeated vertex, and no unreached point (unless ``insert_later``: the caller inserts
    them into the patches) or fragment rim near them (those go through :meth:`_Filler.fill`,
    which can insert points and join fragments).

    Returns the loop ids tried and, for each, its patch (t, 3) or None when none fits; the
    accepted patches' edges are registered with ``filler``."""
    ids = np.flatnonzero(candidates)
    if len(ids) == 0:
        return ids, []
    edges, offsets, loop_of = _loop_edges(b, ids)
    sizes = np.diff(offsets)
    verts = b.b_from[edges]
    # repeated vertices: a loop touching itself is no polygon
    order = np.lexsort((verts, loop_of))
    same = (verts[order][1:] == verts[order][:-1]) & (loop_of[order][1:] == loop_of[order][:-1])
    simple = np.ones(len(ids), bool)
    simple[loop_of[order][1:][same]] = False
    p = points[verts]
    centre = np.add.reduceat(p, offsets[:-1], axis=0) / sizes[:, None]
    radius = np.sqrt(np.maximum.reduceat(((p - centre[loop_of]) ** 2).sum(axis=1), offsets[:-1]))
    reach = radius * math.hypot(1.0, PLANE_DISTANCE_FACTOR)
    if filler.tree is not None and not insert_later:
        simple &= filler.tree.query_ball_point(centre, reach, return_length=True) == 0
    if filler.rim_tree is not None:
        simple &= ~_rims_inside(points, filler, verts, offsets, loop_of, centre, radius, reach, b.b_area[edges])
    ids, keep = ids[simple], np.repeat(simple, sizes)
    sizes = sizes[simple]
    if len(ids) == 0:
        return ids, []
    verts, edges = verts[keep], edges[keep]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    nref = np.add.reduceat(b.b_area[edges], offsets[:-1], axis=0)
    rim = _unit(b.b_area[edges])
    n = np.int64(max(len(points), 1))
    n_inner = int((sizes - 3).sum())
    added = np.full(1 << max(4, int(math.ceil(math.log2(4 * n_inner + 16)))), -1, np.int64)
    tris = np.empty((int((sizes - 2).sum()), 3), np.int64)
    ok = np.zeros(len(ids), np.bool_)
    _fill_batch(
        np.ascontiguousarray(points), verts.astype(np.int64), offsets, np.ascontiguousarray(nref), np.ascontiguousarray(rim),
        filler.edge_keys, n, added, filler.min_quality, RIM_MIN_COS, SHAPE_WEIGHT, tris, ok,
    )
    tri_offsets = offsets - 2 * np.arange(len(offsets))
    out = [tris[tri_offsets[j] : tri_offsets[j + 1]] if ok[j] else None for j in range(len(ids))]
    accepted = [t for t in out if t is not None]
    if accepted:
        filler.accept(np.concatenate(accepted), np.zeros(0, np.int64))
    return ids, out


#: rim vertices looked at around a loop of the compiled batch; a loop with more within
#: reach goes through :meth:`_Filler.fill`
BATCH_RIM_NEIGHBOURS = 16


def _rims_inside(points, filler: _Filler, verts, offsets, loop_of, centre, radius, reach, edge_area) -> np.ndarray:
    """(l,) bool: which loops (vertices ``verts`` in runs at ``offsets``) may hold surface
    inside them: a vertex of another loop's outer rim near the loop's plane, facing its
    way and inside the loop projected along its normal (what :meth:`_Filler.islands`
    looks for). The others need nothing but their own vertices."""
    n_loops = len(offsets) - 1
    own = np.add.reduceat(np.isin(verts, filler.rim_idx), offsets[:-1])
    maybe = np.flatnonzero(filler.rim_tree.query_ball_point(centre, reach, return_length=True) > own)
    out = np.zeros(n_loops, bool)
    if len(maybe) == 0:
        return out
    k = min(BATCH_RIM_NEIGHBOURS, len(filler.rim_idx))
    dist, pos = filler.rim_tree.query(centre[maybe], k=k, distance_upper_bound=float(reach[maybe].max()))
    dist, pos = dist.reshape(len(maybe), k), pos.reshape(len(maybe), k)
    within = dist <= reach[maybe][:, None]
    # more rim vertices within reach than were looked at: left to the general filler
    out[maybe[within[:, -1]]] = True
    hit_loop = np.broadcast_to(maybe[:, None], pos.shape)[within]
    hit_rim = pos[within]
    hit = filler.rim_idx[hit_rim]
    nk = np.int64(max(len(points), 1))
    # a loop's own vertices are not inside it
    foreign = ~np.isin(hit_loop * nk + hit, loop_of * nk + verts)
    normal = _unit(np.add.reduceat(edge_area, offsets[:-1], axis=0))
    x = points[hit] - centre[hit_loop]
    m = normal[hit_loop]
    foreign &= np.abs((x * m).sum(axis=1)) <= PLANE_DISTANCE_FACTOR * radius[hit_loop]
    foreign &= (filler.rim_dir[hit_rim] * m).sum(axis=1) > 0
    hit_loop, x = hit_loop[foreign], x[foreign]
    if len(hit_loop) == 0:
        return out
    # crossing-number test of each (point, loop) pair against its loop's edges, in the
    # plane of the loop's normal
    sizes = np.diff(offsets)
    pair = np.repeat(np.arange(len(hit_loop)), sizes[hit_loop])
    lp = hit_loop[pair]
    corner = np.arange(len(pair)) - np.repeat(np.cumsum(sizes[hit_loop]) - sizes[hit_loop], sizes[hit_loop])
    a_v = verts[offsets[lp] + corner]
    b_v = verts[offsets[lp] + (corner + 1) % sizes[lp]]
    e1, e2 = _plane_bases(normal[lp])
    qa, qb, qp = points[a_v] - centre[lp], points[b_v] - centre[lp], x[pair]
    ax, ay = (qa * e1).sum(axis=1), (qa * e2).sum(axis=1)
    bx, by = (qb * e1).sum(axis=1), (qb * e2).sum(axis=1)
    px, py = (qp * e1).sum(axis=1), (qp * e2).sum(axis=1)
    spans = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = ax + (py - ay) * (bx - ax) / (by - ay)
    crossings = np.bincount(pair[spans & (px < cross_x)], minlength=len(hit_loop))
    out[hit_loop[crossings % 2 == 1]] = True
    return out


def _loops_holding(b: _Boundary, keys: np.ndarray) -> np.ndarray:
    """(n_cycles,) bool: which cycles of ``b`` hold one of the directed boundary edges ``keys``
    (sorted ``from * n + to``)."""
    n = np.int64(max(b.n_vertices, 1))
    seq, starts = b.cycle_edges, b.cycle_starts
    sizes = np.diff(starts)
    hit = np.isin(b.b_from[seq] * n + b.b_to[seq], keys)
    has = np.zeros(len(sizes), bool)
    nz = sizes > 0
    has[nz] = np.add.reduceat(hit, starts[:-1][nz]) > 0
    return has


def _loop_widths(points: np.ndarray, b: _Boundary) -> np.ndarray:
    """(n_cycles,) float64: twice the area over the perimeter of each boundary cycle (its
    radius for a round hole, its width for a long crack)."""
    seq, starts = b.cycle_edges, b.cycle_starts
    sizes = np.diff(starts)
    out = np.zeros(len(sizes))
    nz = sizes > 0
    if not nz.any():
        return out
    pf, pt = points[b.b_from[seq]], points[b.b_to[seq]]
    area = 0.5 * np.linalg.norm(np.add.reduceat(np.cross(pf, pt), starts[:-1][nz], axis=0), axis=1)
    perimeter = np.add.reduceat(np.linalg.norm(pt - pf, axis=1), starts[:-1][nz])
    out[nz] = 2.0 * area / np.maximum(perimeter, 1e-300)
    return out


def _fill_round(
    points, normals, faces, unreached, max_hole_edges, required_edges=None, excluded_edges=None, insert_later=False,
    max_width=None, near=None,
):
    """One filling round over the closed loops of ``faces``.

    With ``required_edges`` (sorted directed-edge keys ``from * n + to``), only loops holding
    one of those boundary half-edges are attempted; with ``excluded_edges``, no loop holding one
    of those is. Returns the boundary, the patches by loop id, the loop ids closed as fragments
    inside a patch, the loops left open (id -> reason), the points inserted and the eligibility
    mask. ``near``: as for :func:`_boundary`."""
    b = _boundary(points, faces, near)
    starts = b.cycle_starts
    sizes = np.diff(starts)
    closed = b.cycle_closed
    eligible = closed & (sizes >= 3) & (sizes <= max_hole_edges)
    if max_width is not None and eligible.any():
        eligible &= _loop_widths(points, b) <= max_width
    if required_edges is not None and eligible.any():
        eligible &= _loops_holding(b, required_edges)
    if excluded_edges is not None and len(excluded_edges) and eligible.any():
        eligible &= ~_loops_holding(b, excluded_edges)
    patches: dict[int, np.ndarray] = {}
    failed: dict[int, str] = {}
    joined: set[int] = set()  # outer rims of fragments inside a hole, closed by that hole's patch
    points_added = 0
    filler = _Filler(points, normals, faces, b, unreached) if eligible.any() else None
    if filler is None:
        return b, patches, joined, failed, points_added, eligible

    # three-edge loops without unreached points nearby: one triangle each, tested at once
    tri_ids = np.flatnonzero(eligible & (sizes == 3))
    handled: set[int] = set()
    if len(tri_ids):
        e3 = b.cycle_edges[starts[tri_ids][:, None] + np.arange(3)]
        if filler.tree is not None and not insert_later:
            v = points[b.b_from[e3]]
            c = v.mean(axis=1)
            r = np.linalg.norm(v - c[:, None, :], axis=2).max(axis=1)
            near = filler.tree.query_ball_point(c, r * math.hypot(1.0, PLANE_DISTANCE_FACTOR), return_length=True)
            simple = near == 0
            tri_ids, e3 = tri_ids[simple], e3[simple]
        ok = _fill_triangles(points, b, e3, filler)
        loops3 = b.b_from[e3]
        for i, loop in zip(tri_ids[ok].tolist(), loops3[ok]):
            patches[i] = loop[None, [0, 2, 1]]
        for i in tri_ids[~ok].tolist():
            failed[i] = "its triangle faces away or folds back"
        handled = set(tri_ids.tolist())
    # fragments' outer rims (most loops of a scan with many fragments): refused at once
    longer = np.flatnonzero(eligible & (sizes >= 4))
    against = longer[_run_against_faces(points, b, longer)] if len(longer) else longer
    for i in against.tolist():
        failed[i] = "loop runs against its faces (outer rim or fold)"
    handled.update(against.tolist())
    in_batch = eligible & (sizes >= 4) & (sizes <= BATCH_MAX_EDGES)
    in_batch[against] = False
    batch_ids, batch_tris = _fill_simple_loops(points, b, in_batch, filler, insert_later)
    for i, tris in zip(batch_ids.tolist(), batch_tris):
        if tris is None:
            failed[i] = "no minimum-area triangulation within the constraints"
        else:
            patches[i] = tris
    handled.update(batch_ids.tolist())
    for i in np.flatnonzero(eligible).tolist():
        if i in handled:
            continue
        e = b.cycle_edges[starts[i] : starts[i + 1]]
        loop = b.b_from[e]
        nref = b.b_area[e].sum(axis=0)
        if not nref.any() and normals is not None:
            nref = normals[loop].sum(axis=0)  # zero-area faces around the loop
        result = filler.fill(loop, nref, _unit(b.b_area[e]))
        if isinstance(result, str):
            failed[i] = result
            continue
        tris, used, islands = result
        filler.accept(tris, used)
        points_added += len(used)
        patches[i] = tris
        handled.update(islands)
        joined.update(islands)
    for i in joined:
        failed.pop(i, None)
    return b, patches, joined, failed, points_added, eligible


def _flaps(b: _Boundary, loop_ids, removable: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces hanging into the given loops by a vertex of their own: two consecutive loop edges
    a -> tip -> c belong to one face (the tip has no other face). Such a flap usually lies
    folded over the hole; without it the loop runs a -> c and is one edge shorter.

    Returns the flap face ids and their ``a`` and ``c`` vertices (first occurrence per face)."""
    fid, fa, fc = [], [], []
    for i in loop_ids:
        e = b.cycle_edges[b.cycle_starts[i] : b.cycle_starts[i + 1]]
        if len(e) < 4:  # a shorter loop would not stay a loop
            continue
        f = b.b_face[e]
        prev = np.roll(e, 1)
        hit = f == b.b_face[prev]
        fid.append(f[hit])
        fa.append(b.b_from[prev[hit]])
        fc.append(b.b_to[e[hit]])
    if not fid:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    fid, fa, fc = np.concatenate(fid), np.concatenate(fa), np.concatenate(fc)
    fid, first = np.unique(fid, return_index=True)
    fa, fc = fa[first], fc[first]
    if removable is not None:
        ok = removable[fid]
        fid, fa, fc = fid[ok], fa[ok], fc[ok]
    return fid, fa, fc


def _replacement_keeps_manifold(faces, removed, kept_patches, patches, n: int) -> bool:
    """Whether removing the rows ``removed`` of ``faces`` and adding ``patches`` (beside the
    ``kept_patches`` already added) leaves an oriented manifold. Only faces around the changed
    vertices can break: those are checked, not the whole mesh."""
    keep = np.ones(len(faces), bool)
    keep[removed] = False
    touched = vertex_mask(n, faces[removed], *patches)
    around = [faces[keep & touched[faces].any(axis=1)]] + [t[touched[t].any(axis=1)] for t in kept_patches]
    around = np.concatenate(around)
    return _is_oriented_manifold(np.concatenate([around] + list(patches)), n)


def _is_oriented_manifold(faces: np.ndarray, n: int) -> bool:
    d = directed_edges(faces)
    nk = np.int64(max(n, 1))
    dkey = d[:, 0] * nk + d[:, 1]
    ukey = np.minimum(d[:, 0], d[:, 1]) * nk + np.maximum(d[:, 0], d[:, 1])
    _, counts = np.unique(ukey, return_counts=True)
    return len(np.unique(dkey)) == len(dkey) and bool((counts <= 2).all())


#: a loop opened up by removing the faces around a stubborn hole may have up to this many
#: times ``max_hole_edges`` edges
RING_GROWTH = 3
#: rounds of opening up stubborn loops (a loop whose faces around it are folded may need two)
RING_ROUNDS = 2
#: rings of faces around the boundary that hole filling can look at: the first round's
#: faces touch a boundary vertex; the flap round's reach one ring further, and each round of
#: opening up one more beyond the faces it can remove (see :func:`_within_a_ring`)
LOCAL_RINGS = RING_ROUNDS + 2


def _rows_within_rings(near: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """(r,) int64 sorted: the rows of ``faces`` (m, 3) with a vertex at most ``rings - 1``
    edges from ``near`` ((n,) bool)."""
    reach = near
    for _ in range(rings - 1):
        reach = reach | vertex_mask(len(near), faces[faces_touching(reach, faces)])
    return np.flatnonzero(faces_touching(reach, faces))


def _with_enclosed_faces(faces, ring_ids, owner, removable, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ring faces ``ring_ids`` (with their loop ``owner``) and the faces they enclose:
    a face whose three edges are all edges of ring faces (a loop folded around it by noise)
    would be left as an island in the opened loop, which no patch can take. It goes with
    the ring across its first edge."""
    nk = np.int64(max(n, 1))
    rf = faces[ring_ids].astype(np.int64)
    d = directed_edges(rf)
    keys = np.minimum(d[:, 0], d[:, 1]) * nk + np.maximum(d[:, 0], d[:, 1])
    cand = np.flatnonzero(vertex_mask(n, rf)[faces].all(axis=1))
    on_ring = np.zeros(len(faces), bool)
    on_ring[ring_ids] = True
    cand = cand[~on_ring[cand]]
    if removable is not None:
        cand = cand[removable[cand]]
    if len(cand) == 0:
        return ring_ids, owner
    dc = directed_edges(faces[cand])
    ck = np.minimum(dc[:, 0], dc[:, 1]) * nk + np.maximum(dc[:, 0], dc[:, 1])
    order = np.argsort(keys, kind="stable")
    pos = np.minimum(np.searchsorted(keys[order], ck), len(order) - 1)
    found = keys[order][pos] == ck
    edge_owner = np.where(found, np.tile(owner, 3)[order[pos]], -1).reshape(3, len(cand))
    enclosed = (edge_owner >= 0).all(axis=0)
    if not enclosed.any():
        return ring_ids, owner
    return np.concatenate([ring_ids, cand[enclosed]]), np.concatenate([owner, edge_owner[0][enclosed]])


def _ring_round(
    points, normals, faces, removable, unreached, max_hole_edges, max_width=None, near=None, patch_faces=None,
    keep_points=True,
):
    """Close small loops that no patch fits as they are (a diagonal the patch needs is already
    an edge elsewhere, a loop pinched or folded by noise) by opening them up: the faces around
    the loop's vertices are removed, and the larger loop left is filled with the loop's former
    vertices as points inside it. Loops that share a vertex or a face around them are opened
    together. Faces around a loop go only if every loop opened by removing them gets a patch;
    a loop merged by the removal with a loop that was too large (a real opening) is never
    filled.

    Returns
    -------
    removed : (r,) int64
        Rows of ``faces`` removed.
    removed_label : (r,) int64
        For each, which of ``patches`` replaces it.
    patches : list of (t, 3) int64

    ``near``: as for :func:`_boundary`. With it, ``faces`` need only hold the faces within
    one ring of ``near`` (:func:`_within_a_ring`), and ``unreached`` must be exact.
    ``patch_faces``: (m,) bool, the faces of patches made earlier (removable too). With
    ``keep_points``, loops opened together or through such faces are opened only if every
    point their faces used stays used (without, the points left out are inserted afterwards).
    """
    empty = np.zeros(0, np.int64)
    n = len(points)
    nk = np.int64(max(n, 1))
    b = _boundary(points, faces, near)
    sizes = np.diff(b.cycle_starts)
    small = b.cycle_closed & (sizes >= 3) & (sizes <= max_hole_edges)
    if max_width is not None and small.any():
        small &= _loop_widths(points, b) <= max_width
    if not small.any():
        return empty, empty, []
    loop_of_edge = np.repeat(np.arange(len(sizes)), sizes)
    on_small = small[loop_of_edge]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # each vertex of a small loop, labelled with its loop
    label = np.full(n, -1, np.int64)
    v, lid = b.b_from[b.cycle_edges[on_small]], loop_of_edge[on_small]
    first = np.full(n, -1, np.int64)
    first[v[::-1]] = lid[::-1]
    label[v] = lid
    # only faces at a loop vertex can be on a ring (all of them lie at ``near`` vertices)
    rows = np.flatnonzero((label[faces] != -1).any(axis=1)) if near is None else np.flatnonzero(faces_touching(near, faces))
    corner = label[faces[rows]]
    # loops that share a vertex or a face of their rings (pinched by noise) are opened
    # together: their vertices are labelled with the first loop of the group
    pa = np.concatenate([first[v], corner[:, 0], corner[:, 0], corner[:, 1]])
    pb = np.concatenate([lid, corner[:, 1], corner[:, 2], corner[:, 2]])
    pair = (pa >= 0) & (pb >= 0) & (pa != pb)
    merges = np.zeros(len(sizes), bool)  # (the groups of more than one loop)
    if pair.any():
        n_loops = len(sizes)
        _, group = connected_components(
            coo_matrix((np.ones(int(pair.sum())), (pa[pair], pb[pair])), shape=(n_loops, n_loops)), directed=False
        )
        lead = np.full(group.max() + 1, n_loops, np.int64)
        np.minimum.at(lead, group, np.arange(n_loops))
        merges[lead[group[pa[pair]]]] = True
        label[v] = lead[group[lid]]
        corner = label[faces[rows]]
    ring = (corner >= 0).any(axis=1)
    owner = np.where(ring, corner.max(axis=1), -1)
    # a face that must stay: skip the loops involved
    bad_face = np.zeros(len(rows), bool)
    if removable is not None:
        bad_face |= ring & ~removable[rows]
    bad_loop = np.zeros(len(sizes), bool)
    bad_loop[corner[bad_face][corner[bad_face] >= 0]] = True
    ring &= ~bad_loop[np.maximum(owner, 0)]
    if not ring.any():
        return empty, empty, []
    ring_local = np.flatnonzero(ring)
    ring_ids = rows[ring_local]
    owner = owner[ring_local]  # the loop of each ring face
    ring_ids, owner = _with_enclosed_faces(faces, ring_ids, owner, removable, n)
    rf = faces[ring_ids]
    d = directed_edges(rf)
    reversed_keys = d[:, 1] * nk + d[:, 0]
    ring_loop = np.tile(owner, 3)
    required = np.unique(reversed_keys)
    # boundary edges of loops too large to fill: a merged loop holding one is left alone
    large = b.cycle_closed & (sizes >= 3) & ~small
    excluded = np.unique((b.b_from * nk + b.b_to)[b.cycle_edges[large[loop_of_edge]]])
    keep = np.ones(len(faces), bool)
    keep[ring_ids] = False
    rest = faces[keep]
    # the ring's vertices that no face keeps join the unreached points (``faces`` may be
    # only the mesh around the loops: points beyond it are not unused for that)
    freed = vertex_mask(n, rf) & ~vertex_mask(n, rest[faces_touching(vertex_mask(n, rf), rest)])
    unreached2 = freed if unreached is None else (unreached | freed)
    near_rest = None
    if near is not None:
        near_rest = near.copy()
        near_rest[rf.ravel()] = True
    b2, patches2, joined2, _, _, _ = _fill_round(
        points, normals, rest, unreached2, RING_GROWTH * max_hole_edges, required_edges=required, excluded_edges=excluded,
        near=near_rest,
    )
    if not patches2 or len(b2.cycle_edges) == 0:
        return empty, empty, []
    # which opened loop each ring edge now borders; a small loop's ring goes if all its opened loops closed
    seq2 = b2.cycle_edges
    opened_key = (b2.b_from[seq2] * nk + b2.b_to[seq2])
    opened_loop = np.repeat(np.arange(len(b2.cycle_starts) - 1), np.diff(b2.cycle_starts))
    order = np.argsort(opened_key)
    pos = np.searchsorted(opened_key[order], reversed_keys)
    found = (pos < len(order)) & (opened_key[order][np.minimum(pos, len(order) - 1)] == reversed_keys)
    edge_opened = np.where(found, opened_loop[order][np.minimum(pos, len(order) - 1)], -1)
    closed2 = np.zeros(len(b2.cycle_starts) - 1, bool)
    closed2[list(patches2)] = True
    closed2[list(joined2)] = True
    # groups: small loops and the opened loops their rings border, joined through shared edges
    n_small, n_open = len(sizes), len(closed2)
    link = edge_opened >= 0
    g = coo_matrix(
        (np.ones(int(link.sum())), (ring_loop[link], n_small + edge_opened[link])), shape=(n_small + n_open,) * 2
    )
    _, comp = connected_components(g, directed=False)
    comp_ok = np.ones(comp.max() + 1, bool)
    np.logical_and.at(comp_ok, comp[n_small:], closed2)
    ring_comp = comp[owner]
    gone = comp_ok[ring_comp]
    if not gone.any():
        return empty, empty, []
    accepted = [i for i in sorted(patches2) if comp_ok[comp[n_small + i]]]
    if not accepted:
        return empty, empty, []
    label_of_comp = {c: j for j, c in enumerate(sorted({int(comp[n_small + i]) for i in accepted}))}
    patches = [[] for _ in label_of_comp]
    for i in accepted:
        patches[label_of_comp[int(comp[n_small + i])]].append(patches2[i])
    patches = [np.concatenate(p) for p in patches]
    removed = ring_ids[gone]
    removed_label = np.array([label_of_comp.get(int(c), -1) for c in ring_comp[gone]], np.int64)
    # a ring whose patch did not survive (its loop was only joined) stays
    stay = removed_label < 0
    removed, removed_label = removed[~stay], removed_label[~stay]
    # reopening a patch or opening several loops together is worth it only if no point their
    # faces used is left out (the tip of a fin far from the loops' plane, which no patch
    # takes): such loops stay as they were, unless the points left out are inserted later
    dropped = np.zeros(len(patches), bool)
    if keep_points:
        risky = np.zeros(len(patches), bool)
        risky[removed_label[merges[owner[gone][~stay]]]] = True
        if patch_faces is not None:
            risky[removed_label[patch_faces[removed]]] = True
        if risky.any():
            keep = np.ones(len(faces), bool)
            keep[removed] = False
            at_removed = vertex_mask(n, faces[removed])
            lost = at_removed & ~vertex_mask(n, faces[keep & faces_touching(at_removed, faces)], *patches)
            dropped[removed_label[lost[faces[removed]].any(axis=1)]] = True
            dropped &= risky
    if dropped.any():
        if dropped.all():
            return empty, empty, []
        new_label = np.cumsum(~dropped) - 1
        goes = ~dropped[removed_label]
        removed, removed_label = removed[goes], new_label[removed_label[goes]]
        patches = [t for t, d in zip(patches, dropped.tolist()) if not d]
    if not _replacement_keeps_manifold(faces, removed, [], patches, n):
        # one patch may clash with the mesh or with another one: keep those that fit, in order
        fits = []
        for j, t in enumerate(patches):
            trial = removed[np.isin(removed_label, fits + [j])]
            if _replacement_keeps_manifold(faces, trial, [patches[i] for i in fits], [t], n):
                fits.append(j)
        logger.debug("opening up stubborn loops: %d of %d patches would not form an oriented manifold",
                     len(patches) - len(fits), len(patches))
        if not fits:
            return empty, empty, []
        new_label = np.full(len(patches), -1, np.int64)
        new_label[fits] = np.arange(len(fits))
        goes = new_label[removed_label] >= 0
        removed, removed_label = removed[goes], new_label[removed_label[goes]]
        patches = [patches[i] for i in fits]
    logger.debug("opened up %d stubborn loops: %d faces replaced by %d", len(label_of_comp), len(removed),
                 sum(len(t) for t in patches))
    return removed.astype(np.int64), removed_label, patches


def _merge_patches(new, new3, taken, gone_label, in_patch, removed_label):
    """Fold the patches that a ring round took faces from into the patches replacing them.

    ``taken`` are positions in the concatenation of ``new`` (the patches so far), removed
    for the patches ``gone_label[in_patch]`` of ``new3`` (``gone_label`` covers every face
    the round removed, ``in_patch`` says which were patch faces). A patch of ``new`` that
    loses faces is emptied and its remaining faces join the new patch (two new patches
    that took from one old patch become one), so every patch still replaces a set of input
    rows of its own: ``removed_label`` (input row -> patch) is relabelled accordingly.

    Returns ``new``, ``new3``, ``gone_label`` of the faces not in a patch, ``removed_label``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_old, n_new = len(new), len(new3)
    ends = np.cumsum([len(t) for t in new])
    old_of = np.searchsorted(ends, taken, side="right")  # the patch of ``new`` of each taken face
    keep = [np.ones(len(t), bool) for t in new]
    for j, pos in zip(old_of.tolist(), taken.tolist()):
        keep[j][pos - (ends[j] - len(new[j]))] = False
    # old and new patches joined by a taken face form one patch
    a, b = old_of, n_old + gone_label[in_patch]
    _, comp = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(n_old + n_new,) * 2), directed=False
    )
    touched = np.zeros(n_old, bool)
    touched[old_of] = True
    # each component holding a new patch becomes one patch, in the order of its first new patch
    order = {}
    for k in range(n_new):
        order.setdefault(int(comp[n_old + k]), len(order))
    merged = [[] for _ in order]
    for j in np.flatnonzero(touched).tolist():
        merged[order[int(comp[j])]].append(new[j][keep[j]])
    for k in range(n_new):
        merged[order[int(comp[n_old + k])]].append(new3[k])
    label_of_new = np.array([order[int(comp[n_old + k])] for k in range(n_new)], np.int64)
    relabel = np.arange(n_old, dtype=np.int64)
    for j in np.flatnonzero(touched).tolist():
        relabel[j] = n_old + order[int(comp[j])]
    new = [t[:0] if touched[j] else t for j, t in enumerate(new)]
    new3 = [np.concatenate(m) for m in merged]
    removed_label = relabel[removed_label] if len(removed_label) else removed_label
    return new, new3, label_of_new[gone_label[~in_patch]], removed_label


def fill_holes(
    points: np.ndarray,
    normals: np.ndarray | None,
    faces: np.ndarray,
    *,
    max_hole_edges: int,
    unreached: np.ndarray | None = None,
    removable: np.ndarray | None = None,
    insert_later: bool = False,
    max_width: float | None = None,
    boundary_vertices: np.ndarray | None = None,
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
    normals : (n, 3) float64 or None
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
    points, normals, faces, unreached = _check_inputs(points, normals, faces, unreached)
    given = faces  # (rows removed below are numbered in it)
    if removable is not None:
        removable = np.asarray(removable, dtype=bool)
        if removable.shape != (len(faces),):
            raise InputError(f"removable must have shape ({len(faces)},), got {removable.shape}")
    n = len(points)
    if boundary_vertices is None:
        near = vertex_mask(n, _boundary_half_edges(faces, n))
    else:
        boundary_vertices = np.asarray(boundary_vertices, np.int64)
        if len(boundary_vertices) and (boundary_vertices.min() < 0 or boundary_vertices.max() >= n):
            raise InputError(f"boundary_vertices must lie in [0, {n})")
        near = vertex_mask(n, boundary_vertices)
    # Every round below looks only at faces a few rings from the boundary: they are taken
    # out once, so that the work follows the holes, not the mesh. A vertex no local face
    # uses keeps its state (used or not) throughout.
    region_rows = _rows_within_rings(near, faces, LOCAL_RINGS)
    used_anywhere = vertex_mask(n, faces)
    if unreached is not None:
        unreached = unreached & ~used_anywhere  # (a point some face uses is reached)
    faces = faces[region_rows]
    used_outside = used_anywhere
    used_outside[faces.ravel()] = False
    del used_anywhere
    if removable is not None:
        removable = removable[region_rows]
    b, patches, joined, failed, points_added, eligible = _fill_round(
        points, normals, faces, unreached, max_hole_edges, insert_later=insert_later, max_width=max_width, near=near
    )
    closed = b.cycle_closed
    sizes = np.diff(b.cycle_starts)
    holes_found = int(closed.sum())
    for i, why in sorted(failed.items()):
        logger.debug("hole %d (%d edges at vertex %d) left open: %s", i, sizes[i],
                     b.b_from[b.cycle_edges[b.cycle_starts[i]]], why)
    new = [patches[i] for i in sorted(patches)]
    removed = np.zeros(0, np.int64)
    removed_label = np.zeros(0, np.int64)
    filled_count = len(patches) + len(joined)

    empty = np.zeros(0, np.int64)
    flaps, flap_a, flap_c = _flaps(b, sorted(failed), removable) if failed else (empty, empty, empty)
    if len(flaps):
        keep = np.ones(len(faces), bool)
        keep[flaps] = False
        used = used_outside | vertex_mask(n, faces[keep], *new)
        unreached2 = ~used if unreached is None else (unreached | ~used)
        del used
        nk = np.int64(max(n, 1))
        required = np.unique(flap_a * nk + flap_c)
        near_first = near | vertex_mask(n, faces[flaps], *new)
        # the boundary at ``near_first`` is all this round looks at: the faces touching it
        first = faces[keep & faces_touching(near_first, faces)]
        first = np.concatenate([first] + [t.astype(faces.dtype) for t in new]) if new else first
        b2, patches2, joined2, _, _, _ = _fill_round(
            points, normals, first, unreached2, max_hole_edges, required_edges=required, near=near_first,
            insert_later=insert_later,
        )
        if patches2:
            # a flap goes when the loop along its third edge was filled
            loop_of_edge: dict[int, int] = {}
            for i in list(patches2) + sorted(joined2):
                e = b2.cycle_edges[b2.cycle_starts[i] : b2.cycle_starts[i + 1]]
                for key in (b2.b_from[e] * nk + b2.b_to[e]).tolist():
                    loop_of_edge[key] = i
            flap_loop = np.array([loop_of_edge.get(k, -1) for k in (flap_a * nk + flap_c).tolist()], np.int64)
            f = faces[flaps]
            tips = np.where((f != flap_a[:, None]) & (f != flap_c[:, None]), f, -1).max(axis=1)
            kept = set(patches2)
            # a flap that stays keeps its tip: a patch of another loop that took the tip as an
            # unreached point would meet the flap there, so it goes too (until nothing changes)
            patch_ids = np.array(sorted(patches2), np.int64)
            patch_vertices = np.concatenate([patches2[i].ravel() for i in patch_ids.tolist()])
            patch_of = np.repeat(patch_ids, [patches2[i].size for i in patch_ids.tolist()])
            while True:
                stays = ~np.isin(flap_loop, list(kept))
                stay_tip = vertex_mask(n, tips[stays])
                blocked = set(np.unique(patch_of[stay_tip[patch_vertices]]).tolist()) & kept
                if not blocked:
                    break
                kept -= blocked
            order2 = sorted(kept)
            label_of = {i: len(new) + j for j, i in enumerate(order2)}
            gone = flaps[~stays]
            gone_label = np.array([label_of[i] for i in flap_loop[~stays].tolist()], np.int64)
            new2 = [patches2[i] for i in order2]
            keep = np.ones(len(faces), bool)
            keep[gone] = False
            if len(gone) and _replacement_keeps_manifold(faces, gone, new, new2, n):
                logger.debug("removed %d flaps; %d more loops filled", len(gone), len(new2))
                removed = gone.astype(np.int64)
                removed_label = gone_label
                new = new + new2
                # points new to the mesh: unreached before, and not a flap's tip
                inserted = unreached2.copy()
                inserted[tips] = False
                points_added += int(inserted[np.unique(np.concatenate(new2))].sum()) if new2 else 0
                filled_count += len(new2)
                near |= vertex_mask(n, faces[gone])
                faces = faces[keep]  # (the caller's faces are left as they are)
            elif len(gone):
                logger.debug("flap removal dropped: the patches would not form an oriented manifold")
    for _ in range(RING_ROUNDS if failed else 0):
        alive = np.ones(len(faces) + len(removed), bool)
        alive[removed] = False
        kept_rows = np.flatnonzero(alive)  # input rows of ``faces``
        del alive
        near |= vertex_mask(n, *new)
        # the faces a ring can take or a patch must be checked against: one ring around
        # ``near`` (the patches so far all lie at ``near``)
        local_rows = np.flatnonzero(_within_a_ring(near, faces, new))
        current = np.concatenate([faces[local_rows]] + [t.astype(faces.dtype) for t in new])
        can_go = np.zeros(len(current), bool)
        can_go[: len(local_rows)] = True if removable is None else removable[kept_rows[local_rows]]
        used = used_outside | vertex_mask(n, faces, *new)
        unreached3 = ~used if unreached is None else (unreached | ~used)
        # the patches so far may go too (a ring of a loop left open often takes a face of
        # the patch beside it): a patch that loses faces merges with the one replacing them
        patch_faces = np.zeros(len(current), bool)
        patch_faces[len(local_rows) :] = True
        gone, gone_label, new3 = _ring_round(
            points, normals, current, can_go | patch_faces, unreached3, max_hole_edges, max_width, near=near,
            patch_faces=patch_faces, keep_points=not insert_later,
        )
        del current, can_go, patch_faces
        if not len(gone):
            break
        in_patch = gone >= len(local_rows)
        if in_patch.any():
            new, new3, gone_label, removed_label = _merge_patches(
                new, new3, gone[in_patch] - len(local_rows), gone_label, in_patch, removed_label
            )
        gone = local_rows[gone[~in_patch]]  # rows of ``faces``
        near |= vertex_mask(n, faces[gone], *new3)
        used_before = used.copy()
        keep = np.ones(len(faces), bool)
        keep[gone] = False
        removed = np.concatenate([removed, kept_rows[gone]])
        removed_label = np.concatenate([removed_label, len(new) + gone_label])
        faces = keep_rows_in_place(faces, keep)  # (the local rows are this function's own copy)
        new = new + new3
        filled_count += len(new3)
        inserted = np.zeros(n, bool)
        inserted[np.concatenate(new3).ravel()] = True
        points_added += int((inserted & ~used_before).sum())
    unreached_out = None
    if unreached is not None:
        unreached_out = ~used_outside
        unreached_out[faces.ravel()] = False
        for t in new:
            unreached_out[t.ravel()] = False
    # the output in one array, written from the input rows that stay: no third copy of a
    # large mesh beside the input and the output
    del faces
    removed = region_rows[removed]  # rows of the input
    stays = np.ones(len(given), bool)
    stays[removed] = False
    n_stay = int(np.count_nonzero(stays))
    out = np.empty((n_stay + sum(len(t) for t in new), 3), given.dtype)
    copy_kept_rows(given, stays, out)
    del stays
    if new:
        np.concatenate(new, out=out[n_stay:], casting="same_kind")
    labels = np.repeat(np.arange(len(new), dtype=np.int64), [len(t) for t in new])
    faces_added = len(labels)
    too_large = closed & (sizes > max_hole_edges)
    too_large[list(joined)] = False
    logger.info(
        "hole filling: %d boundary loops, %d within %d edges, %d filled with %d faces, %d unreached points inserted,"
        " %d flaps removed",
        holes_found, int(eligible.sum()), max_hole_edges, filled_count, faces_added, points_added, len(removed),
    )
    if int((~closed).sum()):
        logger.info("hole filling: %d boundary chains could not be closed into loops", int((~closed).sum()))
    return HoleFillResult(
        faces=out,
        holes_found=holes_found,
        holes_filled=filled_count,
        points_added=points_added,
        faces_added=faces_added,
        holes_too_large=int(too_large.sum()),
        patch_labels=labels,
        faces_removed=removed,
        removed_patch=removed_label,
        unreached=unreached_out,
    )
