"""Ball pivoting: seed triangles, front propagation by pivoting, passes with growing balls.

The front propagation is inherently sequential (each triangle changes the front the next
pivot sees), so it runs as one compiled numba kernel per pass. Everything around it (the
spatial grid, capacities, statistics) is vectorized numpy.

Data structures inside the kernel
---------------------------------
* ``faces (F, 3) int32``: output triangles, counter-clockwise seen from the normal side.
* Edges ``ev (E, 2) int32``: the edge as directed in the first face that used it, with
  ``eopp (E,)`` that face's third vertex and ``enf (E,)`` the number of faces (1 = front
  edge, 2 = interior). Each vertex keeps a singly linked list of its incident edges
  (``vhead (n,)`` and ``enext (E, 2)``), so finding an edge walks a handful of entries.
* A FIFO ring buffer of front edges to pivot.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from .config import TOLERANCES, Settings
from .geometry import triangle_edges

__all__ = ["PivotPass", "PivotResult", "ball_pivot"]

logger = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class PivotPass:
    """Statistics of one pivoting pass."""

    diameter: float
    triangles_added: int
    seeds: int


@dataclass(frozen=True)
class PivotResult:
    """Output of :func:`ball_pivot`.

    Attributes
    ----------
    faces : (m, 3) int32
        Triangles (initial faces first), counter-clockwise seen from the normal side.
    passes : list of PivotPass
    boundary_edges : int
        Edges used by one triangle only (-1: not counted).
    """

    faces: np.ndarray
    passes: list[PivotPass]
    boundary_edges: int = -1


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class _Grid:
    origin: np.ndarray  # (3,) float64
    cell: float
    dims: np.ndarray  # (3,) int64
    keys: np.ndarray  # (h, 2) int64 hash table of occupied cells: (cell key, cell number) or (-1, -1)
    starts: np.ndarray  # (c + 1,) int64 offsets into order, by cell number
    order: np.ndarray  # (n,) int64 point indices sorted by cell key
    #: (c, 9, 2) int64: for each occupied cell, the ranges in ``order`` of its 27 neighbours, one
    #: per row of three cells along x (consecutive keys, so their points are contiguous)
    rows: np.ndarray


#: Fibonacci hashing multiplier (2^64 / golden ratio)
_HASH_MULTIPLIER = np.uint64(11400714819323198485)


@numba.njit(cache=True, inline="always")
def _hash_slot(key, mask):
    return np.int64(((np.uint64(key) * _HASH_MULTIPLIER) >> np.uint64(32)) & np.uint64(mask))


@numba.njit(cache=True, nogil=True)
def _fill_hash(table, cell_keys):
    mask = table.shape[0] - 1
    for c in range(cell_keys.shape[0]):
        h = _hash_slot(cell_keys[c], mask)
        while table[h, 0] >= 0:
            h = (h + 1) & mask
        table[h, 0] = cell_keys[c]
        table[h, 1] = c


def _build_grid(points: np.ndarray, cell: float) -> _Grid:
    """Uniform grid over the points with cubic cells of side ``cell``.

    Occupied cells are found through an open-addressing hash table: one or two probes per
    lookup instead of a binary search over all cells, for the 27 lookups of every pivot."""
    origin = points.min(axis=0) - cell
    ijk = np.floor((points - origin) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 2
    keys = ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])
    del ijk
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    del keys
    # the keys are sorted: a run starts where the key changes (no second sort as in np.unique)
    new_run = np.empty(len(sorted_keys), bool)
    new_run[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new_run[1:])
    starts = np.flatnonzero(new_run)
    uniq = sorted_keys[starts]
    starts = np.append(starts, len(points)).astype(np.int64)
    size = 1 << max(4, int(np.ceil(np.log2(2 * len(uniq) + 1))))  # load factor at most 1/2
    table = np.full((size, 2), -1, np.int64)
    _fill_hash(table, uniq.astype(np.int64))
    # one lookup of the midpoint's cell then gives all 27 neighbours in 9 ranges, instead of
    # 27 hash probes (random memory accesses) per pivot; occupied cells never touch the
    # grid's border (it has a free layer), so key +- 1 stays in the row
    rows = np.empty((len(uniq), 9, 2), np.int64)
    for r, (dj, dk) in enumerate((dj, dk) for dj in (-1, 0, 1) for dk in (-1, 0, 1)):
        centre = uniq + dims[0] * (dj + dims[1] * dk)
        rows[:, r, 0] = starts[np.searchsorted(uniq, centre - 1, side="left")]
        rows[:, r, 1] = starts[np.searchsorted(uniq, centre + 1, side="right")]
    return _Grid(origin, float(cell), dims.astype(np.int64), table, starts, order.astype(np.int64), rows)


# --------------------------------------------------------------------------- kernel helpers


@numba.njit(cache=True, inline="always")
def _cell_of(x, y, z, origin, cell):
    return (
        np.int64(math.floor((x - origin[0]) / cell)),
        np.int64(math.floor((y - origin[1]) / cell)),
        np.int64(math.floor((z - origin[2]) / cell)),
    )


@numba.njit(cache=True, inline="always")
def _cell_number(i, j, k, dims, keys):
    """Number of the occupied cell (i, j, k), or -1 when it is empty or out of bounds."""
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return -1
    key = i + dims[0] * (j + dims[1] * k)
    mask = keys.shape[0] - 1
    h = _hash_slot(key, mask)
    while True:
        stored = keys[h, 0]
        if stored == key:
            return keys[h, 1]
        if stored < 0:
            return -1
        h = (h + 1) & mask


@numba.njit(cache=True, inline="always")
def _cell_range(i, j, k, dims, keys, starts):
    """Range in ``order`` of the points in cell (i, j, k); empty when out of bounds."""
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return 0, 0
    key = i + dims[0] * (j + dims[1] * k)
    mask = keys.shape[0] - 1
    h = _hash_slot(key, mask)
    while True:
        stored = keys[h, 0]
        if stored == key:
            c = keys[h, 1]
            return starts[c], starts[c + 1]
        if stored < 0:
            return 0, 0
        h = (h + 1) & mask


@numba.njit(cache=True, inline="always")
def _block_range(here, r, ci, cj, ck, dims, keys, starts, rows):
    """Range in ``order`` of block ``r`` of the 27 cells around cell (ci, cj, ck).

    ``here`` is that cell's number (:func:`_cell_number`). When it is occupied its table
    gives the neighbours in 9 blocks (rows of three cells along x); when it is empty each
    of the 27 cells is a block, looked up on its own. Loop ``r`` over
    ``range(9 if here >= 0 else 27)``."""
    if here >= 0:
        return rows[here, r, 0], rows[here, r, 1]
    return _cell_range(ci + r // 9 - 1, cj + (r // 3) % 3 - 1, ck + r % 3 - 1, dims, keys, starts)


@numba.njit(cache=True, inline="always")
def _circumcenter(P, i, j, k):
    """Circumcenter, squared circumradius and unnormalised normal (pj-pi)x(pk-pi)."""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, i, j, k)
    n2 = nx * nx + ny * ny + nz * nz
    a2 = ax * ax + ay * ay + az * az
    b2 = bx * bx + by * by + bz * bz
    if n2 <= 1e-24 * a2 * b2 or n2 == 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    # ((|a|^2 b - |b|^2 a) x (a x b)) / (2 |a x b|^2)
    wx = a2 * bx - b2 * ax
    wy = a2 * by - b2 * ay
    wz = a2 * bz - b2 * az
    cx = (wy * nz - wz * ny) / (2.0 * n2)
    cy = (wz * nx - wx * nz) / (2.0 * n2)
    cz = (wx * ny - wy * nx) / (2.0 * n2)
    r2 = cx * cx + cy * cy + cz * cz
    return True, P[i, 0] + cx, P[i, 1] + cy, P[i, 2] + cz, r2, nx, ny, nz


@numba.njit(cache=True, inline="always")
def _ball_center(P, i, j, k, radius, side):
    """Center of the ball of ``radius`` through points i, j, k on the ``side`` (+1/-1) of
    the oriented normal (pj-pi)x(pk-pi). Returns ok, center, unit normal."""
    ok, cx, cy, cz, r2, nx, ny, nz = _circumcenter(P, i, j, k)
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    h2 = radius * radius - r2
    if h2 < 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx /= nl
    ny /= nl
    nz /= nl
    h = side * math.sqrt(h2)
    return True, cx + h * nx, cy + h * ny, cz + h * nz, nx, ny, nz


@numba.njit(cache=True, inline="always")
def _find_edge(vhead, ev, enext, a, b):
    e = vhead[a]
    while e >= 0:
        if ev[e, 0] == a:
            if ev[e, 1] == b:
                return e
            e = enext[e, 0]
        else:
            if ev[e, 0] == b:
                return e
            e = enext[e, 1]
    return -1


@numba.njit(cache=True, inline="always")
def _on_front(vhead, ev, enext, enf, v):
    """True when vertex v has an incident edge used by only one face."""
    e = vhead[v]
    while e >= 0:
        if enf[e] == 1:
            return True
        e = enext[e, 0] if ev[e, 0] == v else enext[e, 1]
    return False


@numba.njit(cache=True)
def _new_edge(a, b, opp, ev, eopp, enf, enext, vhead, counters):
    e = counters[1]
    counters[1] += 1
    ev[e, 0] = a
    ev[e, 1] = b
    eopp[e] = opp
    enf[e] = 1
    enext[e, 0] = vhead[a]
    vhead[a] = e
    enext[e, 1] = vhead[b]
    vhead[b] = e
    return e


@numba.njit(cache=True)
def _push(queue, inq, counters, e):
    # counters: [n_faces, n_edges, q_head, q_size]
    if inq[e]:
        return
    cap = queue.shape[0]
    queue[(counters[2] + counters[3]) % cap] = e
    counters[3] += 1
    inq[e] = True


@numba.njit(cache=True)
def _add_face(a, b, c, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq):
    """Append triangle (a, b, c); glue to existing front edges, create the others."""
    f = counters[0]
    faces[f, 0] = a
    faces[f, 1] = b
    faces[f, 2] = c
    counters[0] += 1
    for t in range(3):
        u = a if t == 0 else (b if t == 1 else c)
        w = b if t == 0 else (c if t == 1 else a)
        o = c if t == 0 else (a if t == 1 else b)
        e = _find_edge(vhead, ev, enext, u, w)
        if e >= 0:
            enf[e] = 2
            eopp2[e] = o
        else:
            e = _new_edge(u, w, o, ev, eopp, enf, enext, vhead, counters)
            _push(queue, inq, counters, e)


@numba.njit(cache=True, inline="always")
def _inside_wedge(P, v, p, q, dx, dy, dz):
    """Does direction d from v point into triangle (v, p, q) (strictly, near its plane)?"""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, v, p, q)
    # a x d and d x b must both point along the face normal
    s1 = nx * (ay * dz - az * dy) + ny * (az * dx - ax * dz) + nz * (ax * dy - ay * dx)
    s2 = nx * (dy * bz - dz * by) + ny * (dz * bx - dx * bz) + nz * (dx * by - dy * bx)
    if s1 <= 0.0 or s2 <= 0.0:
        return False
    # only directions close to the face's plane overlap it; steep ones pass above or below
    nl2 = nx * nx + ny * ny + nz * nz
    d2 = dx * dx + dy * dy + dz * dz
    h = nx * dx + ny * dy + nz * dz
    return h * h < 0.5 * nl2 * d2


@numba.njit(cache=True)
def _sector_free(P, v, w, vhead, ev, eopp, eopp2, enf, enext):
    """True when the new edge v-w does not run into any face around v."""
    dx = P[w, 0] - P[v, 0]
    dy = P[w, 1] - P[v, 1]
    dz = P[w, 2] - P[v, 2]
    e = vhead[v]
    while e >= 0:
        s = 0 if ev[e, 0] == v else 1
        # faces (ev0, ev1, eopp) and (ev1, ev0, eopp2), each seen from v as (v, p, q) CCW
        if s == 0:
            if _inside_wedge(P, v, ev[e, 1], eopp[e], dx, dy, dz):
                return False
            if enf[e] == 2 and _inside_wedge(P, v, eopp2[e], ev[e, 1], dx, dy, dz):
                return False
        else:
            if _inside_wedge(P, v, eopp[e], ev[e, 0], dx, dy, dz):
                return False
            if enf[e] == 2 and _inside_wedge(P, v, ev[e, 0], eopp2[e], dx, dy, dz):
                return False
        e = enext[e, s]
    return True


@numba.njit(cache=True)
def _wedge_clear(P, N, v, p, q, vhead, ev, enext):
    """True when no edge at v runs into the new face's corner (v, p, q).

    The sector test on the new edges alone misses a new corner that swallows a whole old one
    (both new edges pass beside the old face while its edges lie inside the new corner).
    Directions are compared in v's tangent plane: the corner's own plane tilts wherever v or
    a neighbour lies off the surface by noise, and would show neighbours inside it that are not."""
    ax, ay, az, bx, by, bz, fx, fy, fz = triangle_edges(P, v, p, q)
    nx = N[v, 0]
    ny = N[v, 1]
    nz = N[v, 2]
    if nx * fx + ny * fy + nz * fz < 0.0:  # the face was made by the rotated ball
        nx = -nx
        ny = -ny
        nz = -nz
    # corner sides in the tangent plane; the corner is convex and turns a -> b around n
    ha = ax * nx + ay * ny + az * nz
    ax -= ha * nx
    ay -= ha * ny
    az -= ha * nz
    hb = bx * nx + by * ny + bz * nz
    bx -= hb * nx
    by -= hb * ny
    bz -= hb * nz
    if nx * (ay * bz - az * by) + ny * (az * bx - ax * bz) + nz * (ax * by - ay * bx) <= 0.0:
        return True  # corner degenerate or reflex in projection: nothing to compare
    e = vhead[v]
    while e >= 0:
        s = 0 if ev[e, 0] == v else 1
        w = ev[e, 1 - s]
        if w != p and w != q:
            dx = P[w, 0] - P[v, 0]
            dy = P[w, 1] - P[v, 1]
            dz = P[w, 2] - P[v, 2]
            h = dx * nx + dy * ny + dz * nz
            d2 = dx * dx + dy * dy + dz * dz
            if h * h < 0.5 * d2:  # steep edges pass above or below
                dx -= h * nx
                dy -= h * ny
                dz -= h * nz
                s1 = nx * (ay * dz - az * dy) + ny * (az * dx - ax * dz) + nz * (ax * dy - ay * dx)
                s2 = nx * (dy * bz - dz * by) + ny * (dz * bx - dx * bz) + nz * (dx * by - dy * bx)
                if s1 > 0.0 and s2 > 0.0:
                    return False
        e = enext[e, s]
    return True


@numba.njit(cache=True)
def _face_allowed(P, N, a, b, k, vhead, ev, eopp, eopp2, enext, enf):
    """Can triangle (a, b, k) be added without breaking edge-manifoldness or orientation,
    and without overlapping the faces around its vertices?

    It contains the directed edges a->b, b->k, k->a; any of them that already exists must be
    a front edge directed the other way (so the new face glues onto it). Each edge it adds
    must leave both its vertices through a free sector."""
    if vhead[k] >= 0 and not _on_front(vhead, ev, enext, enf, k):
        return False
    for t in range(3):
        u = a if t == 0 else (b if t == 1 else k)
        w = b if t == 0 else (k if t == 1 else a)
        e = _find_edge(vhead, ev, enext, u, w)
        if e >= 0:
            if enf[e] != 1 or ev[e, 0] != w:
                return False
        elif vhead[u] >= 0 and vhead[w] >= 0:
            if not _sector_free(P, u, w, vhead, ev, eopp, eopp2, enf, enext):
                return False
            if not _sector_free(P, w, u, vhead, ev, eopp, eopp2, enf, enext):
                return False
        elif vhead[u] >= 0:
            if not _sector_free(P, u, w, vhead, ev, eopp, eopp2, enf, enext):
                return False
        elif vhead[w] >= 0:
            if not _sector_free(P, w, u, vhead, ev, eopp, eopp2, enf, enext):
                return False
    if vhead[a] >= 0 and not _wedge_clear(P, N, a, b, k, vhead, ev, enext):
        return False
    if vhead[b] >= 0 and not _wedge_clear(P, N, b, k, a, vhead, ev, enext):
        return False
    if vhead[k] >= 0 and not _wedge_clear(P, N, k, a, b, vhead, ev, enext):
        return False
    return True


@numba.njit(cache=True, inline="always")
def _turn(y, x, eps):
    """How far the ball turns to reach direction (x, y), as a number in [0, 4) growing with
    the angle over [0, 2 pi) (a "diamond angle": a division instead of an arc tangent; only
    the order of the candidates matters). Angles within ``eps`` below zero count as zero."""
    if y >= 0.0:
        if x >= 0.0:
            return 0.0 if y == 0.0 else y / (x + y)
        return 1.0 + (-x) / (y - x)
    if x > 0.0 and -y <= eps * x:
        return 0.0  # just behind the start: numerically the start
    if x <= 0.0:
        return 2.0 + (-y) / (-x - y)
    return 3.0 + x / (x - y)


@numba.njit(cache=True)
def _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, side, min_agree, fold_cos, eps):
    """Pivot the ball around front edge e; return the first point it hits (or -1).

    The edge a->b belongs to face (a, b, c); the new face is (b, a, k). With side=+1 the
    ball is on the normal side; with side=-1 it rests on the other side and rolls the
    opposite way (the "rotated" ball). The first point hit is taken only when at least
    ``min_agree`` of the new triangle's three vertex normals face its side: all three for
    the normal-side ball; two for the rotated one, which thus bridges a flipped normal but
    does not creep on along the far sheet of a thin part (whose normals all face away)."""
    a = ev[e, 0]
    b = ev[e, 1]
    c = eopp[e]
    ok, c0x, c0y, c0z, n0x, n0y, n0z = _ball_center(P, a, b, c, radius, side)
    if not ok:
        return -1
    mx = 0.5 * (P[a, 0] + P[b, 0])
    my = 0.5 * (P[a, 1] + P[b, 1])
    mz = 0.5 * (P[a, 2] + P[b, 2])
    ux = P[b, 0] - P[a, 0]
    uy = P[b, 1] - P[a, 1]
    uz = P[b, 2] - P[a, 2]
    ul = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux = side * ux / ul
    uy = side * uy / ul
    uz = side * uz / ul
    v0x = c0x - mx
    v0y = c0y - my
    v0z = c0z - mz
    reach2 = 4.0 * radius * radius
    # the ball's centre runs on a circle of radius h0 around the edge: only points within
    # one radius of that circle can be touched (a cheap test before the exact one)
    h0sq = v0x * v0x + v0y * v0y + v0z * v0z
    r2_loose = radius * radius * (1.0 + 1e-6)
    ci, cj, ck = _cell_of(mx, my, mz, origin, cell)
    best = -1
    best_angle = 1e300
    best_agrees = False
    here = _cell_number(ci, cj, ck, dims, keys)
    for r in range(9 if here >= 0 else 27):
        lo, hi = _block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            k = order[s]
            if k == a or k == b or k == c:
                continue
            dx = P[k, 0] - mx
            dy = P[k, 1] - my
            dz = P[k, 2] - mz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > reach2:
                continue
            # distance to the circle <= r  <=>  d2 + h0^2 - r^2 <= 2 h0 |w|, with w the
            # part of (k - m) across the edge
            t = dx * ux + dy * uy + dz * uz
            lhs = d2 + h0sq - r2_loose
            if lhs > 0.0 and lhs * lhs > 4.0 * h0sq * (d2 - t * t):
                continue
            ok, c1x, c1y, c1z, n1x, n1y, n1z = _ball_center(P, b, a, k, radius, side)
            if not ok:
                continue
            # never fold back onto the face we pivot from
            if n1x * n0x + n1y * n0y + n1z * n0z < fold_cos:
                continue
            v1x = c1x - mx
            v1y = c1y - my
            v1z = c1z - mz
            sin_t = ux * (v0y * v1z - v0z * v1y) + uy * (v0z * v1x - v0x * v1z) + uz * (v0x * v1y - v0y * v1x)
            cos_t = v0x * v1x + v0y * v1y + v0z * v1z
            angle = _turn(sin_t, cos_t, eps)
            if angle < best_angle or (angle == best_angle and k < best):
                best_angle = angle
                best = k
                # how many of the three vertex normals face the new triangle's side
                # (only the first point hit counts, so only it is looked at)
                agree = (
                    (n1x * N[k, 0] + n1y * N[k, 1] + n1z * N[k, 2] > 0.0)
                    + (n1x * N[a, 0] + n1y * N[a, 1] + n1z * N[a, 2] > 0.0)
                    + (n1x * N[b, 0] + n1y * N[b, 1] + n1z * N[b, 2] > 0.0)
                )
                best_agrees = agree >= min_agree
    # the first point the ball touches decides; if its normal disagrees the ball is blocked
    if best >= 0 and not best_agrees:
        return -1
    return best


@numba.njit(cache=True)
def _close_ear(P, N, e, radius, ev, eopp, eopp2, enf, enext, vhead, fold_cos):
    """Close the front at edge e = a->b with a neighbouring front vertex.

    Candidates are x with a front edge b->x and y with a front edge y->a: the triangle
    (b, a, x) or (b, a, y) then glues onto two front edges at once. It is taken when a ball
    of ``radius`` fits through it, its normal agrees with the vertex normals and it does not
    fold back onto the faces it joins. Returns the chosen vertex or -1."""
    a = ev[e, 0]
    b = ev[e, 1]
    c = eopp[e]
    ok, _, _, _, n0x, n0y, n0z = _ball_center(P, a, b, c, radius, 1.0)
    if not ok:
        return -1
    best = -1
    best_r2 = 1e300
    for end in range(2):
        v = b if end == 0 else a
        f = vhead[v]
        while f >= 0:
            side = 0 if ev[f, 0] == v else 1
            nxt = enext[f, side]
            # b->x leaves b (side 0); y->a enters a (side 1)
            if f != e and enf[f] == 1 and side == end:
                k = ev[f, 1] if end == 0 else ev[f, 0]
                ok, _, _, _, r2, nx, ny, nz = _circumcenter(P, b, a, k)
                # a triangular hole (all three edges on the front) closes whatever its size
                closes = (_find_edge(vhead, ev, enext, k, a) if end == 0 else _find_edge(vhead, ev, enext, b, k)) >= 0
                if ok and (r2 <= radius * radius or closes) and (r2 < best_r2 or (r2 == best_r2 and k < best)):
                    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
                    nx /= nl
                    ny /= nl
                    nz /= nl
                    sx = N[a, 0] + N[b, 0] + N[k, 0]
                    sy = N[a, 1] + N[b, 1] + N[k, 1]
                    sz = N[a, 2] + N[b, 2] + N[k, 2]
                    # the face on the other glued edge must not fold either
                    g = eopp[f]
                    ok2, _, _, _, _, gx, gy, gz = _circumcenter(P, ev[f, 0], ev[f, 1], g)
                    if ok2:
                        gl = math.sqrt(gx * gx + gy * gy + gz * gz)
                        fold2 = (nx * gx + ny * gy + nz * gz) / gl
                    else:
                        fold2 = 1.0
                    if (
                        nx * sx + ny * sy + nz * sz > 0.0
                        and nx * n0x + ny * n0y + nz * n0z >= fold_cos
                        and fold2 >= fold_cos
                        and _face_allowed(P, N, b, a, k, vhead, ev, eopp, eopp2, enext, enf)
                    ):
                        best = k
                        best_r2 = r2
            f = nxt
    return best


@numba.njit(cache=True)
def _ball_is_empty(P, cx, cy, cz, radius, i, j, k, origin, cell, dims, keys, starts, rows, order, margin):
    lim = (radius * (1.0 - margin)) ** 2
    ci, cj, ck = _cell_of(cx, cy, cz, origin, cell)
    here = _cell_number(ci, cj, ck, dims, keys)
    for r in range(9 if here >= 0 else 27):
        lo, hi = _block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            q = order[s]
            if q == i or q == j or q == k:
                continue
            dx = P[q, 0] - cx
            dy = P[q, 1] - cy
            dz = P[q, 2] - cz
            if dx * dx + dy * dy + dz * dz < lim:
                return False
    return True


@numba.njit(cache=True)
def _find_seed(P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, seed_agreement, nb, nbd):
    """A seed triangle at unused vertex v: two unused neighbours, normals agreeing, an
    empty ball on the normal side. Returns (v, u, w) counter-clockwise or (-1, -1, -1)."""
    reach2 = 4.0 * radius * radius
    ci, cj, ck = _cell_of(P[v, 0], P[v, 1], P[v, 2], origin, cell)
    count = 0
    # the neighbourhood's normals must agree with the seed on average (not only its three
    # vertices), so that a few flipped normals cannot start a whole component inside out
    rx = 0.0
    ry = 0.0
    rz = 0.0
    n_ref = 0
    here = _cell_number(ci, cj, ck, dims, keys)
    for r in range(9 if here >= 0 else 27):
        lo, hi = _block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            q = order[s]
            dx = P[q, 0] - P[v, 0]
            dy = P[q, 1] - P[v, 1]
            dz = P[q, 2] - P[v, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > reach2:
                continue
            rx += N[q, 0]
            ry += N[q, 1]
            rz += N[q, 2]
            n_ref += 1
            if q == v or vhead[q] >= 0 or d2 == 0.0:
                continue
            if count < nb.shape[0]:
                # insertion into the distance-sorted neighbour list (ties by index)
                pos = count
                while pos > 0 and (nbd[pos - 1] > d2 or (nbd[pos - 1] == d2 and nb[pos - 1] > q)):
                    nb[pos] = nb[pos - 1]
                    nbd[pos] = nbd[pos - 1]
                    pos -= 1
                nb[pos] = q
                nbd[pos] = d2
                count += 1
    for x in range(count):
        for y in range(x + 1, count):
            u = nb[x]
            w = nb[y]
            ok, cx, cy, cz, nx, ny, nz = _ball_center(P, v, u, w, radius, 1.0)
            if not ok:
                continue
            sx = N[v, 0] + N[u, 0] + N[w, 0]
            sy = N[v, 1] + N[u, 1] + N[w, 1]
            sz = N[v, 2] + N[u, 2] + N[w, 2]
            if nx * sx + ny * sy + nz * sz < 0.0:
                u, w = w, u
                ok, cx, cy, cz, nx, ny, nz = _ball_center(P, v, u, w, radius, 1.0)
            if (
                nx * rx + ny * ry + nz * rz <= seed_agreement * n_ref
                or nx * N[v, 0] + ny * N[v, 1] + nz * N[v, 2] <= 0.0
                or nx * N[u, 0] + ny * N[u, 1] + nz * N[u, 2] <= 0.0
                or nx * N[w, 0] + ny * N[w, 1] + nz * N[w, 2] <= 0.0
            ):
                continue
            if _ball_is_empty(P, cx, cy, cz, radius, v, u, w, origin, cell, dims, keys, starts, rows, order, margin):
                return v, u, w
    return -1, -1, -1


@numba.njit(cache=True, nogil=True)
def _run_pass(
    P,
    N,
    radius,
    origin,
    cell,
    dims,
    keys,
    starts,
    rows,
    order,
    faces,
    ev,
    eopp,
    eopp2,
    enf,
    enext,
    vhead,
    counters,
    queue,
    inq,
    rotate,
    fold_cos,
    eps,
    margin,
    max_neighbors,
):
    """One pass at one ball radius: pivot every front edge, then seed new components.

    Runs without the GIL, so regions can be pivoted by parallel threads.
    Returns (triangles added, seeds, status) with status 1 when the preallocated capacity
    ran out (the caller grows the arrays and starts over)."""
    n = P.shape[0]
    start_faces = counters[0]
    n_seeds = 0
    nb = np.empty(max_neighbors, dtype=np.int64)
    nbd = np.empty(max_neighbors, dtype=np.float64)
    # every current front edge gets another chance with this ball
    for e in range(counters[1]):
        if enf[e] == 1:
            _push(queue, inq, counters, e)
    seed_cursor = 0
    while True:
        while counters[3] > 0:
            e = queue[counters[2]]
            counters[2] = (counters[2] + 1) % queue.shape[0]
            counters[3] -= 1
            inq[e] = False
            if enf[e] != 1:
                continue
            if counters[0] + 1 > faces.shape[0] or counters[1] + 2 > ev.shape[0]:
                return counters[0] - start_faces, n_seeds, 1
            a = ev[e, 0]
            b = ev[e, 1]
            k = _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, 1.0, 3, fold_cos, eps)
            if k < 0 and rotate:
                k = _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, -1.0, 2, fold_cos, eps)
            if k < 0 or not _face_allowed(P, N, b, a, k, vhead, ev, eopp, eopp2, enext, enf):
                k = _close_ear(P, N, e, radius, ev, eopp, eopp2, enf, enext, vhead, fold_cos)
                if k < 0:
                    continue
            _add_face(b, a, k, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq)
        # the front is exhausted: look for a seed among the unused points (grid order keeps
        # consecutive seeds close together)
        found = False
        while seed_cursor < n:
            v = order[seed_cursor]
            if vhead[v] < 0:
                s0, s1, s2 = _find_seed(P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, 0.3, nb, nbd)
                if s0 >= 0:
                    if counters[0] + 1 > faces.shape[0] or counters[1] + 3 > ev.shape[0]:
                        return counters[0] - start_faces, n_seeds, 1
                    _add_face(s0, s1, s2, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq)
                    n_seeds += 1
                    found = True
                    break
            seed_cursor += 1
        if not found:
            break
    return counters[0] - start_faces, n_seeds, 0


@numba.njit(cache=True, nogil=True)
def _load_faces(init, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq):
    """Enter the given faces into the edge structure; returns 1 when the capacity ran out."""
    for f in range(init.shape[0]):
        if counters[0] + 1 > faces.shape[0] or counters[1] + 3 > ev.shape[0]:
            return 1
        _add_face(init[f, 0], init[f, 1], init[f, 2], faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq)
    # initial faces are given; their edges get pivoted at the start of each pass instead
    counters[2] = 0
    counters[3] = 0
    inq[:] = False
    return 0


# --------------------------------------------------------------------------- driver

#: points per region of the parallel first pass (the region count depends on the cloud only,
#: never on the number of threads, so that the output does not either)
REGION_POINTS: int = Settings.region_points
#: most regions of the parallel first pass
MAX_REGIONS = 16


def _new_state(n: int, face_cap: int, edge_cap: int) -> tuple[np.ndarray, ...]:
    """Empty kernel state for ``n`` vertices: (faces, ev, eopp, eopp2, enf, enext, vhead,
    counters, queue, inq), shapes as in the module docstring."""
    return (
        np.empty((face_cap, 3), np.int32),
        np.empty((edge_cap, 2), np.int32),
        np.empty(edge_cap, np.int32),
        np.full(edge_cap, -1, np.int32),
        np.zeros(edge_cap, np.int8),
        np.empty((edge_cap, 2), np.int32),
        np.full(n, -1, np.int32),
        np.zeros(4, np.int64),
        np.empty(edge_cap, np.int32),
        np.zeros(edge_cap, np.bool_),
    )


def _pass(points, normals, radius: float, grid: _Grid, state, rotate_ball: bool, max_neighbors: int):
    """One :func:`_run_pass` call on a kernel state; returns (triangles added, seeds, status)."""
    return _run_pass(
        points,
        normals,
        radius,
        grid.origin,
        grid.cell,
        grid.dims,
        grid.keys,
        grid.starts,
        grid.rows,
        grid.order,
        *state,
        rotate_ball,
        -0.5,
        TOLERANCES.angle_epsilon,
        TOLERANCES.empty_ball_margin,
        max_neighbors,
    )


def _cell_sorted(
    points: np.ndarray, normals: np.ndarray, cell: float
) -> tuple[np.ndarray, _Grid, np.ndarray, np.ndarray]:
    """The points sorted by cell of a grid of ``cell``: the neighbours every pivot visits then
    lie close together in memory (several times fewer cache misses on large clouds).

    Returns
    -------
    perm : (n,) int64
        Input index of each sorted point.
    grid : _Grid
        The grid over the sorted points (its order is the identity).
    points, normals : (n, 3) float64
        Sorted copies.
    """
    grid = _build_grid(points, cell)
    perm = grid.order
    grid = _Grid(grid.origin, grid.cell, grid.dims, grid.keys, grid.starts, np.arange(len(points), dtype=np.int64), grid.rows)
    # np.take: several times faster than fancy indexing for rows
    return perm, grid, np.take(points, perm, axis=0), np.take(normals, perm, axis=0)


def _split_regions(points: np.ndarray, n_regions: int, band: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Slabs of about equal point counts along the longest axis.

    Parameters
    ----------
    points : (n, 3) float64
    n_regions : int
    band : float
        Points closer than this to a cut between slabs are marked.

    Returns
    -------
    list of (sub, near)
        ``sub (m,) int32``: the slab's points, in input order; ``near (m,) bool``: those
        within ``band`` of a cut. Empty slabs (many equal coordinates) are left out.
    """
    axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
    c = np.ascontiguousarray(points[:, axis])
    n = len(c)
    kth = [n * r // n_regions for r in range(1, n_regions)]
    cuts = np.partition(c, kth)[kth]
    region = np.searchsorted(cuts, c, side="right").astype(np.int16)
    by_region = np.argsort(region, kind="stable")  # radix sort of small integers
    bounds = np.searchsorted(region[by_region], np.arange(n_regions + 1))
    del region
    out = []
    for r in range(n_regions):
        sub = by_region[bounds[r] : bounds[r + 1]].astype(np.int32)
        if len(sub) < 3:
            continue
        cs = c[sub]
        near = np.zeros(len(sub), bool)
        if r > 0:
            near |= cs < cuts[r - 1] + band
        if r < n_regions - 1:
            near |= cs > cuts[r] - band
        out.append((sub, near))
    return out


@dataclass(frozen=True)
class _RegionMesh:
    """A region's kept triangles with their edge structure (see the module docstring).

    Vertex numbers are the whole (sorted) cloud's; edge numbers are the region's own."""

    sub: np.ndarray  # (m,) int32 the region's points, in the region's cell order
    faces: np.ndarray  # (f, 3) int32
    edges: tuple[np.ndarray, ...]  # ev (e, 2), eopp (e,), eopp2 (e,), enf (e,), enext (e, 2), vhead (m,)
    seeds: int


def _pivot_region(
    points: np.ndarray,
    normals: np.ndarray,
    sub: np.ndarray,
    near: np.ndarray,
    diameter: float,
    rotate_ball: bool,
    max_neighbors: int,
    rank: Future,
) -> _RegionMesh:
    """First pass on one slab alone; keeps the triangles away from the slab's cuts.

    A kept triangle has no vertex within one ball diameter of a cut, so every point its
    ball can contain lies in the slab: it is valid for the whole cloud, and the slabs'
    triangles neither overlap nor share a vertex. The slab's own border triangles are left
    out: built as if the surface ended at the cut, they would leave ragged fronts that the
    pass over all points could not always close; without them it meets clean borders.
    The kept triangles' edge structure is built here too, in parallel with the other
    regions, and only copied into the whole cloud's.

    Parameters
    ----------
    points, normals : (n, 3) float64
        The whole cloud, in input order.
    sub : (m,) int32
        The slab's points.
    near : (m,) bool
        Those within the band along a cut.
    rank : Future of (n,) int32
        Where each input point goes in the whole cloud's cell order; computed while the
        regions run, needed only for their results.
    """
    order, grid, ps, ns = _cell_sorted(np.take(points, sub, axis=0), np.take(normals, sub, axis=0), diameter)
    sub, near = sub[order], near[order]
    del order
    m = len(sub)
    factor = 1.0
    while True:
        state = _new_state(m, int(factor * (2.2 * m + 64)), int(factor * (3.3 * m + 96)))
        _, seeds, status = _pass(ps, ns, 0.5 * diameter, grid, state, rotate_ball, max_neighbors)
        if not status:
            break
        factor *= 2.0
    del grid, ps, ns
    faces = state[0][: state[7][0]]
    del state
    faces = np.ascontiguousarray(faces[~near[faces].any(axis=1)])
    # a face set has at most 1.5 edges per face plus half its boundary edges
    edge_cap = int(1.6 * len(faces)) + 96
    while True:
        state = _new_state(m, len(faces), edge_cap)
        if not _load_faces(faces, *state):
            break
        edge_cap *= 2
    ne = int(state[7][1])
    ev, eopp, eopp2, enf, enext, vhead = state[1:7]
    # vertex numbers of the whole cloud already here, in parallel with the other regions
    sub = rank.result()[sub]
    edges = (
        sub[ev[:ne]],
        sub[eopp[:ne]],
        np.where(eopp2[:ne] >= 0, sub[eopp2[:ne]], -1),
        enf[:ne].copy(),
        enext[:ne].copy(),
        vhead,
    )
    return _RegionMesh(sub, sub[faces], edges, int(seeds))


def _merge_region(state: tuple[np.ndarray, ...], region: _RegionMesh, f0: int, e0: int) -> None:
    """Copy a region's faces and edges into the whole cloud's kernel state at faces ``f0``
    and edges ``e0`` on (the counters are the caller's to set).

    The result is what :func:`_load_faces` would build from the regions' faces in order
    (regions share no vertex, so none of their edges meet): only edge numbers move."""
    faces, ev, eopp, eopp2, enf, enext, vhead = state[:7]
    r_ev, r_eopp, r_eopp2, r_enf, r_enext, r_vhead = region.edges
    nf, ne = len(region.faces), len(r_ev)
    faces[f0 : f0 + nf] = region.faces
    ev[e0 : e0 + ne] = r_ev
    eopp[e0 : e0 + ne] = r_eopp
    eopp2[e0 : e0 + ne] = r_eopp2
    enf[e0 : e0 + ne] = r_enf
    enext[e0 : e0 + ne] = np.where(r_enext >= 0, r_enext + e0, -1)
    vhead[region.sub] = np.where(r_vhead >= 0, r_vhead + e0, -1)


def ball_pivot(
    points: np.ndarray,
    normals: np.ndarray,
    diameters: list[float],
    *,
    initial_faces: np.ndarray | None = None,
    rotate_ball: bool = True,
    max_neighbors: int = 64,
    on_pass: Callable[[int, int], None] | None = None,
    region_points: int = REGION_POINTS,
    workers: int = 1,
) -> PivotResult:
    """Mesh points by pivoting balls of the given diameters, one pass each.

    Clouds of at least ``2 * region_points`` points (without ``initial_faces``) get their
    first pass region by region: slabs along the longest axis, pivoted independently (by
    up to ``workers`` threads; the kernel runs without the GIL), keeping the triangles
    away from the cuts; then the first pass over all points continues from them and
    closes the seams, and the larger balls follow. The regions depend on the cloud only,
    so the output is the same for any number of workers.

    Parameters
    ----------
    points : (n, 3) float64
        Finite point coordinates (best centred near the origin for precision).
    normals : (n, 3) float64
        Unit normals, consistently oriented; they decide the seed orientation and reject
        triangles whose normal disagrees with its vertices'.
    diameters : list of float
        Ball diameters of the successive passes, increasing.
    initial_faces : (f, 3) int, optional
        Triangles already decided (edge-manifold, consistently oriented); pivoting
        continues from their boundary.
    rotate_ball : bool
        Pivot on the other side of the surface where the normal-side ball reaches nothing.
    max_neighbors : int
        Neighbours of a seed candidate considered when looking for a seed triangle.
    on_pass : callable(passes done, passes), optional
        Called after each pass (progress reports).
    region_points : int
        Points per region of the first pass (``n // region_points`` regions, at most
        ``MAX_REGIONS``); 0 pivots the whole cloud at once.
    workers : int
        Threads pivoting regions at the same time.

    Returns
    -------
    PivotResult
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    n = len(points)
    d0 = float(diameters[0])
    n_regions = 1
    if region_points > 0 and (initial_faces is None or len(initial_faces) == 0):
        n_regions = min(MAX_REGIONS, n // region_points)
    pool = futures = None
    rank: Future = Future()
    try:
        if n_regions > 1:
            # the regions start at once, on the input order; the whole cloud is sorted meanwhile
            # (every point in a ball lies within one diameter of the triangle's vertices)
            regions = _split_regions(points, n_regions, 1.01 * d0)
            pool = ThreadPoolExecutor(max(1, min(int(workers), len(regions))))
            futures = [
                pool.submit(_pivot_region, points, normals, sub, near, d0, rotate_ball, max_neighbors, rank)
                for sub, near in regions
            ]
            del regions
        if n:
            perm, first, points, normals = _cell_sorted(points, normals, d0)
        else:
            first, perm = None, np.zeros(0, np.int64)
        rank_of = np.empty(n, np.int32)
        rank_of[perm] = np.arange(n, dtype=np.int32)
        rank.set_result(rank_of)
    except BaseException as e:
        rank.set_exception(e)  # lets the regions stop instead of waiting for it
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        raise
    init = np.zeros((0, 3), np.int32) if initial_faces is None else rank_of[np.asarray(initial_faces, np.int64)]
    del rank_of

    region_added = region_seeds = 0
    state = None
    if pool is not None:
        state = _new_state(n, int(2.2 * n + 64), int(3.3 * n + 96))
        face_cap, edge_cap, counters = len(state[0]), len(state[1]), state[7]
        with pool:
            # in region order, each as soon as it is done (its arrays are freed at once)
            for k, future in enumerate(futures):
                region = future.result()
                futures[k] = None
                region_seeds += region.seeds
                if state is not None:
                    f0, e0 = int(counters[0]), int(counters[1])
                    if f0 + len(region.faces) > face_cap or e0 + len(region.edges[0]) > edge_cap:
                        # more than 2.2 faces per point: build the state from the faces instead
                        init = state[0][:f0].copy()
                        state = None
                if state is None:
                    init = np.concatenate([init, region.faces])
                else:
                    _merge_region(state, region, f0, e0)
                    counters[0] += len(region.faces)
                    counters[1] += len(region.edges[0])
                del region
        del futures
        region_added = int(counters[0]) if state is not None else len(init)
        logger.debug("first pass in %d regions: %d triangles", n_regions, region_added)

    n_init = region_added if pool is not None else len(init)
    factor = 1.0
    while True:
        if state is None:
            state = _new_state(n, int(factor * (2.2 * n + 64)) + n_init, int(factor * (3.3 * n + 96)) + 3 * n_init)
            if _load_faces(init, *state):
                state = None
                factor *= 2.0
                continue
        faces, enf, vhead, counters = state[0], state[4], state[6], state[7]
        passes: list[PivotPass] = []
        overflow = False
        for i, d in enumerate(diameters):
            radius = 0.5 * float(d)
            if not (enf[: counters[1]] == 1).any() and (vhead >= 0).all():
                # no front edge and no unused point: the pass would find nothing
                added, seeds, status = 0, 0, 0
            else:
                grid = first if i == 0 else _build_grid(points, 2.0 * radius)
                added, seeds, status = _pass(points, normals, radius, grid, state, rotate_ball, max_neighbors)
                del grid
            if status:
                overflow = True
                break
            if i == 0:
                added, seeds = added + region_added, seeds + region_seeds
            passes.append(PivotPass(float(d), int(added), int(seeds)))
            logger.info("pass diameter %.6g: %d triangles (%d seeds)", d, added, seeds)
            if on_pass is not None:
                on_pass(len(passes), len(diameters))
        if not overflow:
            break
        # start over from the initial faces (the regions' come first in the state)
        init = faces[:n_init].copy()
        state = faces = enf = vhead = None
        factor *= 2.0
        logger.debug("pivot capacity exceeded; retrying with %.0fx capacity", factor)
    boundary = int(np.count_nonzero(enf[: counters[1]] == 1))
    n_faces = int(counters[0])
    del state, enf, vhead, first, points, normals  # only the faces are needed from here on
    out = perm.astype(np.int32)[faces[:n_faces]]
    return PivotResult(out, passes, boundary)
