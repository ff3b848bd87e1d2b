"""Point insertion: points the surface missed, added into the triangles they lie on.

A point is located by a walk over the mesh, seen along its own normal, then splits the
triangle it falls in (or the edge it falls on); the edges around it are flipped until
Delaunay in its tangent plane. Splits and flips keep an edge-manifold, consistently
oriented mesh so, and each inserted point adds two triangles.

Only the part of the mesh around the points is indexed (adjacency, edge table, start
faces): inserting a few hundred points into a mesh of millions of faces costs about as
much as inserting them into a small one.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from .concurrency import beside
from .geometry import cross, in_plane, triangle_edges
from .hashing import key_in_sorted, key_set_add, key_set_find, key_set_remove
from .kernels import JIT_HELPER, JIT_KERNEL, JIT_TYPED_HELPER
from .topology import append_rows, face_adjacency, faces_touching, vertex_mask

logger = logging.getLogger(__name__)

#: a triangle made by inserting a point must face the point's normal within about 84 degrees
#: (0 lets spikes through: 0.05 % of the bunny's surface folded; 0.2 leaves 5 % of the
#: points out)
INSERT_MIN_COS = 0.1
#: ... and one made by inserting a point left out under that rule, in a second pass: it need
#: only face the point's side of the surface (a point just above or below a vertex)
LAST_MIN_COS = 1e-3
#: a flip must leave both new faces facing the inserted point's normal within about 70 degrees
FLIP_MIN_COS = 0.35
#: barycentric coordinate below which a point counts as lying on the opposite edge
EDGE_FRACTION = 0.1
#: a point with two barycentric coordinates below this lies on a vertex: not inserted
VERTEX_FRACTION = 0.02
#: a point projecting farther outside a boundary edge than this (barycentric) is not inserted
OUTSIDE_FRACTION = 0.25
#: how many triangles a point location walk visits at most
_WALK_STEPS = 64
#: centroids looked at to find a start face whose normal agrees with the point's
_START_CANDIDATES = 8
#: points to insert from which their start faces are found in a thread beside other work
START_FACES_BESIDE = 20_000

# insertion outcome codes (InsertResult.status)
NOT_TRIED, INSERTED, OFF_SURFACE, NEAR_VERTEX, OUTSIDE, FOLD = 0, 1, 2, 3, 4, 5
_STATUS_NAMES = {
    NOT_TRIED: "not_tried",
    INSERTED: "inserted",
    OFF_SURFACE: "off_surface",
    NEAR_VERTEX: "near_vertex",
    OUTSIDE: "outside",
    FOLD: "fold",
}



@dataclass(frozen=True)
class InsertResult:
    """Output of :func:`insert_points`.

    Attributes
    ----------
    faces : (m', 3) int32
        The mesh with the points inserted (the input faces are changed in place by splits
        and flips, so face order and count differ from the input's).
    status : (c,) int8
        Outcome per candidate: ``INSERTED`` (1), or why not: ``OFF_SURFACE`` (2: farther
        than ``max_distance`` from the surface along its normal, or no face there faces
        its way), ``NEAR_VERTEX`` (3: on an existing vertex, seen along its normal),
        ``OUTSIDE`` (4: beyond the mesh's boundary), ``FOLD`` (5: a new triangle would not
        face its normal's side, or would have no area), ``NOT_TRIED`` (0: already a vertex).
    """

    faces: np.ndarray
    status: np.ndarray

    def counts(self) -> dict[str, int]:
        """Candidates per outcome, by name."""
        c = np.bincount(self.status.astype(np.int64), minlength=len(_STATUS_NAMES))
        return {name: int(c[code]) for code, name in _STATUS_NAMES.items()}


#: the mesh indexed around the points to insert reaches this many typical edge lengths
#: beyond each (a location walk rarely crosses more than a few faces; one that reaches the
#: edge of the indexed part stops there)
INDEX_REACH_EDGES = 3


def _rows_around(points: np.ndarray, faces: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces near the points to insert, and the faces around those.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (m, 3) int32 or int64
    targets : (c,) int64
        The points to insert.

    Returns
    -------
    rows : (w,) int64
        Sorted rows of ``faces`` with a vertex within about ``INDEX_REACH_EDGES`` typical edge
        lengths of a target (grid cells of that size around each).
    ring : (r,) int64
        Sorted rows of the faces with a vertex in a face of ``rows`` (``rows`` among them):
        every edge at a vertex of ``rows`` lies in these faces.
    """
    m = len(faces)
    sample = faces[:: max(1, m // 4096)]
    lengths = np.linalg.norm(points[sample[:, 1]] - points[sample[:, 0]], axis=1)
    typical = float(np.median(lengths)) if len(lengths) else 0.0
    # (column by column: a reduction along the rows of an (n, 3) array is several times slower)
    lo = np.array([points[:, j].min() for j in range(3)])
    extent = float(max(points[:, j].max() - lo[j] for j in range(3)))
    # (cells no smaller than a millionth of the extent: the keys below stay within int64)
    cell = max(INDEX_REACH_EDGES * typical, extent * 1e-6)
    if not cell > 0.0 or extent <= 2.0 * cell:
        return _all_rows(m)
    dims = np.int64(extent / cell) + 3

    def keys(ijk: np.ndarray) -> np.ndarray:
        return (ijk[:, 0] * dims + ijk[:, 1]) * dims + ijk[:, 2]

    # the distinct cells first (points to insert crowd a few cells: the 27 neighbours of
    # each would be sorted many times over), then their neighbours (a key is linear in
    # the cell's indices)
    target_cells = np.unique(keys(np.floor((points[targets] - lo) / cell).astype(np.int64) + 1))
    offsets = keys(np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), axis=-1).reshape(-1, 3))
    wanted = np.unique((target_cells[:, None] + offsets[None, :]).ravel())
    # every point is tested (a point no face uses touches no face below): cheaper than
    # finding the mesh's vertices first; a 64 KiB filter of the keys (it stays in the
    # cache) settles most of them with one read
    slots = np.zeros(1 << 16, np.bool_)
    slots[wanted & ((1 << 16) - 1)] = True
    inside = _in_cells(points, lo, float(cell), dims, wanted, slots)
    rows = np.flatnonzero(faces_touching(inside, faces))
    if 2 * len(rows) > m:
        return _all_rows(m)
    return rows, np.flatnonzero(faces_touching(vertex_mask(len(points), faces[rows]), faces))


def _all_rows(m: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_rows_around` when every face is near a point to insert (made only then: 8
    bytes a face)."""
    rows = np.arange(m, dtype=np.int64)
    return rows, rows


@numba.njit(**JIT_KERNEL)
def _in_cells(points, lo, cell, dims, wanted, slots):
    """(n,) bool: the points whose grid cell (``(i * dims + j) * dims + k``, indices from 1)
    is among the sorted keys ``wanted`` (``slots[key % len(slots)]`` set for each): one
    pass, no (n, 3) temporaries, a binary search only where the filter lets a key through."""
    inside = np.zeros(points.shape[0], np.bool_)
    mask = slots.shape[0] - 1
    for v in range(points.shape[0]):
        i = np.int64(math.floor((points[v, 0] - lo[0]) / cell)) + 1
        j = np.int64(math.floor((points[v, 1] - lo[1]) / cell)) + 1
        k = np.int64(math.floor((points[v, 2] - lo[2]) / cell)) + 1
        key = (i * dims + j) * dims + k
        inside[v] = slots[key & mask] and key_in_sorted(wanted, key)
    return inside


def _work_adjacency(faces: np.ndarray, rows: np.ndarray, ring: np.ndarray, n_vertices: int) -> np.ndarray:
    """:func:`~hybrid_mesher.topology.face_adjacency` of ``faces[rows]`` as part of the whole mesh: (w, 3) int32
    positions in ``rows``, -1 for a boundary edge, -2 for an edge shared with a face outside
    ``rows`` (the edge of the indexed part: not to be crossed or split)."""
    if len(rows) == len(faces):
        return face_adjacency(faces, n_vertices)
    across = face_adjacency(faces[ring], n_vertices)  # positions in ``ring``
    position = np.full(len(ring), -2, np.int64)
    in_rows = np.searchsorted(ring, rows)  # rows is a subset of ring
    position[in_rows] = np.arange(len(rows))
    mine = across[in_rows].astype(np.int64)
    return np.where(mine < 0, mine, position[np.maximum(mine, 0)]).astype(np.int32)


# The edge set is a key set of :mod:`hybrid_mesher.hashing` (``key_set_add``, ...) over the
# undirected edge keys below.


@numba.njit(**JIT_HELPER)
def _edge_key(a, b, n):
    return (min(a, b) * n + max(a, b)) if a != b else -3


@numba.njit(**JIT_KERNEL)
def _fill_edges(faces, nf, table, fill, n):
    for f in range(nf):
        for k in range(3):
            key_set_add(table, fill, _edge_key(np.int64(faces[f, k]), np.int64(faces[f, (k + 1) % 3]), n))


@numba.njit("(float64[:, ::1], int64, int64, int64)", **JIT_TYPED_HELPER)
def _unit_normal(P, a, b, c):
    ex, ey, ez, fx, fy, fz, nx, ny, nz = triangle_edges(P, a, b, c)
    length = math.sqrt(nx * nx + ny * ny + nz * nz)
    if length == 0.0:
        return 0.0, 0.0, 0.0
    return nx / length, ny / length, nz / length


@numba.njit(**JIT_HELPER)
def _barycentric(P, a, b, c, q, rx, ry, rz):
    """Triangle (a, b, c) and point q seen along the unit direction r (q's normal).

    Returns ok (the triangle faces r, not edge-on), the barycentric coordinates of q's
    projection, and the signed distance from q along r to the triangle's plane."""
    ex, ey, ez, fx, fy, fz, nx, ny, nz = triangle_edges(P, a, b, c)
    area = nx * rx + ny * ry + nz * rz  # twice the area of the triangle's shadow along r
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    if not area > 1e-9 * nl:
        return False, 0.0, 0.0, 0.0, 0.0
    gx = P[q, 0] - P[a, 0]
    gy = P[q, 1] - P[a, 1]
    gz = P[q, 2] - P[a, 2]
    lb = ((gy * fz - gz * fy) * rx + (gz * fx - gx * fz) * ry + (gx * fy - gy * fx) * rz) / area
    lc = ((ey * gz - ez * gy) * rx + (ez * gx - ex * gz) * ry + (ex * gy - ey * gx) * rz) / area
    h = (gx * nx + gy * ny + gz * nz) / area
    return True, 1.0 - lb - lc, lb, lc, h


@numba.njit("(int32[:, ::1], int32[:, ::1], int64, int64, int64, int64, int64, int64, int64)", **JIT_TYPED_HELPER)
def _set_face(faces, nbr, f, a, b, c, across_ab, across_bc, across_ca):
    """Face ``f`` becomes (a, b, c), with the faces across its edges a-b, b-c and c-a."""
    faces[f, 0] = a
    faces[f, 1] = b
    faces[f, 2] = c
    nbr[f, 0] = across_ab
    nbr[f, 1] = across_bc
    nbr[f, 2] = across_ca


@numba.njit(**JIT_HELPER)
def _local(faces, f, v):
    for j in range(3):
        if faces[f, j] == v:
            return j
    return -1


@numba.njit("(int32[:, ::1], int32[:, ::1], int64, int64, int64, int64)", **JIT_TYPED_HELPER)
def _relink(faces, nbr, g, u, w, new):
    """In face g, point its edge u -> w at face ``new``."""
    if g < 0:
        return
    for j in range(3):
        if faces[g, j] == u and faces[g, (j + 1) % 3] == w:
            nbr[g, j] = new
            return


@numba.njit("(float64[:, ::1], int64, int64, int64, float64, float64, float64)", **JIT_TYPED_HELPER)
def _tangent_angle(P, x, u, w, mx, my, mz):
    """Angle at x of triangle (x, u, w) projected on the plane with unit normal m."""
    ax, ay, az, bx, by, bz, _, _, _ = triangle_edges(P, x, u, w)
    ax, ay, az = in_plane(ax, ay, az, mx, my, mz)
    bx, by, bz = in_plane(bx, by, bz, mx, my, mz)
    cx, cy, cz = cross(ax, ay, az, bx, by, bz)
    return math.atan2(abs(cx * mx + cy * my + cz * mz), ax * bx + ay * by + az * bz)


@numba.njit("(float64[:, ::1], int64, int64, int64, float64, float64, float64, float64)", **JIT_TYPED_HELPER)
def _agrees(P, a, b, c, rx, ry, rz, min_cos):
    nx, ny, nz = _unit_normal(P, a, b, c)
    if nx == 0.0 and ny == 0.0 and nz == 0.0:
        return False
    return nx * rx + ny * ry + nz * rz >= min_cos


@numba.njit(**JIT_HELPER)
def _flip_opposite(P, faces, nbr, table, fill, n, f, x, rx, ry, rz, min_cos):
    """Delaunay flip of the edge of face f opposite its vertex x; the other face, or -1.

    f = (u, w, x) and its neighbour g = (w, u, y) become (u, y, x) and (y, w, x) when the
    angles at x and y, seen along the unit direction r (the normal of x), sum to more than
    pi, both new faces face r by at least ``min_cos`` (the quad is convex seen along r) and
    the new edge x-y does not exist yet."""
    j = _local(faces, f, x)
    k = (j + 1) % 3
    u = faces[f, k]
    w = faces[f, (k + 1) % 3]
    g = nbr[f, k]
    if g < 0:
        return -1
    jg = -1
    for t in range(3):
        if faces[g, t] == w and faces[g, (t + 1) % 3] == u:
            jg = t
    if jg < 0:
        return -1
    y = faces[g, (jg + 2) % 3]
    if y == x:
        return -1
    if _tangent_angle(P, x, u, w, rx, ry, rz) + _tangent_angle(P, y, w, u, rx, ry, rz) <= math.pi + 1e-9:
        return -1
    if not (_agrees(P, u, y, x, rx, ry, rz, min_cos) and _agrees(P, y, w, x, rx, ry, rz, min_cos)):
        return -1
    if key_set_find(table, _edge_key(np.int64(x), np.int64(y), n)) >= 0:
        return -1  # x and y are already joined elsewhere: the flip would duplicate that edge
    A = nbr[f, (k + 1) % 3]  # across w -> x
    B = nbr[f, (k + 2) % 3]  # across x -> u
    C = nbr[g, (jg + 1) % 3]  # across u -> y
    D = nbr[g, (jg + 2) % 3]  # across y -> w
    _set_face(faces, nbr, f, u, y, x, C, g, B)
    _set_face(faces, nbr, g, y, w, x, D, A, f)
    _relink(faces, nbr, C, y, u, f)
    _relink(faces, nbr, A, x, w, g)
    key_set_remove(table, _edge_key(np.int64(u), np.int64(w), n))
    key_set_add(table, fill, _edge_key(np.int64(x), np.int64(y), n))
    return g


@numba.njit(**JIT_HELPER)
def _fan_agrees(P, a, b, c, q, rx, ry, rz, min_cos):
    """Whether the three faces that split face (a, b, c) at q all face r (see :func:`_agrees`)."""
    return (
        _agrees(P, a, b, q, rx, ry, rz, min_cos)
        and _agrees(P, b, c, q, rx, ry, rz, min_cos)
        and _agrees(P, c, a, q, rx, ry, rz, min_cos)
    )


@numba.njit(**JIT_HELPER)
def _split_face(faces, nbr, table, fill, n, f, q, f1, stack):
    """Split face f = (a, b, c) at q (1 -> 3): f becomes (a, b, q), the new rows f1 and
    f1 + 1 (b, c, q) and (c, a, q); the new edges go into the edge set and the three faces
    on ``stack``. Returns how many faces are on it."""
    a = faces[f, 0]
    b = faces[f, 1]
    c = faces[f, 2]
    A = nbr[f, 0]
    B = nbr[f, 1]
    C = nbr[f, 2]
    f2 = f1 + 1
    _set_face(faces, nbr, f, a, b, q, A, f1, f2)
    _set_face(faces, nbr, f1, b, c, q, B, f2, f)
    _set_face(faces, nbr, f2, c, a, q, C, f, f1)
    _relink(faces, nbr, B, c, b, f1)
    _relink(faces, nbr, C, a, c, f2)
    stack[0] = f
    stack[1] = f1
    stack[2] = f2
    key_set_add(table, fill, _edge_key(np.int64(a), np.int64(q), n))
    key_set_add(table, fill, _edge_key(np.int64(b), np.int64(q), n))
    key_set_add(table, fill, _edge_key(np.int64(c), np.int64(q), n))
    return 3


@numba.njit(**JIT_KERNEL)
def _insert_kernel(
    P, N, cand, start, faces, nbr, nf0, table, fill, max_dist, min_cos, last_cos, flip_cos, edge_eps, vertex_eps,
    outside, stack, status,
):
    """Insert the candidate points one by one; returns the new face count.

    Each point is located by walking from its start face towards it (across the edge
    whose barycentric coordinate is most negative), then splits the face it projects
    into (1 -> 3), or the edge it projects onto (2 -> 4, or 1 -> 2 on the boundary), and
    the edges around it are flipped to Delaunay in their tangent plane.

    A second pass takes the points left out as on a vertex or folding a face again, once
    every other point is in: each splits the face it projects into (or the inner edge it
    projects onto), with new triangles that need only face its normal's side
    (``last_cos``). Such a point lies just above or below a vertex (noise along the
    normal): any triangulation that uses both joins them by an edge nearly along the
    normal, and the triangles on that edge stand steep, but seen along the normal the
    surface stays a sheet, not folded over."""
    n = np.int64(P.shape[0])
    nf = nf0
    cap = stack.shape[0]
    for it in range(2 * cand.shape[0]):
        last = it >= cand.shape[0]  # the second pass
        t = it - cand.shape[0] if last else it
        if last and status[t] != FOLD and status[t] != NEAR_VERTEX:
            continue
        q = cand[t]
        f = start[t]
        if f < 0:
            continue
        rx = N[q, 0]
        ry = N[q, 1]
        rz = N[q, 2]
        best = -1
        best_lm = -1e300
        prev = -1
        for _ in range(_WALK_STEPS):
            ok, l0, l1, l2, h = _barycentric(P, faces[f, 0], faces[f, 1], faces[f, 2], q, rx, ry, rz)
            if not ok:
                break  # a face seen edge-on or from behind: no way on from here
            lm = min(l0, min(l1, l2))
            if lm > best_lm:
                best_lm = lm
                best = f
            if lm >= 0.0:
                break
            jm = 0 if l0 == lm else (1 if l1 == lm else 2)
            g = nbr[f, (jm + 1) % 3]
            if g < 0 or g == prev:
                break  # at the boundary, or q lies over the ridge between f and g
            prev = f
            f = g
        if best < 0:
            status[t] = OFF_SURFACE
            continue
        f = best
        ok, l0, l1, l2, h = _barycentric(P, faces[f, 0], faces[f, 1], faces[f, 2], q, rx, ry, rz)
        if abs(h) > max_dist:
            status[t] = OFF_SURFACE
            continue
        if min(l0, min(l1, l2)) < -outside:
            status[t] = OUTSIDE
            continue
        on_vertex = (1 if l0 < vertex_eps else 0) + (1 if l1 < vertex_eps else 0) + (1 if l2 < vertex_eps else 0)
        if on_vertex >= 2 and not last:
            status[t] = NEAR_VERTEX
            continue
        lm = min(l0, min(l1, l2))
        cos_new = last_cos if last else min_cos
        small = 1 if lm < edge_eps else 0
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        if small == 1 and last and lm > 0.0:
            # the second pass splits the inner edge only when the face split would fold
            # (it is the one that never splits the boundary)
            jj = 0 if l0 == lm else (1 if l1 == lm else 2)
            if nbr[f, (jj + 1) % 3] < 0 or _fan_agrees(P, a, b, c, q, rx, ry, rz, cos_new):
                small = 0
        if small == 0:
            if not _fan_agrees(P, a, b, c, q, rx, ry, rz, cos_new):
                status[t] = FOLD
                continue
            top = _split_face(faces, nbr, table, fill, n, f, q, nf, stack)
            nf += 2
        else:
            j = 0 if l0 == lm else (1 if l1 == lm else 2)
            k = (j + 1) % 3
            u = faces[f, k]
            w = faces[f, (k + 1) % 3]
            x = faces[f, j]
            g = nbr[f, k]
            A = nbr[f, (k + 1) % 3]
            B = nbr[f, (k + 2) % 3]
            if g >= 0:
                jg = -1
                for s in range(3):
                    if faces[g, s] == w and faces[g, (s + 1) % 3] == u:
                        jg = s
                if jg < 0:
                    status[t] = FOLD
                    continue
                y = faces[g, (jg + 2) % 3]
                C = nbr[g, (jg + 1) % 3]
                D = nbr[g, (jg + 2) % 3]
                if not (
                    _agrees(P, u, q, x, rx, ry, rz, cos_new)
                    and _agrees(P, q, w, x, rx, ry, rz, cos_new)
                    and _agrees(P, w, q, y, rx, ry, rz, cos_new)
                    and _agrees(P, q, u, y, rx, ry, rz, cos_new)
                ):
                    status[t] = FOLD
                    continue
                f1 = nf
                g1 = nf + 1
                nf += 2
                _set_face(faces, nbr, f, u, q, x, g1, f1, B)
                _set_face(faces, nbr, f1, q, w, x, g, A, f)
                _set_face(faces, nbr, g, w, q, y, f1, g1, D)
                _set_face(faces, nbr, g1, q, u, y, f, C, g)
                _relink(faces, nbr, A, x, w, f1)
                _relink(faces, nbr, C, y, u, g1)
                stack[0] = f
                stack[1] = f1
                stack[2] = g
                stack[3] = g1
                top = 4
                key_set_add(table, fill, _edge_key(np.int64(y), np.int64(q), n))
            else:
                if g < -1:
                    status[t] = OUTSIDE  # the edge of the indexed part: the mesh goes on beyond it
                    continue
                if last:
                    continue  # (the boundary is split only under the first pass's rule)
                if not (_agrees(P, u, q, x, rx, ry, rz, min_cos) and _agrees(P, q, w, x, rx, ry, rz, min_cos)):
                    status[t] = FOLD
                    continue
                f1 = nf
                nf += 1
                _set_face(faces, nbr, f, u, q, x, -1, f1, B)
                _set_face(faces, nbr, f1, q, w, x, -1, A, f)
                _relink(faces, nbr, A, x, w, f1)
                stack[0] = f
                stack[1] = f1
                top = 2
            key_set_remove(table, _edge_key(np.int64(u), np.int64(w), n))
            key_set_add(table, fill, _edge_key(np.int64(u), np.int64(q), n))
            key_set_add(table, fill, _edge_key(np.int64(w), np.int64(q), n))
            key_set_add(table, fill, _edge_key(np.int64(x), np.int64(q), n))
        status[t] = INSERTED
        # Lawson flips around q: every face popped has q as a vertex
        while top > 0:
            top -= 1
            f0 = stack[top]
            g0 = _flip_opposite(P, faces, nbr, table, fill, n, f0, q, rx, ry, rz, flip_cos)
            if g0 >= 0 and top + 2 <= cap:
                stack[top] = f0
                stack[top + 1] = g0
                top += 2
    return nf


def insert_points(
    points: np.ndarray,
    normals: np.ndarray,
    faces: np.ndarray,
    candidates: np.ndarray,
    *,
    max_distance: float,
    min_cos: float = INSERT_MIN_COS,
    edge_fraction: float = EDGE_FRACTION,
    candidates_unused: bool = False,
    overwrite_faces: bool = False,
) -> InsertResult:
    """Insert points into the triangle mesh they lie on, keeping it manifold and oriented.

    Each candidate (in the order given) is looked at along its own normal: its walk over
    the mesh starts from the face whose centroid is nearest (among the nearest few, the
    first facing the same way); it then splits the face it falls in, or the edge it falls
    on, and the edges around it are flipped (see :func:`_insert_kernel`). Every new face
    must face the point's normal (within ``acos(min_cos)``), so no insertion folds the
    surface over; the points left out by that rule (just above or below a vertex, or
    beside an edge, as noise along the normal puts them) are tried again once all others
    are in, with new faces that need only face the point's side (``LAST_MIN_COS``).
    Splits and flips never create an edge used by more than two faces or a reversed edge,
    so an edge-manifold, consistently oriented mesh stays so, and every inserted point
    adds two faces (one on a boundary edge).

    Parameters
    ----------
    points : (n, 3) float64
        All points: the mesh's vertices and the candidates.
    normals : (n, 3) float32 or float64
        Oriented unit normals; a point is only inserted into a face on its normal side.
    faces : (m, 3) int
        Edge-manifold, consistently oriented triangles.
    candidates : (c,) int
        Points to insert; those already used by ``faces`` are skipped (``NOT_TRIED``).
    max_distance : float
        A point farther than this (along its normal) from the face it falls in is not
        inserted.
    min_cos : float
        Every new triangle's normal must make at least this cosine with the point's normal.
    edge_fraction : float
        A point whose barycentric coordinate in its face is below this for one vertex
        splits the opposite edge instead of the face (no sliver along that edge).
    candidates_unused : bool
        The caller knows that no face uses a candidate: they are not looked up in the mesh.
    overwrite_faces : bool
        ``faces`` (int32) is the caller's to give up: the output is written over it, and
        after it in the array it leads when that has room (no second copy of the mesh).

    Returns
    -------
    InsertResult
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    nrm = np.ascontiguousarray(normals, dtype=np.float32)  # (the kernels' one normals type)
    f_in = np.asarray(faces).reshape(-1, 3)
    if f_in.dtype != np.int32:
        f_in = f_in.astype(np.int64, copy=False)  # (int32 stays: a large mesh is not copied)
    cand = np.asarray(candidates, dtype=np.int64).ravel()
    status = np.zeros(len(cand), dtype=np.int8)
    todo = _to_try(cand, f_in, len(p), candidates_unused)
    if len(todo) == 0:
        return InsertResult(f_in.astype(np.int32), status)
    # the part of the mesh the insertions can touch, and the faces around it
    rows, ring = _rows_around(p, f_in, cand[todo])
    if len(rows) == 0:  # no face anywhere near (far outliers): nothing to insert them into
        status[todo] = OFF_SURFACE
        return InsertResult(f_in.astype(np.int32), status)
    faces_out, status[todo] = _insert_into_part(
        p, nrm, cand[todo], f_in, rows, ring, float(max_distance), float(min_cos), float(edge_fraction),
        overwrite_faces and f_in.dtype == np.int32,
    )
    result = InsertResult(faces_out, status)
    logger.info("inserted points: %s", ", ".join(f"{k} {v}" for k, v in result.counts().items() if v))
    return result


def _insert_into_part(
    points: np.ndarray, normals: np.ndarray, targets: np.ndarray, faces: np.ndarray, rows: np.ndarray,
    ring: np.ndarray, max_distance: float, min_cos: float, edge_fraction: float, in_place: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Insert the points ``targets`` into the indexed part ``faces[rows]`` of the mesh
    (``faces[ring]``: the faces at its vertices) by :func:`_insert_kernel`; the other
    arguments as :func:`insert_points` takes them.

    Returns
    -------
    faces : (m + added, 3) int32
        The whole mesh after the insertions.
    status : (t,) int8
        What became of each target.
    """
    # the indexed faces first in the kernel's arrays, with room for two new faces a point
    out = np.empty((len(rows) + 2 * len(targets), 3), dtype=np.int32)
    out[: len(rows)] = faces[rows]
    nbr = np.full(out.shape, -1, dtype=np.int32)
    # many points: the start faces' tree beside the adjacency and the edge set (compiled,
    # without the interpreter lock), which are independent of it and only read the same
    # arrays (few: not worth a thread, whose allocations the C allocator keeps apart)
    with beside(len(targets) >= START_FACES_BESIDE, _start_faces, points, normals, out[: len(rows)], targets) as start_faces:
        nbr[: len(rows)] = _work_adjacency(faces, rows, ring, len(points))
        table, fill = _edge_set(faces, ring, len(targets), len(points))
        start = start_faces()
    status = np.zeros(len(targets), dtype=np.int8)
    nf = _insert_kernel(
        points, normals, targets, start, out, nbr, len(rows), table, fill, max_distance, min_cos,
        LAST_MIN_COS, FLIP_MIN_COS, edge_fraction, VERTEX_FRACTION, OUTSIDE_FRACTION,
        np.empty(4096, dtype=np.int64), status,
    )
    del table, fill, nbr, start  # (not held beside the output)
    return _put_back(faces, rows, out, nf, in_place), status


def _to_try(cand: np.ndarray, faces: np.ndarray, n_points: int, unused: bool) -> np.ndarray:
    """(k,) int64: the positions in ``cand`` of the points to insert into ``faces``: those no
    face uses (all of them when the caller says so: ``unused``); none without faces."""
    if len(faces) == 0 or len(cand) == 0:
        return np.zeros(0, dtype=np.int64)
    if unused:
        return np.arange(len(cand))
    used = np.zeros(n_points, dtype=bool)
    used[faces.ravel()] = True
    return np.flatnonzero(~used[cand])


def _start_faces(points: np.ndarray, normals: np.ndarray, work: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(t,) int64: for each point of ``targets``, the face of ``work`` ((m, 3) int) its walk
    starts from: among the nearest centroids, the first facing the point's side."""
    p0, p1, p2 = (np.take(points, work[:, c], axis=0) for c in range(3))  # (np.take: faster for rows)
    centroids = p0 + p1  # (summed in the order of ``mean(axis=1)``: the same values, no (m, 3, 3) copy)
    centroids += p2
    centroids /= 3
    p1 -= p0
    p2 -= p0
    fn = np.cross(p1, p2)
    del p0, p1, p2
    k = min(_START_CANDIDATES, len(work))
    # (an unbalanced tree builds in half the time; the neighbours found are the same)
    tree = cKDTree(centroids, balanced_tree=False, compact_nodes=False)
    del centroids
    _, near = tree.query(points[targets], k=k, workers=-1)
    del tree
    near = near.reshape(len(targets), k)
    agree = np.einsum("ijk,ik->ij", fn[near], normals[targets]) > 0
    pick = np.where(agree.any(axis=1), np.argmax(agree, axis=1), 0)
    return near[np.arange(len(targets)), pick].astype(np.int64)


def _edge_set(faces: np.ndarray, ring: np.ndarray, n_new: int, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The key set (see :func:`hybrid_mesher.hashing.key_set_add`) of every edge of the
    faces ``faces[ring]`` (those at a vertex of the indexed part: no split or flip may
    duplicate one of their edges), with room for the edges of ``n_new`` insertions: at
    most 1.5 edges a face, kept under a quarter of the table. Returns the table and its
    fill count."""
    ring_faces = np.ascontiguousarray(faces[ring], dtype=np.int32)  # (the one face type of the kernels)
    table = np.full(1 << max(4, int(math.ceil(math.log2(6 * (len(ring_faces) + 2 * n_new) + 1)))), -1, dtype=np.int64)
    fill = np.zeros(1, dtype=np.int64)
    _fill_edges(ring_faces, len(ring_faces), table, fill, n_points)
    return table, fill


def _put_back(faces: np.ndarray, rows: np.ndarray, out: np.ndarray, nf: int, in_place: bool = False) -> np.ndarray:
    """(m + added, 3) int32: ``faces`` with its rows ``rows`` replaced by the first
    ``len(rows)`` of the kernel's ``out`` (changed by splits and flips), then the new faces
    ``out[len(rows):nf]``; with ``in_place``, written over ``faces`` and after them (see
    :func:`~hybrid_mesher.topology.append_rows`)."""
    m = len(rows)
    if in_place:
        faces[rows] = out[:m]
        return append_rows(faces, out[m:nf], in_place=True)
    if m == len(faces):
        return out[:nf].copy()
    faces_out = np.empty((len(faces) + nf - m, 3), np.int32)
    faces_out[: len(faces)] = faces
    faces_out[rows] = out[:m]
    faces_out[len(faces) :] = out[m:nf]
    return faces_out
