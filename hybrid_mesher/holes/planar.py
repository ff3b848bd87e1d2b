"""Planar geometry of hole patches: polygon tests and minimum-area triangulations (compiled),
and the small vector helpers of the filler.

A loop is triangulated in its own vertices by :func:`dp_triangulation` (dynamic
programming over the polygon, O(k^3)); :func:`fill_batch` closes many short loops that way
in one compiled call. The polygon tests work on loops projected on their plane.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..hashing import key_in_sorted, table_slot
from ..kernels import JIT_HELPER, JIT_KERNEL

__all__ = [
    "area2", "dp_triangulation", "fill_batch", "plane_basis", "plane_bases", "points_in_polygon", "polygon_is_simple",
    "polygons_touch", "row_cross", "sin2_min_angle", "triangle_normals", "unit_rows",
]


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
def polygon_is_simple(p, tol):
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
def polygons_touch(p, pid, q, qid, tol):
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


def area2(p: np.ndarray) -> float:
    """Twice the signed area of the closed polygon ``p`` (k, 2); positive when counter-clockwise."""
    x, y = p[:, 0], p[:, 1]
    return float(x @ np.concatenate((y[1:], y[:1])) - np.concatenate((x[1:], x[:1])) @ y)


@numba.njit(**JIT_KERNEL)
def points_in_polygon(q, p):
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
def dp_triangulation(p, nref, rim_normals, forbidden, min_quality, rim_min_cos, shape_weight):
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
def fill_batch(P, loop_vertices, loop_starts, loop_nref, rim_normals, edge_keys, n, added, min_quality, rim_min_cos, shape_weight, tris, ok):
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
        local = dp_triangulation(p, nref, rim_normals[s0 : s0 + k], forbidden, min_quality, rim_min_cos, shape_weight)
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
# vector helpers (numpy)
# --------------------------------------------------------------------------------------------


def unit_rows(v: np.ndarray) -> np.ndarray:
    """The rows of ``v`` (..., 3) scaled to unit length (zero rows stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def row_cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays; for the small arrays of one loop several
    times faster than ``np.cross``, whose set-up dominates at that size."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def plane_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows e1, e2 with e1 x e2 = n (CCW in the plane = facing n): the
    rows :func:`plane_bases` gives for ``n`` (3,), bit for bit (the same operations in the
    same order, on scalars: one loop's basis is too small for arrays to pay)."""
    n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
    a0, a1 = (1.0, 0.0) if abs(n0) < 0.9 else (0.0, 1.0)
    d = ((0.0 + a0 * n0) + a1 * n1) + 0.0 * n2  # (numpy's sum of a row: left to right from 0)
    v0, v1, v2 = a0 - d * n0, a1 - d * n1, 0.0 - d * n2
    length = math.sqrt(((0.0 + v0 * v0) + v1 * v1) + v2 * v2)
    e0, e1, e2 = (v0 / length, v1 / length, v2 / length) if length > 0 else (0.0, 0.0, 0.0)
    return np.array([[e0, e1, e2], [n1 * e2 - n2 * e1, n2 * e0 - n0 * e2, n0 * e1 - n1 * e0]])


def plane_bases(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane basis of each unit row of ``n`` (r, 3): rows e1 (r, 3) and e2 (r, 3) with
    e1 x e2 = n, e1 in the plane of n and the x axis (the y axis where n is near x)."""
    a = np.zeros_like(n)
    x_ok = np.abs(n[:, 0]) < 0.9
    a[x_ok, 0] = 1.0
    a[~x_ok, 1] = 1.0
    e1 = unit_rows(a - (a * n).sum(axis=1)[:, None] * n)
    return e1, row_cross(n, e1)


def triangle_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(t, 3): the area vectors (twice the area times the unit normal) of ``tris`` (t, 3)."""
    a = points[tris[:, 0]]
    return row_cross(points[tris[:, 1]] - a, points[tris[:, 2]] - a)


def sin2_min_angle(points: np.ndarray, tris: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(t,): the squared sine of each triangle's smallest angle, from its area vector
    ``normals`` (t, 3) (0 for a triangle without length)."""
    p = points[tris]
    l2 = np.sort(((p - p[:, [1, 2, 0]]) ** 2).sum(axis=2), axis=1)
    longest = l2[:, 1] * l2[:, 2]
    return np.divide((normals**2).sum(axis=1), longest, out=np.zeros(len(tris)), where=longest > 0)
