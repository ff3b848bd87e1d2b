"""Ball pivoting: seed triangles, front propagation by pivoting, passes with growing balls.

The front propagation is inherently sequential (each triangle changes the front the next
pivot sees), so it runs as one compiled numba kernel per pass. Everything around it (the
spatial grid, capacities, statistics) is vectorized numpy.

Data structures inside the kernel
---------------------------------
* ``faces (F, 3) int32``: output triangles, counter-clockwise seen from the normal side.
* Edges ``ev (E, 2) int32``: the edge as directed in the first face that used it, with
  ``eopp (E,)`` that face's third vertex, ``eopp2 (E,)`` the second face's, and
  ``enf (E,)`` the number of faces (1 = front edge, 2 = interior, 0 = free slot). Each
  vertex keeps a singly linked list of its incident edges (``vhead (n,)`` and
  ``enext (E, 2)``), so finding an edge walks a handful of entries.
* A vertex with no front edge left is closed: no face is ever added at it again. An
  interior edge between two closed vertices is never looked at again either, so its slot
  is released and reused: the edge arrays hold about the front and its neighbourhood,
  not the whole mesh (a few per cent of its edges on a closed surface).
* A FIFO ring buffer of front edges to pivot; edge creation stamps, so that each pass
  revisits the front edges oldest first, whatever slots they took.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from .hashing import hash_slot
from .config import TOLERANCES, Settings
from .geometry import triangle_edges
from .kernels import JIT_HELPER, JIT_KERNEL

__all__ = ["PivotPass", "PivotResult", "ball_pivot", "warm_up"]

logger = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class PivotPass:
    """Statistics of one pivoting pass."""

    diameter: float
    triangles_added: int
    seeds: int
    #: points this pass gave their first face
    points_reached: int = 0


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
    boundary_vertices : (k,) int32 or None
        The distinct vertices of those edges, in input numbers (None: not known).
    """

    faces: np.ndarray
    passes: list[PivotPass]
    boundary_edges: int = -1
    boundary_vertices: np.ndarray | None = None


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class _Grid:
    origin: np.ndarray  # (3,) float64
    cell: float
    #: (6,) int64: cells along x, y, z, then the strides of the cell key
    #: ``i * dims[3] + j * dims[4] + k * dims[5]``; the longest axis has the largest stride,
    #: so that a slab of cells across it is one range of the sorted points. When the cells
    #: of the bounding box outnumber int64 (a far outlier), the strides past the unit one
    #: are large odd multipliers and the key is that sum modulo 2**64: a hash of the cell,
    #: checked to be one-to-one over the occupied cells
    dims: np.ndarray
    #: (h, 2) int64 hash table of occupied cells: (cell key, cell number), or (-1, -1) when
    #: free (a free slot is told by its cell number: wrapped keys may be negative)
    keys: np.ndarray
    starts: np.ndarray  # (c + 1,) int32 offsets into order, by cell number
    order: np.ndarray  # (n,) int32 point indices sorted by cell key
    #: (c, 9, 2) int32: for each occupied cell, the ranges in ``order`` of its 27 neighbours, one
    #: per row of three cells along the unit-stride axis (consecutive keys, so their points
    #: are contiguous)
    rows: np.ndarray


@numba.njit(**JIT_KERNEL)
def _fill_hash(table, cell_keys):
    mask = table.shape[0] - 1
    for c in range(cell_keys.shape[0]):
        h = hash_slot(cell_keys[c], mask)
        while table[h, 1] >= 0:
            h = (h + 1) & mask
        table[h, 0] = cell_keys[c]
        table[h, 1] = c


@numba.njit(**JIT_HELPER)
def _hash_find(table, key):
    """Cell number of an occupied cell's key, or -1."""
    mask = table.shape[0] - 1
    h = hash_slot(key, mask)
    while True:
        number = table[h, 1]
        if number < 0:
            return -1
        if table[h, 0] == key:
            return number
        h = (h + 1) & mask


@numba.njit(**JIT_KERNEL)
def _cell_keys(points, origin, cell, strides, keys):
    """Key of each point's cell (one loop instead of several (n, 3) temporaries)."""
    for p in range(points.shape[0]):
        keys[p] = (
            np.int64(math.floor((points[p, 0] - origin[0]) / cell)) * strides[0]
            + np.int64(math.floor((points[p, 1] - origin[1]) / cell)) * strides[1]
            + np.int64(math.floor((points[p, 2] - origin[2]) / cell)) * strides[2]
        )


@numba.njit(**JIT_KERNEL)
def _fill_rows(uniq, starts, table, s1, s2, rows):
    """For each occupied cell, the ranges of its 9 rows of three neighbour cells (keys
    ``centre - 1 .. centre + 1`` with ``centre = key + s1 * dj + s2 * dk``); empty rows get
    an empty range."""
    for c in range(uniq.shape[0]):
        r = 0
        for dj in range(-1, 2):
            for dk in range(-1, 2):
                centre = uniq[c] + s1 * dj + s2 * dk
                first = -1
                last = -1
                for dx in range(-1, 2):
                    q = _hash_find(table, centre + dx)
                    if q >= 0:
                        if first < 0:
                            first = q
                        last = q
                if first >= 0:
                    rows[c, r, 0] = starts[first]
                    rows[c, r, 1] = starts[last + 1]
                else:
                    rows[c, r, 0] = 0
                    rows[c, r, 1] = 0
                r += 1


#: cell keys of a bounding box with fewer cells than this are exact (no int64 overflow,
#: even for the neighbours of its border cells)
_EXACT_KEYS = 1 << 62

#: strides of the hashed keys: odd 62-bit multipliers (the longest axis gets the larger),
#: tried in turn until the keys of the occupied cells are one-to-one
_HASH_STRIDES = (
    (0x2545F4914F6CDD1D, 0x3C6EF372FE94F82B),
    (0x1B873593CC9E2D51, 0x2FC94E1F4D8BC6E3),
    (0x165667B19E3779F9, 0x27D4EB2F165667C5),
)


def _grid_strides(dims: np.ndarray, salt: int) -> tuple[np.ndarray, bool]:
    """Key strides by axis for a grid of ``dims`` cells, and whether the keys are exact.

    The shortest axis has the unit stride (rows of three cells are consecutive keys) and
    the longest the largest. Exact strides are the dense box numbering; hashed ones
    (``salt`` picks the multipliers) wrap modulo 2**64.
    """
    shortest, middle, longest = (int(a) for a in np.argsort(dims, kind="stable"))
    d = [int(v) for v in dims]
    strides = np.zeros(3, np.int64)
    strides[shortest] = 1
    if d[0] * d[1] * d[2] < _EXACT_KEYS:
        strides[middle] = d[shortest]
        strides[longest] = d[shortest] * d[middle]
        return strides, True
    mid_hash, long_hash = _HASH_STRIDES[salt % len(_HASH_STRIDES)]
    strides[middle] = d[shortest] if d[shortest] * d[middle] < _EXACT_KEYS else mid_hash
    strides[longest] = long_hash
    return strides, False


def _hashed_keys_ok(points: np.ndarray, origin: np.ndarray, cell: float, order: np.ndarray, starts: np.ndarray,
                    uniq: np.ndarray) -> bool:
    """Whether hashed keys tell the occupied cells apart: each run of sorted points is one
    cell, no two runs share a key, and no key is at the ends of int64 (where key + 1 wraps)."""
    if len(np.unique(uniq)) != len(uniq):
        return False
    info = np.iinfo(np.int64)
    if ((uniq == info.min) | (uniq == info.max)).any():
        return False
    index = np.floor((points[order] - origin) / cell).astype(np.int64)
    first = np.repeat(index[starts[:-1]], np.diff(starts), axis=0)
    return bool((index == first).all())


def _build_grid(points: np.ndarray, cell: float) -> _Grid:
    """Uniform grid over the points with cubic cells of side ``cell``.

    Occupied cells are found through an open-addressing hash table: one or two probes per
    lookup instead of a binary search over all cells, for the 27 lookups of every pivot.
    Points are sorted by cell: by key, or, with hashed keys, by layer across the longest
    axis and then key (a slab of layers stays one range of the sorted points)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    lower = points.min(axis=0)
    origin = lower - cell
    # floor is monotone: the largest cell index is that of the largest coordinate; the
    # clip keeps absurd extents (overflowing int64) countable, their keys are hashed
    extent = np.minimum(np.floor((points.max(axis=0) - origin) / cell), 2.0**62)
    dims = extent.astype(np.int64) + 2
    n = len(points)
    for salt in range(len(_HASH_STRIDES)):
        strides, exact = _grid_strides(dims, salt)
        keys = np.empty(n, np.int64)
        _cell_keys(points, origin, float(cell), strides, keys)
        if exact:
            order = np.argsort(keys, kind="stable")
        else:
            longest = int(np.argmax(strides))
            layer = np.floor((points[:, longest] - origin[longest]) / cell).astype(np.int64)
            order = np.lexsort((keys, layer))
        sorted_keys = keys[order]
        del keys
        # the keys are sorted: a run starts where the key changes (no second sort as in np.unique)
        new_run = np.empty(n, bool)
        new_run[:1] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new_run[1:])
        starts = np.flatnonzero(new_run)
        del new_run
        uniq = sorted_keys[starts]
        del sorted_keys
        starts = np.append(starts, n).astype(np.int32)
        if exact or _hashed_keys_ok(points, origin, float(cell), order, starts, uniq):
            break
        logger.debug("hashed cell keys (salt %d) not one-to-one; trying other strides", salt)
    if not exact:
        logger.debug("grid of %s cells: hashed cell keys", "x".join(str(int(v)) for v in dims))
    size = 1 << max(4, int(np.ceil(np.log2(2 * len(uniq) + 1))))  # load factor at most 1/2
    table = np.full((size, 2), -1, np.int64)
    _fill_hash(table, uniq)
    # one lookup of the midpoint's cell then gives all 27 neighbours in 9 ranges, instead of
    # 27 hash probes (random memory accesses) per pivot; occupied cells never touch the
    # grid's border (it has a free layer), so key +- 1 stays in the row
    rows = np.empty((len(uniq), 9, 2), np.int32)
    by_extent = np.argsort(strides, kind="stable")
    _fill_rows(uniq, starts, table, strides[by_extent[1]], strides[by_extent[2]], rows)
    return _Grid(origin, float(cell), np.concatenate([dims, strides]).astype(np.int64), table, starts, order.astype(np.int32), rows)


# --------------------------------------------------------------------------- kernel helpers


@numba.njit(**JIT_HELPER)
def _cell_of(x, y, z, origin, cell):
    return (
        np.int64(math.floor((x - origin[0]) / cell)),
        np.int64(math.floor((y - origin[1]) / cell)),
        np.int64(math.floor((z - origin[2]) / cell)),
    )


@numba.njit(**JIT_HELPER)
def _cell_number(i, j, k, dims, keys):
    """Number of the occupied cell (i, j, k), or -1 when it is empty or out of bounds."""
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return -1
    return _hash_find(keys, i * dims[3] + j * dims[4] + k * dims[5])


@numba.njit(**JIT_HELPER)
def _cell_range(i, j, k, dims, keys, starts):
    """Range in ``order`` of the points in cell (i, j, k); empty when out of bounds."""
    c = _cell_number(i, j, k, dims, keys)
    if c < 0:
        return 0, 0
    return starts[c], starts[c + 1]


@numba.njit(**JIT_HELPER)
def _block_range(here, r, ci, cj, ck, dims, keys, starts, rows):
    """Range in ``order`` of block ``r`` of the 27 cells around cell (ci, cj, ck).

    ``here`` is that cell's number (:func:`_cell_number`). When it is occupied its table
    gives the neighbours in 9 blocks (rows of three cells along the unit-stride axis); when it is empty each
    of the 27 cells is a block, looked up on its own. Loop ``r`` over
    ``range(9 if here >= 0 else 27)``."""
    if here >= 0:
        return rows[here, r, 0], rows[here, r, 1]
    return _cell_range(ci + r // 9 - 1, cj + (r // 3) % 3 - 1, ck + r % 3 - 1, dims, keys, starts)


@numba.njit(**JIT_HELPER)
def _block_points(here, ci, cj, ck, dims, keys, starts, rows):
    """Points in the 3 x 3 x 3 cells around cell (ci, cj, ck)."""
    total = 0
    for r in range(9 if here >= 0 else 27):
        lo, hi = _block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        total += hi - lo
    return total


@numba.njit(**JIT_HELPER)
def _circumcenter(P, i, j, k):
    """Circumcenter, squared circumradius and unnormalised normal (pj-pi)x(pk-pi)."""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, np.int64(i), np.int64(j), np.int64(k))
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


@numba.njit(**JIT_HELPER)
def _ball_center(P, i, j, k, radius, side):
    """Center of the ball of ``radius`` through points i, j, k on the ``side`` (+1/-1) of
    the oriented normal (pj-pi)x(pk-pi). Returns ok, center, unit normal."""
    ok, cx, cy, cz, r2, nx, ny, nz = _circumcenter(P, np.int64(i), np.int64(j), np.int64(k))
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


@numba.njit(**JIT_HELPER)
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


@numba.njit(**JIT_HELPER)
def _on_front(vhead, ev, enext, enf, v):
    """True when vertex v has an incident edge used by only one face."""
    e = vhead[v]
    while e >= 0:
        if enf[e] == 1:
            return True
        e = enext[e, 0] if ev[e, 0] == v else enext[e, 1]
    return False


@numba.njit(**JIT_HELPER)
def _new_edge(a, b, opp, ev, eopp, eopp2, enf, enext, vhead, counters, stamp):
    e = counters[4]
    if e >= 0:  # a released slot
        counters[4] = enext[e, 0]
        counters[7] -= 1
    else:
        e = counters[1]
        counters[1] += 1
    ev[e, 0] = a
    ev[e, 1] = b
    eopp[e] = opp
    eopp2[e] = -1
    enf[e] = 1
    stamp[e] = counters[6]
    counters[6] += 1
    enext[e, 0] = max(vhead[a], -1)
    vhead[a] = e
    enext[e, 1] = max(vhead[b], -1)
    vhead[b] = e
    return e


@numba.njit(**JIT_HELPER)
def _push(queue, inq, counters, e):
    if inq[e]:
        return
    cap = queue.shape[0]
    queue[(counters[2] + counters[3]) % cap] = e
    counters[3] += 1
    inq[e] = True


@numba.njit(**JIT_HELPER)
def _unlink(v, e, ev, enext, vhead):
    """Take edge e out of vertex v's list (v is closed: an empty list becomes -2)."""
    prev = -1
    f = vhead[v]
    while f != e:
        prev = f
        f = enext[f, 0] if ev[f, 0] == v else enext[f, 1]
    nxt = enext[e, 0] if ev[e, 0] == v else enext[e, 1]
    if prev < 0:
        vhead[v] = nxt if nxt >= 0 else -2
    elif ev[prev, 0] == v:
        enext[prev, 0] = nxt
    else:
        enext[prev, 1] = nxt


@numba.njit(**JIT_HELPER)
def _release_edge(e, ev, enf, enext, vhead, counters):
    """Free the slot of an interior edge between two closed vertices."""
    _unlink(ev[e, 0], e, ev, enext, vhead)
    _unlink(ev[e, 1], e, ev, enext, vhead)
    enf[e] = 0
    enext[e, 0] = counters[4]
    counters[4] = e
    counters[7] += 1


@numba.njit(**JIT_HELPER)
def _release_vertex(u, ev, enf, enext, vhead, counters, inq):
    """Vertex u has no front edge left, so no face will ever be added at it: free its edges
    whose other end is closed too (no test looks at edges between closed vertices).
    Edges still queued are freed when they come off the queue."""
    e = vhead[u]
    while e >= 0:
        s = 0 if ev[e, 0] == u else 1
        nxt = enext[e, s]
        if not inq[e] and not _on_front(vhead, ev, enext, enf, np.int64(ev[e, 1 - s])):
            _release_edge(e, ev, enf, enext, vhead, counters)
        e = nxt


@numba.njit(**JIT_HELPER)
def _add_face(a, b, c, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp, release):
    """Append triangle (a, b, c); glue to existing front edges, create the others; with
    ``release``, free the edges around vertices it closes."""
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
            e = _new_edge(u, w, o, ev, eopp, eopp2, enf, enext, vhead, counters, stamp)
            _push(queue, inq, counters, e)
    if release:
        for t in range(3):
            u = a if t == 0 else (b if t == 1 else c)
            if not _on_front(vhead, ev, enext, enf, u):
                _release_vertex(u, ev, enf, enext, vhead, counters, inq)


@numba.njit(**JIT_HELPER)
def _inside_wedge(P, v, p, q, dx, dy, dz):
    """Does direction d from v point into triangle (v, p, q) (strictly, near its plane)?"""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, np.int64(v), np.int64(p), np.int64(q))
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


@numba.njit(**JIT_HELPER)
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


@numba.njit(**JIT_HELPER)
def _wedge_clear(P, N, v, p, q, vhead, ev, enext):
    """True when no edge at v runs into the new face's corner (v, p, q).

    The sector test on the new edges alone misses a new corner that swallows a whole old one
    (both new edges pass beside the old face while its edges lie inside the new corner).
    Directions are compared in v's tangent plane: the corner's own plane tilts wherever v or
    a neighbour lies off the surface by noise, and would show neighbours inside it that are not."""
    ax, ay, az, bx, by, bz, fx, fy, fz = triangle_edges(P, np.int64(v), np.int64(p), np.int64(q))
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


@numba.njit(**JIT_HELPER)
def _face_allowed(P, N, a, b, k, vhead, ev, eopp, eopp2, enext, enf):
    """Can triangle (a, b, k) be added without breaking edge-manifoldness or orientation,
    and without overlapping the faces around its vertices?

    It contains the directed edges a->b, b->k, k->a; any of them that already exists must be
    a front edge directed the other way (so the new face glues onto it). Each edge it adds
    must leave both its vertices through a free sector."""
    if vhead[k] != -1 and not _on_front(vhead, ev, enext, enf, k):  # closed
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


@numba.njit(**JIT_HELPER)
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


@numba.njit(**JIT_HELPER)
def _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, side, min_agree, fold_cos, eps, max_block):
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
    if max_block < _NO_BLOCK_LIMIT and _block_points(here, ci, cj, ck, dims, keys, starts, rows) > max_block:
        return -1  # the ball is far larger than the spacing here: it is not needed here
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


@numba.njit(**JIT_HELPER)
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
                ok, _, _, _, r2, nx, ny, nz = _circumcenter(P, np.int64(b), np.int64(a), np.int64(k))
                # a triangular hole (all three edges on the front) closes whatever its size
                closes = (
                    _find_edge(vhead, ev, enext, np.int64(k), np.int64(a))
                    if end == 0
                    else _find_edge(vhead, ev, enext, np.int64(b), np.int64(k))
                ) >= 0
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
                    ok2, _, _, _, _, gx, gy, gz = _circumcenter(P, np.int64(ev[f, 0]), np.int64(ev[f, 1]), np.int64(g))
                    if ok2:
                        gl = math.sqrt(gx * gx + gy * gy + gz * gz)
                        fold2 = (nx * gx + ny * gy + nz * gz) / gl
                    else:
                        fold2 = 1.0
                    if (
                        nx * sx + ny * sy + nz * sz > 0.0
                        and nx * n0x + ny * n0y + nz * n0z >= fold_cos
                        and fold2 >= fold_cos
                        and _face_allowed(P, N, np.int64(b), np.int64(a), np.int64(k), vhead, ev, eopp, eopp2, enext, enf)
                    ):
                        best = k
                        best_r2 = r2
            f = nxt
    return best


@numba.njit(**JIT_HELPER)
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


@numba.njit(**JIT_HELPER)
def _holds_one_of(P, cx, cy, cz, radius, near, n_near, u, w, margin):
    """Whether the ball (centre c, ``radius``) holds one of ``near[:n_near]`` other than u, w.
    A ball resting on a vertex holds its nearest neighbours first: testing them before the
    whole grid block settles most blocked seed balls in a few steps."""
    lim = (radius * (1.0 - margin)) ** 2
    for t in range(n_near):
        q = near[t]
        if q == u or q == w:
            continue
        dx = P[q, 0] - cx
        dy = P[q, 1] - cy
        dz = P[q, 2] - cz
        if dx * dx + dy * dy + dz * dz < lim:
            return True
    return False


#: passes after the first pivot an edge (or seed at a vertex) only where the 3 x 3 x 3 grid
#: cells around it hold at most this many points. On a surface those cells hold about
#: 8-14 (r / s)^2 points for a ball of radius r and spacing s, so this bounds r / s at about
#: 9: a larger ball is only tried where the local spacing is sparse enough to call for it,
#: never in dense parts (already meshed by the first ball) or in volume clutter (vegetation),
#: where it would only cost time.
MAX_BLOCK_POINTS = 1000
#: ``max_block`` of a pass without the limit (the first)
_NO_BLOCK_LIMIT = np.iinfo(np.int64).max
#: a seed triangle at a vertex is looked for among this many of its nearest unused neighbours
SEED_NEIGHBOURS = 16


@numba.njit(**JIT_HELPER)
def _find_seed(
    P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, seed_agreement, nb, nbd, near, own_lo, own_hi,
    max_block, seed_blocked,
):
    """A seed triangle at unused vertex v: two unused neighbours in the owned range
    [own_lo, own_hi), normals agreeing, an empty ball on the normal side (all points count).
    Returns (v, u, w) counter-clockwise or (-1, -1, -1).

    Where a ball of this radius fits on v and two neighbours but holds other points
    whichever pair it rests on, ``seed_blocked[v]`` is set and v is not tried again, by
    this ball or a larger one: the points there are crowded, not sparse (a larger ball
    through the same three points holds all that the smaller one holds on its side), so
    only a need for a larger ball (no pair it fits) brings a vertex back to a later pass."""
    if seed_blocked[v]:
        return -1, -1, -1
    reach2 = 4.0 * radius * radius
    r2 = radius * radius
    # the points within one radius of v: the first to test whether a ball on v is empty
    n_near = np.int64(0)  # (not the literal 0: one version of the helpers it is passed to)
    fits = False
    foreign = False
    ci, cj, ck = _cell_of(P[v, 0], P[v, 1], P[v, 2], origin, cell)
    count = 0
    # the neighbourhood's normals must agree with the seed on average (not only its three
    # vertices), so that a few flipped normals cannot start a whole component inside out
    rx = 0.0
    ry = 0.0
    rz = 0.0
    n_ref = 0
    here = _cell_number(ci, cj, ck, dims, keys)
    if max_block < _NO_BLOCK_LIMIT and _block_points(here, ci, cj, ck, dims, keys, starts, rows) > max_block:
        return -1, -1, -1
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
            if d2 <= r2 and q != v and n_near < near.shape[0]:
                near[n_near] = q
                n_near += 1
            # (another region's vertices are not looked at: their state belongs to its thread)
            if q < own_lo or q >= own_hi:
                foreign = True
                continue
            if q == v or vhead[q] != -1 or d2 == 0.0:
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
    # no unit normal can agree with the neighbourhood better than its mean does: where the
    # normals scatter (vegetation, clutter) no seed is possible, and none is looked for
    if rx * rx + ry * ry + rz * rz <= (seed_agreement * n_ref) ** 2:
        return -1, -1, -1
    # a seed lies among the nearest neighbours: farther pairs only cost empty-ball tests
    count = min(count, SEED_NEIGHBOURS)
    for x in range(count):
        for y in range(x + 1, count):
            u = nb[x]
            w = nb[y]
            ok, cx, cy, cz, nx, ny, nz = _ball_center(P, v, np.int32(u), np.int32(w), radius, 1.0)
            if not ok:
                continue
            fits = True
            sx = N[v, 0] + N[u, 0] + N[w, 0]
            sy = N[v, 1] + N[u, 1] + N[w, 1]
            sz = N[v, 2] + N[u, 2] + N[w, 2]
            if nx * sx + ny * sy + nz * sz < 0.0:
                u, w = w, u
                ok, cx, cy, cz, nx, ny, nz = _ball_center(P, v, np.int32(u), np.int32(w), radius, 1.0)
            if (
                nx * rx + ny * ry + nz * rz <= seed_agreement * n_ref
                or nx * N[v, 0] + ny * N[v, 1] + nz * N[v, 2] <= 0.0
                or nx * N[u, 0] + ny * N[u, 1] + nz * N[u, 2] <= 0.0
                or nx * N[w, 0] + ny * N[w, 1] + nz * N[w, 2] <= 0.0
            ):
                continue
            if _holds_one_of(P, cx, cy, cz, radius, near, n_near, u, w, margin):
                continue  # (the same answer as the full test below, found sooner)
            if _ball_is_empty(P, cx, cy, cz, radius, v, u, w, origin, cell, dims, keys, starts, rows, order, margin):
                return v, u, w
    if fits and not foreign:
        seed_blocked[v] = 1
    return -1, -1, -1


@numba.njit(**JIT_HELPER)
def _room(ev, counters):
    """Edge slots left: never used, or released."""
    return ev.shape[0] - counters[1] + counters[7]


@numba.njit(**JIT_KERNEL)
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
    stamp,
    own_lo,
    own_hi,
    rotate,
    fold_cos,
    eps,
    margin,
    max_neighbors,
    max_block,
    seed_blocked,
    deferred,
):
    """One pass at one ball radius: pivot every queued front edge, then seed new components
    (the caller queues the front first, :func:`_queue_front`).

    Only vertices in [own_lo, own_hi) get faces; where the ball first touches another
    point, the edge stays on the front for a later pass over all points. Runs without the
    GIL, so regions (disjoint owned ranges) can be pivoted by parallel threads.
    Returns (triangles added, seeds, status) with status 1 when the capacity ran out before
    the next step: the caller grows the arrays and calls again, which goes on exactly where
    this call stopped."""
    start_faces = counters[0]
    n_seeds = 0
    nb = np.empty(max_neighbors, dtype=np.int64)
    nbd = np.empty(max_neighbors, dtype=np.float64)
    near = np.empty(max_neighbors, dtype=np.int64)
    while True:
        while counters[3] > 0:
            if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 2:
                return counters[0] - start_faces, n_seeds, 1
            e = queue[counters[2]]
            counters[2] = (counters[2] + 1) % queue.shape[0]
            counters[3] -= 1
            inq[e] = False
            if enf[e] != 1:
                if enf[e] == 2 and not (
                    _on_front(vhead, ev, enext, enf, np.int64(ev[e, 0])) or _on_front(vhead, ev, enext, enf, np.int64(ev[e, 1]))
                ):
                    _release_edge(e, ev, enf, enext, vhead, counters)  # (kept while queued)
                continue
            a = ev[e, 0]
            b = ev[e, 1]
            k = _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, 1.0, np.int64(3), fold_cos, eps, max_block)
            if k >= 0 and (k < own_lo or k >= own_hi):
                deferred[e] = 1
                continue  # another region's point: the pass over all points decides
            if k < 0 and rotate:
                k = _pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, -1.0, np.int64(2), fold_cos, eps, max_block)
                if k >= 0 and (k < own_lo or k >= own_hi):
                    deferred[e] = 1
                    continue
            if k < 0 or not _face_allowed(P, N, np.int64(b), np.int64(a), np.int64(k), vhead, ev, eopp, eopp2, enext, enf):
                k = _close_ear(P, N, e, radius, ev, eopp, eopp2, enf, enext, vhead, fold_cos)
                if k < 0:
                    continue
            _add_face(
                np.int64(b), np.int64(a), np.int64(k), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp, np.bool_(True)
            )
        # the front is exhausted: look for a seed among the unused points (grid order keeps
        # consecutive seeds close together)
        found = False
        while counters[5] < order.shape[0]:
            v = order[counters[5]]
            if own_lo <= v < own_hi and vhead[v] == -1:
                s0, s1, s2 = _find_seed(
                    P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, 0.3, nb, nbd, near, own_lo, own_hi,
                    max_block, seed_blocked,
                )
                if s0 >= 0:
                    if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 3:
                        return counters[0] - start_faces, n_seeds, 1
                    _add_face(
                        np.int64(s0), np.int64(s1), np.int64(s2), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp,
                        np.bool_(True),
                    )
                    n_seeds += 1
                    found = True
                    break
            counters[5] += 1
        if not found:
            break
    return counters[0] - start_faces, n_seeds, 0


@numba.njit(**JIT_KERNEL)
def _load_faces(init, start, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp):
    """Enter faces ``init[start:]`` into the edge structure. Returns the number of faces
    entered so far: less than ``len(init)`` when the capacity ran out (grow, call again)."""
    for f in range(start, init.shape[0]):
        if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 3:
            return f
        # nothing is released while loading: given faces may close a vertex and reopen it
        _add_face(
            np.int64(init[f, 0]), np.int64(init[f, 1]), np.int64(init[f, 2]), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp,
            np.bool_(False),
        )
    # initial faces are given; their edges get pivoted at the start of each pass instead
    counters[2] = 0
    counters[3] = 0
    inq[:] = False
    for v in range(vhead.shape[0]):
        if vhead[v] >= 0 and not _on_front(vhead, ev, enext, enf, v):
            _release_vertex(v, ev, enf, enext, vhead, counters, inq)
    return init.shape[0]


# --------------------------------------------------------------------------- driver

#: points per region of the parallel first pass (the region count depends on the cloud only,
#: never on the number of threads, so that the output does not either)
REGION_POINTS: int = Settings.region_points
#: most regions of the parallel first pass
MAX_REGIONS = 16


class _Front:
    """Kernel state of one pivoting front (shapes as in the module docstring), growable.

    ``vhead (n,) int32`` is shared by all fronts of a cloud: -1 for an unused vertex, -2 for
    a closed one whose edges were all released, else its first edge (in the front owning
    the vertex). ``counters (8,) int64``: faces, edge slots used, queue head, queue length,
    first released slot (-1: none), seed cursor, next edge stamp, released slots. Edge
    stamps count creations, so that front edges are revisited oldest first whatever slot
    they took."""

    def __init__(self, vhead: np.ndarray, seed_blocked: np.ndarray, faces: np.ndarray, edge_cap: int) -> None:
        self.faces = faces  # (cap, 3) int32, usually a part of the cloud's output buffer
        self.ev = np.empty((edge_cap, 2), np.int32)
        self.eopp = np.empty(edge_cap, np.int32)
        self.eopp2 = np.full(edge_cap, -1, np.int32)
        self.enf = np.zeros(edge_cap, np.int8)
        self.enext = np.empty((edge_cap, 2), np.int32)
        self.vhead = vhead
        self.seed_blocked = seed_blocked
        self.counters = np.zeros(8, np.int64)
        self.counters[4] = -1
        self.queue = np.empty(edge_cap, np.int32)
        self.inq = np.zeros(edge_cap, np.bool_)
        self.stamp = np.empty(edge_cap, np.int64)
        # 1 for an edge whose ball touched another region's point first
        self.deferred = np.zeros(edge_cap, np.int8)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (self.faces, self.ev, self.eopp, self.eopp2, self.enf, self.enext, self.vhead, self.counters, self.queue, self.inq, self.stamp)

    @property
    def n_faces(self) -> int:
        return int(self.counters[0])

    def grow(self, edges_needed: int = 4) -> None:
        """More room for faces and edges (whichever ran short), keeping the state."""
        c = self.counters
        nf, ne = int(c[0]), int(c[1])
        if nf + 3 > len(self.faces):
            faces = np.empty((len(self.faces) + len(self.faces) // 2 + 1024, 3), np.int32)
            faces[:nf] = self.faces[:nf]
            self.faces = faces
        if len(self.ev) - ne + int(c[7]) < edges_needed:
            # (by half: the old and the new arrays are held at once while copying)
            cap = max(len(self.ev) + len(self.ev) // 2 + 1024, ne + edges_needed)
            for name, fill in (("ev", None), ("eopp", None), ("eopp2", -1), ("enf", 0), ("enext", None), ("inq", False), ("stamp", None),
                               ("deferred", 0)):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], old.dtype) if fill is None else np.full((cap,) + old.shape[1:], fill, old.dtype)
                new[:ne] = old[:ne]
                setattr(self, name, new)
            # the ring buffer starts over at 0
            head, size, old_cap = int(c[2]), int(c[3]), len(self.queue)
            queue = np.empty(cap, np.int32)
            queue[:size] = self.queue[(head + np.arange(size)) % old_cap]
            self.queue = queue
            c[2] = 0

    def boundary_edges(self) -> int:
        return int(np.count_nonzero(self.enf[: self.counters[1]] == 1))

    def boundary_vertices(self) -> np.ndarray:
        """(k,) int32 sorted: the vertices of the front edges (edges of one face)."""
        ne = self.counters[1]
        return np.unique(self.ev[:ne][self.enf[:ne] == 1])


def _queue_front(front: _Front, only_deferred: bool = False) -> None:
    """Give every front edge another chance with the next ball, oldest first: appended to
    the queue in order of creation (an edge queued already keeps its place), and the seed
    search starts over. (Here rather than in the kernel: numpy's sort, not a compiled one.)

    With ``only_deferred``, only the edges a region left to the pass over all points (their
    ball first touched another region's point): the others failed for reasons of their
    own, and the next ball tries them."""
    c = front.counters
    live = front.enf[: c[1]] == 1
    if only_deferred:
        live &= front.deferred[: c[1]] != 0
    edges = np.flatnonzero(live)
    edges = edges[np.argsort(front.stamp[edges], kind="stable")]  # (stamps are distinct)
    edges = edges[~front.inq[edges]]
    front.queue[(c[2] + c[3] + np.arange(len(edges))) % len(front.queue)] = edges
    front.inq[edges] = True
    c[3] += len(edges)
    c[5] = 0


def _pass(
    P, N, radius: float, grid: _Grid, front: _Front, rotate_ball: bool, max_neighbors: int, own: tuple[int, int],
    max_block: int = -1, only_deferred: bool = False,
):
    """One pivoting pass on a front, growing it as needed; returns (triangles added, seeds).

    With ``max_block`` >= 0, an edge or seed whose 3 x 3 x 3 grid cells hold more points is
    left alone: there the spacing is much finer than this ball needs (or the points are
    volume clutter rather than a surface). With ``only_deferred``, only the front edges
    whose ball first touched another region's point are pivoted again (the pass over all
    points that follows the regions)."""
    if max_block < 0:
        max_block = _NO_BLOCK_LIMIT
    added = seeds = 0
    _queue_front(front, only_deferred)
    while True:
        a, s, status = _run_pass(
            P,
            N,
            radius,
            grid.origin,
            grid.cell,
            grid.dims,
            grid.keys,
            grid.starts,
            grid.rows,
            grid.order,
            *front.arrays(),
            own[0],
            own[1],
            rotate_ball,
            -0.5,
            TOLERANCES.angle_epsilon,
            TOLERANCES.empty_ball_margin,
            max_neighbors,
            np.int64(max_block),
            front.seed_blocked,
            front.deferred,
        )
        added, seeds = added + int(a), seeds + int(s)
        if not status:
            return added, seeds
        front.grow()


def _load(front: _Front, faces: np.ndarray) -> None:
    """Enter given faces (vertex numbers of the sorted cloud) into a front."""
    done = 0
    while True:
        done = _load_faces(faces, done, *front.arrays())
        if done == len(faces):
            return
        front.grow()


def _region_ranges(points: np.ndarray, grid: _Grid, n_regions: int) -> list[tuple[int, int]]:
    """Slabs of whole cells across the longest axis with about equal point counts, as
    ranges of the cell-sorted points (that axis has the largest key stride, so its cell
    index never decreases along the sorted order)."""
    axis = int(np.argmax(grid.dims[3:]))
    layer = np.floor((points[:, axis] - grid.origin[axis]) / grid.cell).astype(np.int64)
    n = len(points)
    cuts = [0]
    for r in range(1, n_regions):
        cut = int(np.searchsorted(layer, layer[n * r // n_regions], side="left"))
        if cut > cuts[-1]:
            cuts.append(cut)
    cuts.append(n)
    return [(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:]) if hi - lo >= 3]


def _face_capacity(n_points: int) -> int:
    """Faces room for a front over ``n_points`` points (a closed surface has 2 n - 4; more
    only around non-manifold vertices, and then the front grows)."""
    return int(2.05 * n_points) + 64


def _edge_capacity(n_points: int) -> int:
    """Initial edge slots: released slots are reused, so about the front's neighbourhood."""
    return n_points // 32 + 1024


def _pivot_region(
    P, N, grid: _Grid, vhead: np.ndarray, seed_blocked: np.ndarray, faces: np.ndarray, own: tuple[int, int], radius: float,
    rotate_ball: bool, max_neighbors: int,
):
    """First pass on one region's points, against the whole cloud; returns (front, seeds)."""
    front = _Front(vhead, seed_blocked, faces, _edge_capacity(own[1] - own[0]))
    _, seeds = _pass(P, N, radius, grid, front, rotate_ball, max_neighbors, own)
    return front, seeds


def _merge_fronts(fronts: list[_Front], ranges: list[tuple[int, int]], vhead: np.ndarray, faces: np.ndarray) -> _Front:
    """One front holding the live edges of the regions' fronts (renumbered, oldest first,
    region by region) and none of their faces. ``fronts`` is emptied on the way: each front
    is freed once its live edges are taken out, before the merged front is made."""
    seed_blocked = fronts[0].seed_blocked  # (shared by all fronts)
    taken = []
    o = 0
    for r, (lo, hi) in enumerate(ranges):
        f = fronts[r]
        ne = int(f.counters[1])
        ids = np.flatnonzero(f.enf[:ne] != 0)
        ids = ids[np.argsort(f.stamp[ids], kind="stable")]
        new_id = np.full(ne, -1, np.int32)
        new_id[ids] = np.arange(o, o + len(ids), dtype=np.int32)
        nxt = f.enext[ids]
        head = vhead[lo:hi]
        vhead[lo:hi] = np.where(head >= 0, new_id[np.maximum(head, 0)], head)
        taken.append((f.ev[ids], f.eopp[ids], f.eopp2[ids], f.enf[ids], np.where(nxt >= 0, new_id[np.maximum(nxt, 0)], -1),
                      f.deferred[ids]))
        o += len(ids)
        fronts[r] = f = None
    total = o
    # the pass over all points that follows adds few edges beyond the live ones
    merged = _Front(vhead, seed_blocked, faces, total + total // 8 + 1024)
    merged.grow(total)  # (when the capacity given is too small)
    o = 0
    for ev, eopp, eopp2, enf, enext, deferred in taken:
        dst = slice(o, o + len(ev))
        merged.ev[dst] = ev
        merged.eopp[dst] = eopp
        merged.eopp2[dst] = eopp2
        merged.enf[dst] = enf
        merged.enext[dst] = enext
        merged.deferred[dst] = deferred
        o += len(ev)
    merged.stamp[:o] = np.arange(o)
    merged.counters[1] = merged.counters[6] = o
    return merged


@numba.njit(**JIT_KERNEL)
def _permute_rows(a, b, perm, inverse):
    """Reorder the rows of a and b in place, following the cycles of ``perm`` (no copy of
    the arrays): ``a[i] = a[perm[i]]`` for all i at once, or with ``inverse``
    ``a[perm[i]] = a[i]``."""
    done = np.zeros(perm.shape[0], np.bool_)
    for s in range(perm.shape[0]):
        if done[s]:
            continue
        if inverse:
            # the row at j belongs at perm[j]: carry it there, pick up the one it displaces
            x0, x1, x2 = a[s, 0], a[s, 1], a[s, 2]
            y0, y1, y2 = b[s, 0], b[s, 1], b[s, 2]
            j = s
            while True:
                t = perm[j]
                done[j] = True
                u0, u1, u2 = a[t, 0], a[t, 1], a[t, 2]
                w0, w1, w2 = b[t, 0], b[t, 1], b[t, 2]
                a[t, 0], a[t, 1], a[t, 2] = x0, x1, x2
                b[t, 0], b[t, 1], b[t, 2] = y0, y1, y2
                x0, x1, x2 = u0, u1, u2
                y0, y1, y2 = w0, w1, w2
                j = t
                if j == s:
                    break
        else:
            # position j takes the row at perm[j]; the first row moved is kept aside
            x0, x1, x2 = a[s, 0], a[s, 1], a[s, 2]
            y0, y1, y2 = b[s, 0], b[s, 1], b[s, 2]
            j = s
            while True:
                done[j] = True
                k = perm[j]
                if k == s:
                    a[j, 0], a[j, 1], a[j, 2] = x0, x1, x2
                    b[j, 0], b[j, 1], b[j, 2] = y0, y1, y2
                    break
                a[j, 0], a[j, 1], a[j, 2] = a[k, 0], a[k, 1], a[k, 2]
                b[j, 0], b[j, 1], b[j, 2] = b[k, 0], b[k, 1], b[k, 2]
                j = k


@numba.njit(**JIT_KERNEL)
def _renumber(faces, perm):
    """Vertex numbers of the sorted cloud to the input's, in place."""
    for f in range(faces.shape[0]):
        for c in range(3):
            faces[f, c] = perm[faces[f, c]]


def _cell_sorted(points: np.ndarray, normals: np.ndarray, cell: float, in_place: bool):
    """The points sorted by cell of a grid of ``cell``: the neighbours every pivot visits then
    lie close together in memory (several times fewer cache misses on large clouds).

    Returns
    -------
    perm : (n,) int32
        Input index of each sorted point.
    grid : _Grid
        The grid over the sorted points (its order is the identity).
    points, normals : (n, 3) float64
        Sorted: copies, or the given arrays reordered when ``in_place``.
    """
    grid = _build_grid(points, cell)
    perm = grid.order
    grid = _Grid(grid.origin, grid.cell, grid.dims, grid.keys, grid.starts, np.arange(len(points), dtype=np.int32), grid.rows)
    if in_place:
        _permute_rows(points, normals, perm, False)
        return perm, grid, points, normals
    # np.take: several times faster than fancy indexing for rows
    return (
        perm,
        grid,
        np.asarray(np.take(points, perm, axis=0), np.float64),
        np.asarray(np.take(normals, perm, axis=0), np.float64),
    )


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
    in_place: bool = False,
) -> PivotResult:
    """Mesh points by pivoting balls of the given diameters, one pass each.

    Clouds of at least ``2 * region_points`` points (without ``initial_faces``) get their
    first pass region by region: slabs of the cell-sorted cloud along its longest axis,
    pivoted by up to ``workers`` threads at once (the kernel runs without the GIL). A region
    adds faces between its own points only, but against all points (every ball is empty of
    the whole cloud), and leaves an edge on the front where its ball first touches another
    region's point; the first pass over all points then closes the seams, and the larger
    balls follow. The regions depend on the cloud only, so the output is the same for any
    number of workers.

    Parameters
    ----------
    points : (n, 3) float
        Finite point coordinates (best centred near the origin for precision).
    normals : (n, 3) float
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
    in_place : bool
        ``points`` and ``normals`` are float64 C-contiguous arrays the caller lets this
        function reorder during the call (instead of making sorted copies); their order is
        restored before it returns or raises.

    Returns
    -------
    PivotResult
    """
    n = len(points)
    if in_place:
        for a in (points, normals):
            if a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
                raise ValueError("in_place needs writeable C-contiguous float64 arrays")
    else:
        points = np.asarray(points)
        normals = np.asarray(normals)
    if n == 0:
        return PivotResult(np.zeros((0, 3), np.int32), [PivotPass(float(d), 0, 0) for d in diameters], 0)
    d0 = float(diameters[0])
    perm, first, P, N = _cell_sorted(points, normals, d0, in_place)
    held = [first]  # handed over: the grid is freed after the first pass
    del first
    try:
        return _pivot_sorted(P, N, perm, held, diameters, initial_faces, rotate_ball, max_neighbors, on_pass, region_points, workers)
    finally:
        if in_place:
            _permute_rows(points, normals, perm, True)


def _pivot_sorted(P, N, perm, held, diameters, initial_faces, rotate_ball, max_neighbors, on_pass, region_points, workers):
    """:func:`ball_pivot` on the cell-sorted cloud; faces are returned in input numbers.
    ``held``: a list holding the first ball's grid, emptied here."""
    first = held.pop()
    n = len(P)
    d0 = float(diameters[0])
    vhead = np.full(n, -1, np.int32)
    seed_blocked = np.zeros(n, np.int8)
    n_regions = 1
    if region_points > 0 and (initial_faces is None or len(initial_faces) == 0):
        n_regions = min(MAX_REGIONS, n // region_points)
    # one output buffer, a part for each front: the faces are compacted and renumbered in
    # it at the end (no second copy of them)
    region_added = region_seeds = 0
    if n_regions > 1:
        t0 = time.perf_counter()
        ranges = _region_ranges(P, first, n_regions)
        caps = [_face_capacity(hi - lo) for lo, hi in ranges]
        buffer = np.empty((sum(caps) + max(1024, n // 8), 3), np.int32)
        offsets = np.concatenate([[0], np.cumsum(caps)])
        with ThreadPoolExecutor(max(1, min(int(workers), len(ranges)))) as pool:
            runs = [
                pool.submit(_pivot_region, P, N, first, vhead, seed_blocked, buffer[o : o + c], own, 0.5 * d0, rotate_ball, max_neighbors)
                for own, o, c in zip(ranges, offsets, caps)
            ]
            results = [run.result() for run in runs]
        del runs  # (the futures hold the fronts too)
        fronts = [front for front, _ in results]
        region_seeds = sum(seeds for _, seeds in results)
        region_added = sum(f.n_faces for f in fronts)
        parts = [f.faces[: f.n_faces] for f in fronts]
        del results
        front = _merge_fronts(fronts, ranges, vhead, buffer[offsets[-1] :])
        del fronts
        logger.debug(
            "first pass in %d regions: %d triangles, %d live edges (%.2f s)",
            len(ranges),
            region_added,
            int(front.counters[1]),
            time.perf_counter() - t0,
        )
    else:
        parts = []
        buffer = np.empty((_face_capacity(n), 3), np.int32)
        front = _Front(vhead, seed_blocked, buffer, _edge_capacity(n))
        if initial_faces is not None and len(initial_faces):
            rank_of = np.empty(n, np.int32)
            rank_of[perm] = np.arange(n, dtype=np.int32)
            _load(front, np.ascontiguousarray(rank_of[np.asarray(initial_faces, np.int64)]))
            del rank_of

    passes: list[PivotPass] = []
    # points of given faces were reached before the first pass; the regions' ones by it
    reached_before = 0 if n_regions > 1 else int(np.count_nonzero(vhead != -1))
    for i, d in enumerate(diameters):
        radius = 0.5 * float(d)
        if not (front.enf[: front.counters[1]] == 1).any() and (vhead != -1).all():
            # no front edge and no unused point: the pass would find nothing
            added = seeds = 0
        else:
            t0 = time.perf_counter()
            grid = first if i == 0 else _build_grid(P, 2.0 * radius)
            # the larger balls of later passes only go where the spacing calls for them
            added, seeds = _pass(
                P, N, radius, grid, front, rotate_ball, max_neighbors, (0, n), MAX_BLOCK_POINTS if i else -1,
                only_deferred=(i == 0 and n_regions > 1),
            )
            del grid
            logger.debug("pass over all points, diameter %.6g: %.2f s", d, time.perf_counter() - t0)
        if i == 0:
            first = None  # the first ball's grid is not held beside the next one
        if i == 0:
            added, seeds = added + region_added, seeds + region_seeds
        reached = int(np.count_nonzero(vhead != -1))
        passes.append(PivotPass(float(d), int(added), int(seeds), reached - reached_before))
        reached_before = reached
        logger.info("pass diameter %.6g: %d triangles (%d seeds)", d, added, seeds)
        if on_pass is not None:
            on_pass(len(passes), len(diameters))
    boundary = front.boundary_edges()
    boundary_vertices = perm[front.boundary_vertices()]
    parts.append(front.faces[: front.n_faces])
    del front, vhead, seed_blocked, first  # only the faces are needed from here on
    o = 0
    for part in parts:
        if len(part) and part.ctypes.data != buffer[o:].ctypes.data:
            # (numpy buffers an overlapping move; a front that grew has its own array)
            buffer[o : o + len(part)] = part
        o += len(part)
    del parts
    faces = buffer[:o]
    _renumber(faces, perm)
    return PivotResult(faces, passes, boundary, boundary_vertices)


def warm_up(initial_faces: bool = False) -> None:
    """Load the compiled kernels (from numba's cache; compiled on the very first run) by
    pivoting a tiny cloud, so that a caller can overlap this fixed cost with reading its
    input. Loads the same specialisations as :func:`ball_pivot` on real clouds; the kernel
    that enters given faces (scan sets, slices) only with ``initial_faces``: otherwise a
    first run compiles it only if it needs it."""
    t = np.linspace(0.0, 1.0, 5)
    grid = np.stack(np.meshgrid(t, t), axis=-1).reshape(-1, 2)
    points = np.column_stack([grid, np.zeros(len(grid))])
    normals = np.tile([0.0, 0.0, 1.0], (len(grid), 1))
    ball_pivot(points, normals, [0.5], initial_faces=np.array([[0, 1, 5]]) if initial_faces else None)
