"""Normal estimation: PCA over k nearest neighbours, then a consistent orientation.

Orientation either faces a viewpoint (the scanner position) or is propagated over the
k-nearest-neighbour graph along its minimum spanning tree (Hoppe et al. 1992), so that
the sign only crosses between nearly parallel normals of neighbours that lie side by
side on the surface. Which way each connected piece of the graph then faces is a rule:

* ``"outward"``: the normals at its top face up, which is outwards for a closed surface;
* ``"up"``: the sensor side of an open scan seen from above (terrain, a forest plot, a
  range map in its scanner's frame): the normals that are clearly not horizontal are
  turned up outright, the orientation spreads from them over the steep parts (walls,
  trunks) along the spanning tree, and a piece they do not reach faces up on balance;
* ``"viewpoint"``: every normal faces a given scanner position.

``"auto"`` tells a closed surface from an open one by how much the propagated normals
face one way: over a closed surface they cancel out (the integral of the normal over a
closed surface is zero), over an open sheet they add up (to its projected area). Open
surfaces get ``"up"``, closed ones ``"outward"``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .config import ORIENT_MODES
from .errors import ConfigError, InputError
from .kernels import JIT_HELPER, JIT_KERNEL

__all__ = [
    "ORIENT_RULES",
    "OrientedNormals",
    "pca_normals",
    "orient_normals_mst",
    "orient_normals_up",
    "orient_normals_towards",
    "continue_orientation",
    "join_signs",
    "surface_balance",
    "choose_orientation",
    "height_ratio",
    "steep_share",
    "is_height_field",
    "check_orient",
    "estimate_normals",
    "estimate_oriented_normals",
]

logger = logging.getLogger(__name__)

#: rows per neighbour query; bounds the query's temporary distance/index arrays
_CHUNK = 200_000
#: MST edge weights are quantised to this many levels so that a linear-time counting
#: sort orders them; the key is sqrt(weight), ~ angle / 2 for nearly parallel side-by-side
#: pairs, which keeps resolution where the tree is decided (one level ~ 0.002 degrees)
_WEIGHT_LEVELS = np.iinfo(np.uint16).max

#: orientation rules: ``auto`` chooses ``up`` or ``outward`` (see the module's docstring)
ORIENT_RULES = ORIENT_MODES
#: under the ``up`` rule, normals with ``|n_z|`` at least this (45 degrees or less from
#: vertical) are turned up outright; the steeper ones are reached by propagation. Two
#: normals so turned are never more than 90 degrees apart, so the prescribed signs never
#: contradict the agreement of neighbours that the propagation keeps (with a lower limit,
#: rough ground and vegetation lose faces: on the Lone Star scan 0.3 gave 24 % more
#: boundary edges)
UP_NZ = 0.5 ** 0.5
#: a cloud whose propagated normals face one way by at least this (see
#: :func:`surface_balance`) is an open surface: closed ones measure 0.02 or less (the
#: bunny, the Happy Buddha, the dragon, Armadillo, Lucy, Igea), open scans 0.3 or more
#: (aerial tiles, a terrestrial forest scan, range maps)
OPEN_BALANCE = 0.15
#: ``auto`` decides on at most this many points (a fixed pseudo-random sample), so that an
#: in-core run and a streamed one, which never holds the whole cloud, decide alike
AUTO_SAMPLE = 200_000


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be an (n, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise InputError(f"points contain {int((~np.isfinite(p).all(axis=1)).sum())} rows with NaN or inf coordinates")
    return p


def _as_normals(normals: np.ndarray, n: int) -> np.ndarray:
    v = np.asarray(normals, dtype=np.float64)
    if v.shape != (n, 3):
        raise InputError(f"normals must be an ({n}, 3) array matching the points, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError(f"normals contain {int((~np.isfinite(v).all(axis=1)).sum())} rows with NaN or inf components")
    return v


def _check_k(k: int) -> int:
    if int(k) != k or k < 1:
        raise ConfigError(f"the number of neighbours k must be a positive integer, got {k!r}")
    return int(k)


def _run_blocks(kernel: Callable[[int, int], None], n: int, workers: int) -> None:
    """Call ``kernel(start, stop)`` over row blocks covering ``range(n)`` on ``workers`` threads.

    The kernels are compiled with ``nogil``, so plain threads run them in parallel;
    unlike numba's ``parallel=True`` (an OpenMP or TBB runtime) this stays safe in
    processes forked later and under callers' own thread pools.
    """
    threads = (os.cpu_count() or 1) if workers is None or workers < 1 else int(workers)
    threads = max(1, min(threads, n // 10_000))  # small clouds: not worth a thread
    bounds = np.linspace(0, n, threads + 1).astype(np.int64)
    if threads == 1:
        kernel(0, n)
        return
    with ThreadPoolExecutor(threads) as pool:
        for f in [pool.submit(kernel, int(s), int(e)) for s, e in zip(bounds[:-1], bounds[1:])]:
            f.result()


class _Neighbours:
    """k-nearest-neighbour table of a cloud, in the kd-tree's leaf order.

    Attributes
    ----------
    perm : (n,) intp
        ``points[perm]`` is the cloud in leaf order: spatially close points are close in
        memory, which makes every later gather cache friendly (2-3x faster queries).
    points : (n, 3) float64
        ``points[perm]``.
    index : (n, kk) int32 or int64
        Neighbours of each (reordered) point, itself included, in reordered numbering;
        ``kk = min(k, n - 1) + 1``.
    """

    def __init__(self, points: np.ndarray, k: int, workers: int) -> None:
        n = len(points)
        kk = min(k, n - 1) + 1
        # a sliding-midpoint tree builds ~2x faster than a median-balanced one and
        # queries about as fast on surface samples
        tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
        self.perm = np.asarray(tree.indices, dtype=np.intp)
        inverse = np.empty(n, dtype=np.int32 if n < 2**31 else np.int64)
        inverse[self.perm] = np.arange(n, dtype=inverse.dtype)
        self.points = points[self.perm]
        self.index = np.empty((n, kk), dtype=inverse.dtype)
        ks = np.arange(1, kk + 1)  # a list of k keeps the output 2-D even for kk == 1
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            _, i = tree.query(self.points[s:e], k=ks, workers=workers)
            self.index[s:e] = inverse[i]

    def scatter(self, values: np.ndarray) -> np.ndarray:
        """Rows given in leaf order, returned in the caller's point order."""
        out = np.empty_like(values)
        out[self.perm] = values
        return out


@njit(**JIT_HELPER)
def _smallest_eigenvector(a: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3 x 3 matrix.

    Cyclic Jacobi rotations: unconditionally stable and accurate for the nearly
    singular matrices of flat neighbourhoods; a zero or rank-deficient matrix still
    yields an orthonormal basis, so the result is always a unit vector. ``a`` is
    overwritten, ``v`` is workspace.
    """
    for r in range(3):
        for c in range(3):
            v[r, c] = 1.0 if r == c else 0.0
    scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2])
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        if off <= (1e-36 * scale) * scale or off < 1e-300:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if abs(apq) < 1e-300:
                    continue
                theta = 0.5 * (a[q, q] - a[p, p]) / apq
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                    if theta < 0:
                        t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                tau = s / (1.0 + c)
                a[p, p] -= t * apq
                a[q, q] += t * apq
                a[p, q] = 0.0
                a[q, p] = 0.0
                r = 3 - p - q  # the remaining index
                g = a[r, p]
                h = a[r, q]
                a[r, p] = a[p, r] = g - s * (h + g * tau)
                a[r, q] = a[q, r] = h + s * (g - h * tau)
                for m in range(3):
                    g = v[m, p]
                    h = v[m, q]
                    v[m, p] = g - s * (h + g * tau)
                    v[m, q] = h + s * (g - h * tau)
    best = 0
    for m in range(1, 3):
        if a[m, m] < a[best, best]:
            best = m
    norm = np.sqrt(v[0, best] ** 2 + v[1, best] ** 2 + v[2, best] ** 2)
    # deterministic sign: the largest-magnitude component is positive
    big = 0
    for m in range(1, 3):
        if abs(v[m, best]) > abs(v[big, best]):
            big = m
    if v[big, best] < 0:
        norm = -norm
    for m in range(3):
        out[m] = v[m, best] / norm


@njit(**JIT_KERNEL)
def _pca_kernel(points: np.ndarray, index: np.ndarray, start: int, stop: int, out: np.ndarray) -> None:
    """Smallest-eigenvalue eigenvector of each neighbourhood's covariance.

    Parameters
    ----------
    points : (n, 3) float64
    index : (n, kk) int
        Neighbourhood of each point (itself included).
    start, stop : int
        Rows to compute.
    out : (n, 3) float64
        Receives unit normals, largest-magnitude component positive, in rows ``start:stop``.
    """
    kk = index.shape[1]
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for i in range(start, stop):
        mx = 0.0
        my = 0.0
        mz = 0.0
        for c in range(kk):
            j = index[i, c]
            mx += points[j, 0]
            my += points[j, 1]
            mz += points[j, 2]
        mx /= kk
        my /= kk
        mz /= kk
        # two-pass (centred) covariance: no cancellation for clouds far from the origin
        sxx = sxy = sxz = syy = syz = szz = 0.0
        for c in range(kk):
            j = index[i, c]
            dx = points[j, 0] - mx
            dy = points[j, 1] - my
            dz = points[j, 2] - mz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        a[0, 0] = sxx
        a[1, 1] = syy
        a[2, 2] = szz
        a[0, 1] = a[1, 0] = sxy
        a[0, 2] = a[2, 0] = sxz
        a[1, 2] = a[2, 1] = syz
        _smallest_eigenvector(a, v, out[i])


@njit(**JIT_KERNEL)
def _edge_keys(
    points: np.ndarray,
    unit: np.ndarray,
    index: np.ndarray,
    levels: int,
    start: int,
    stop: int,
    key: np.ndarray,
    agree: np.ndarray,
    keep: np.ndarray,
) -> None:
    """Quantised MST weights of the neighbour graph's edges, for rows ``start:stop``.

    The weight of edge ``(i, j)`` with unit direction ``d`` is
    ``(1 - |n_i . n_j| + |n_i . d| |n_j . d|) / 2``: Hoppe's ``1 - |n_i . n_j|``, plus a
    penalty for edges that run along both normals. Such edges jump across a thin gap
    between two sheets (a fold, the two sides of a thin part), where the normals are
    parallel but must point opposite ways; with the plain weight they cost nothing
    and flip whole regions (Happy Buddha res3 scan: 59% of normals agree with its mesh
    without the penalty, 99% with it).

    Parameters
    ----------
    points : (n, 3) float64
    unit : (n, 3) float64
        Unit (or zero) normals.
    index : (n, kk) int
        Neighbour table; edge ``(i, c)`` joins ``i`` and ``index[i, c]``.
    levels : int
        Largest key.
    start, stop : int
        Rows to compute.
    key : (n, kk) uint16
        ``round(sqrt(weight) * levels)``, monotone in the weight.
    agree : (n, kk) int8
        +1 where the two normals point the same way, else -1.
    keep : (n, kk) bool
        False for self edges and for the second copy of a mutual pair (kept from
        the smaller index's row), so each undirected edge is considered once.
    """
    kk = index.shape[1]
    for i in range(start, stop):
        for c in range(kk):
            j = index[i, c]
            use = j != i
            if use and j < i:
                for d in range(kk):
                    if index[j, d] == i:
                        use = False
                        break
            keep[i, c] = use
            dot = unit[i, 0] * unit[j, 0] + unit[i, 1] * unit[j, 1] + unit[i, 2] * unit[j, 2]
            dx = points[j, 0] - points[i, 0]
            dy = points[j, 1] - points[i, 1]
            dz = points[j, 2] - points[i, 2]
            length2 = dx * dx + dy * dy + dz * dz
            across = 0.0  # duplicates: no direction, no penalty
            if length2 > 0:
                ai = unit[i, 0] * dx + unit[i, 1] * dy + unit[i, 2] * dz
                aj = unit[j, 0] * dx + unit[j, 1] * dy + unit[j, 2] * dz
                across = abs(ai * aj) / length2
            w = 0.5 * (1.0 - abs(dot) + across)
            w = min(max(w, 0.0), 1.0)
            key[i, c] = np.uint16(np.sqrt(w) * levels + 0.5)
            agree[i, c] = -1 if dot < 0 else 1


@njit(**JIT_KERNEL)
def _sorted_edges(key: np.ndarray, keep: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Flat ids of the kept edges, by increasing key, ties by id (a stable counting sort).

    Parameters
    ----------
    key : (n, kk) uint16
    keep : (n, kk) bool
    like : array
        Its dtype is the output's (int32 when ``n * kk`` fits: half the memory).

    Returns
    -------
    (e,) int32 or int64
        Flat edge ids ``i * kk + c``.
    """
    flat_key = key.ravel()
    flat_keep = keep.ravel()
    start = np.zeros(65537, dtype=np.int64)
    for e in range(flat_key.size):
        if flat_keep[e]:
            start[np.int64(flat_key[e]) + 1] += 1
    for b in range(65536):
        start[b + 1] += start[b]
    order = np.empty(start[65536], dtype=like.dtype)
    for e in range(flat_key.size):
        if flat_keep[e]:
            b = np.int64(flat_key[e])
            order[start[b]] = e
            start[b] += 1
    return order


def _pca_core(nb: _Neighbours, workers: int) -> np.ndarray:
    """Unit normals (leaf order) with the deterministic sign."""
    out = np.empty((len(nb.points), 3))
    _run_blocks(lambda s, e: _pca_kernel(nb.points, nb.index, s, e, out), len(out), workers)
    return out


@njit(**JIT_HELPER)
def _find(parent: np.ndarray, parity: np.ndarray, x: int) -> tuple[int, int]:
    """Root of ``x`` and the sign of ``x`` relative to it, compressing the path."""
    r = x
    p = 1
    while parent[r] != r:
        p *= parity[r]
        r = parent[r]
    y = x
    py = p
    while parent[y] != y:
        nxt = parent[y]
        pn = py * parity[y]
        parent[y] = r
        parity[y] = py
        y = nxt
        py = pn
    return r, p


@njit(**JIT_HELPER)
def _roots(parent: np.ndarray, parity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every node's root (int64) and sign relative to it (int8), compressing the paths."""
    n = parent.size
    root = np.empty(n, dtype=np.int64)
    sign = np.empty(n, dtype=np.int8)
    for x in range(n):
        r, p = _find(parent, parity, x)
        root[x] = r
        sign[x] = p
    return root, sign


@njit(**JIT_KERNEL)
def _kruskal_signs(
    order: np.ndarray, index: np.ndarray, agree: np.ndarray, fixed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Kruskal's minimum spanning forest with sign-carrying union-find.

    Every accepted edge fixes the relative sign of its two endpoints so that their
    normals agree; composing those signs along tree paths is exactly the propagation
    of a traversal from the root, without building the tree. Points with a prescribed
    sign are joined into one piece before any edge, with those signs: the orientation
    then spreads out from them as if they were one root.

    Parameters
    ----------
    order : (e,) int64
        Flat edge ids ``i * kk + c`` (edge from ``i`` to ``index[i, c]``), lightest first.
    index : (n, kk) int
        Neighbour table.
    agree : (n, kk) int8
        +1 where the two normals of an edge already point the same way, else -1.
    fixed : (n,) int8
        Prescribed sign of each normal, or 0 where it is free.

    Returns
    -------
    root : (n,) int64
        Representative of each point's connected piece.
    sign : (n,) int8
        Sign to apply to each normal, relative to its representative.
    """
    n, kk = index.shape
    parent = np.empty(n, dtype=index.dtype)  # int32 when it fits: half the cache misses
    for x in range(n):
        parent[x] = x
    parity = np.ones(n, dtype=np.int8)
    rank = np.zeros(n, dtype=np.uint8)
    merges = 0
    first = -1
    for x in range(n):
        if fixed[x] != 0:
            if first < 0:
                first = x
                rank[x] = 1
            else:
                parent[x] = first
                parity[x] = fixed[x] * fixed[first]
                merges += 1
    for t in range(order.size):
        if merges == n - 1:
            break
        e = order[t]
        i = e // kk
        c = e - i * kk
        j = index[i, c]
        if i == j:
            continue
        ri, pi = _find(parent, parity, i)
        rj, pj = _find(parent, parity, np.int64(j))
        if ri == rj:
            continue
        s = agree[i, c] * pi * pj
        if rank[ri] < rank[rj]:
            ri, rj = rj, ri
        parent[rj] = ri
        parity[rj] = s
        if rank[ri] == rank[rj]:
            rank[ri] += 1
        merges += 1
    return _roots(parent, parity)


@njit(**JIT_KERNEL)
def _join_signs_kernel(u: np.ndarray, v: np.ndarray, agree: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Kruskal over an edge list in the given order, with the sign-carrying union-find
    (union by size, the first endpoint's root kept on a tie): see :func:`join_signs`."""
    parent = np.arange(n)
    parity = np.ones(n, dtype=np.int8)
    size = np.ones(n, dtype=np.int64)
    for e in range(u.size):
        ri, pi = _find(parent, parity, u[e])
        rj, pj = _find(parent, parity, v[e])
        if ri == rj:
            continue
        if size[ri] < size[rj]:
            ri, rj, pi, pj = rj, ri, pj, pi
        parent[rj] = ri
        parity[rj] = agree[e] * pi * pj
        size[ri] += size[rj]
    return _roots(parent, parity)


def join_signs(u: np.ndarray, v: np.ndarray, agree: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Join ``n`` nodes along a spanning forest of weighted edges, fixing relative signs.

    The union-find that orients normals along a spanning tree, over an explicit edge
    list: each edge, in the given order (strongest first), that joins two components
    fixes their relative sign so that its endpoints agree (``agree > 0``) or disagree.

    Parameters
    ----------
    u, v : (e,) int64
        Endpoints of each edge, in ``[0, n)``.
    agree : (e,) int8
        +1 where the endpoints must have the same sign, -1 where opposite ones.
    n : int
        Nodes.

    Returns
    -------
    root : (n,) int64
        Representative of each node's component.
    sign : (n,) int8
        Sign of each node relative to its representative.
    """
    return _join_signs_kernel(
        np.ascontiguousarray(u, dtype=np.int64), np.ascontiguousarray(v, dtype=np.int64),
        np.ascontiguousarray(agree, dtype=np.int8), int(n),
    )


def _outward_flips(points: np.ndarray, normals: np.ndarray, label: np.ndarray, m: int) -> np.ndarray:
    """Per point, -1 where its piece must be turned over, else +1.

    Each piece is turned so that the normals of its ``m`` highest points face up (+z)
    on balance: the outward normal at the top of a closed surface is +z, and up is the
    outer side of terrain and of open scans seen from above. A vote rather than the
    single highest point, so that one noisy normal cannot decide.

    Parameters
    ----------
    points, normals : (n, 3) float64
        Normals consistently signed within each piece.
    label : (n,) int
        Piece of each point.
    m : int
        Points that vote per piece.

    Returns
    -------
    (n,) float64
    """
    n = len(points)
    o = np.lexsort((points[:, 2], label))  # grouped by piece, then by height
    lab = label[o]
    last = np.r_[np.flatnonzero(lab[1:] != lab[:-1]), n - 1]  # each piece's top row in o
    piece_of_row = np.repeat(np.arange(len(last)), np.diff(np.r_[-1, last]))
    below_top = last[piece_of_row] - np.arange(n)
    voters = o[below_top < m]
    vote = np.bincount(label[voters], normals[voters, 2], minlength=n)
    return np.where(vote[label] < 0, -1.0, 1.0)


def _up_flips(normals: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Per point, -1 where its piece faces down on balance (sum of ``n_z`` below 0), else +1.

    Parameters
    ----------
    normals : (n, 3) float64
        Normals consistently signed within each piece.
    label : (n,) int
        Piece of each point.

    Returns
    -------
    (n,) float64
    """
    vote = np.bincount(label, normals[:, 2], minlength=len(normals))
    return np.where(vote[label] < 0, -1.0, 1.0)


def _up_signs(normals: np.ndarray) -> np.ndarray:
    """(n,) int8: the sign turning each normal up where ``|n_z| >= UP_NZ``, else 0 (free)."""
    z = normals[:, 2]
    return np.where(z >= UP_NZ, 1, np.where(z <= -UP_NZ, -1, 0)).astype(np.int8)


def _orient_core(
    nb: _Neighbours, normals: np.ndarray, workers: int, fixed: np.ndarray | None = None, rule: str = "outward"
) -> tuple[np.ndarray, np.ndarray]:
    """Signs (+1/-1) making ``normals`` (leaf order) consistent and facing as ``rule``
    says, and the piece (connected part of the neighbour graph) of each point, both in
    leaf order.

    ``fixed`` ((n,) int8, leaf order, optional) prescribes the sign of some normals (0
    elsewhere): the piece they join keeps those signs. Under ``rule="outward"`` the other
    pieces face outwards (their top faces up); under ``"up"`` every normal with
    ``|n_z| >= UP_NZ`` is prescribed up (``fixed`` is not used) and every piece faces up
    on balance."""
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    unit = normals / np.where(length > 0, length, 1.0)[:, None]
    if rule == "up":
        fixed = _up_signs(unit)
    n, kk = nb.index.shape
    key = np.empty((n, kk), dtype=np.uint16)
    agree = np.empty((n, kk), dtype=np.int8)
    keep = np.empty((n, kk), dtype=np.bool_)
    _run_blocks(
        lambda s, e: _edge_keys(nb.points, unit, nb.index, _WEIGHT_LEVELS, s, e, key, agree, keep), n, workers
    )
    # a stable counting sort: linear time, ties in row order, so the spanning tree
    # (and every result) is reproducible
    like = np.empty(0, np.int32 if n * kk < 2**31 else np.int64)
    order = _sorted_edges(key, keep, like)
    del key, keep
    if fixed is None:
        fixed = np.zeros(n, np.int8)
    label, sign = _kruskal_signs(order, nb.index, agree, fixed)
    del order
    oriented = unit * sign[:, None]
    if rule == "up":
        # the piece joining the prescribed normals faces up on balance too: one vote rule
        # for every piece, which a streamed run applies to pieces joined across slices
        return sign * _up_flips(oriented, label), label
    flips = _outward_flips(nb.points, oriented, label, kk)
    prescribed = np.flatnonzero(fixed)
    if len(prescribed):
        first = prescribed[0]
        joined = label == label[first]
        flips[joined] = float(fixed[first] * sign[first])
    return sign * flips, label


def _continue_core(nb: _Neighbours, normals: np.ndarray, kept: np.ndarray, workers: int) -> np.ndarray:
    """Signs (+1/-1, leaf order) spreading the orientation of the ``kept`` normals over
    the pieces they lie in; a piece with none keeps its orientation."""
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    unit = normals / np.where(length > 0, length, 1.0)[:, None]
    n, kk = nb.index.shape
    key = np.empty((n, kk), dtype=np.uint16)
    agree = np.empty((n, kk), dtype=np.int8)
    keep = np.empty((n, kk), dtype=np.bool_)
    _run_blocks(
        lambda s, e: _edge_keys(nb.points, unit, nb.index, _WEIGHT_LEVELS, s, e, key, agree, keep), n, workers
    )
    like = np.empty(0, np.int32 if n * kk < 2**31 else np.int64)
    order = _sorted_edges(key, keep, like)
    del key, keep
    label, sign = _kruskal_signs(order, nb.index, agree, kept.astype(np.int8))
    del order
    # the kept rows are one piece whose signs are relative to its root: each of them keeps its own
    first = int(np.flatnonzero(kept)[0])
    joined = label == label[first]
    # (elsewhere the spanning forest is the one the normals were oriented along: the
    # piece's majority is its orientation)
    vote = np.bincount(label, sign.astype(np.float64), minlength=n)
    flips = np.where(vote[label] < 0, -1.0, 1.0)
    flips[joined] = float(sign[first])
    return sign * flips


def continue_orientation(
    points: np.ndarray, normals: np.ndarray, kept: np.ndarray, k: int = 16, *, rule: str = "outward",
    workers: int = -1,
) -> np.ndarray:
    """Orient normals again from the rows whose sign is decided, as one spanning tree would.

    The ``kept`` normals keep their sign (those a neighbouring part of the cloud was
    meshed with, say); the orientation spreads from them over the rest of the pieces
    they lie in along the minimum spanning forest of the neighbour graph (see
    :func:`orient_normals_mst`), so that it continues theirs without a sign change where
    the kept rows end. Under ``rule="up"`` the normals with ``|n_z| >= UP_NZ`` keep their
    sign too, as :func:`orient_normals_up` prescribes them. A piece with no kept row
    keeps the orientation it has (normals oriented over the same graph are unchanged
    there).

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    normals : (n, 3) float64
        Oriented normals (need not be unit length).
    kept : (n,) bool
        Rows whose sign is decided.
    k : int
        Neighbours per point in the graph.
    rule : {"outward", "up"}
        The rule the normals were oriented by.
    workers : int
        Threads; -1 uses all cores.

    Returns
    -------
    (n, 3) float64
        ``normals`` with some rows negated; lengths are unchanged.

    Raises
    ------
    InputError
        ``points`` or ``normals`` have the wrong shape or non-finite values.
    ConfigError
        ``k`` is not a positive integer.
    """
    p = _as_points(points)
    v = _as_normals(normals, len(p))
    k = _check_k(k)
    kept = np.asarray(kept, bool)
    if rule == "up":
        length = np.sqrt(np.einsum("ij,ij->i", v, v))
        kept = kept | (np.abs(v[:, 2]) >= UP_NZ * length) & (length > 0)
    if len(p) == 0 or not kept.any():
        return v.copy()
    t0 = time.perf_counter()
    nb = _Neighbours(p, k, workers)
    sign = nb.scatter(_continue_core(nb, v[nb.perm], kept[nb.perm], workers))
    logger.debug("orientation of %d normals continued from %d in %.2f s", len(p), int(kept.sum()),
                 time.perf_counter() - t0)
    return v * sign[:, None]


def pca_normals(points: np.ndarray, k: int = 16, *, workers: int = -1) -> np.ndarray:
    """Unoriented unit normals by principal component analysis of each neighbourhood.

    The normal of a point is the eigenvector of the smallest eigenvalue of the
    covariance of the point and its ``k`` nearest neighbours. Its sign is fixed
    deterministically (largest-magnitude component positive); use
    :func:`orient_normals_mst` or :func:`orient_normals_towards` to orient it.

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    k : int
        Neighbours besides the point itself; fewer when the cloud has fewer than
        ``k + 1`` points.
    workers : int
        Threads for the neighbour query and the eigen solves; -1 uses all cores.

    Returns
    -------
    (n, 3) float64
        Unit normals. Degenerate neighbourhoods (duplicates, collinear points) give some
        unit vector orthogonal to whatever spread there is, never NaN.

    Raises
    ------
    InputError
        ``points`` is not (n, 3) or has non-finite coordinates.
    ConfigError
        ``k`` is not a positive integer.
    """
    p = _as_points(points)
    k = _check_k(k)
    if len(p) == 0:
        return np.zeros((0, 3))
    t0 = time.perf_counter()
    nb = _Neighbours(p, k, workers)
    out = nb.scatter(_pca_core(nb, workers))
    logger.debug("PCA normals of %d points in %.2f s", len(p), time.perf_counter() - t0)
    return out


def orient_normals_mst(
    points: np.ndarray,
    normals: np.ndarray,
    k: int = 16,
    *,
    workers: int = -1,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Flip normals into one consistent, outward-facing orientation.

    Signs are propagated over the k-nearest-neighbour graph along its minimum spanning
    forest with edge weights ``1 - |n_i . n_j|`` (Hoppe et al. 1992) plus a penalty for
    edges that run along both normals (they cross a gap between two sheets rather than
    follow the surface). Each connected piece is then turned over as a whole if needed
    so that the normals at its top face up (+z): outwards for closed surfaces, up for
    terrain and open scans.

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    normals : (n, 3) float64
        Normals to orient (any sign; need not be unit length).
    k : int
        Neighbours per point in the graph.
    workers : int
        Threads for the neighbour query and the edge weights; -1 uses all cores.
    reference : ((f,) int, (f, 3) float64), optional
        Rows of ``points`` whose orientation is already decided, and a normal for each
        giving its side (a neighbouring slice's, say). Those rows face their reference
        normal, and the orientation spreads from them over the piece they belong to,
        so that it continues a neighbour's without a seam; other pieces face outwards.

    Returns
    -------
    (n, 3) float64
        ``normals`` with some rows negated; lengths are unchanged.

    Raises
    ------
    InputError
        ``points`` or ``normals`` have the wrong shape or non-finite values.
    ConfigError
        ``k`` is not a positive integer.
    """
    p = _as_points(points)
    v = _as_normals(normals, len(p))
    k = _check_k(k)
    if len(p) == 0:
        return v.copy()
    fixed = None if reference is None else _prescribed_signs(v, np.asarray(reference[0], np.int64), reference[1])
    nb = _Neighbours(p, k, workers)
    return _orient_with(nb, v, workers, None if fixed is None else fixed[nb.perm])


def _prescribed_signs(normals: np.ndarray, rows: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n,) int8: the sign turning each of ``normals[rows]`` towards its reference, else 0.

    A reference at right angles to the normal (or zero) gives no side and leaves it free."""
    side = np.einsum("ij,ij->i", normals[rows], np.asarray(reference, np.float64))
    fixed = np.zeros(len(normals), np.int8)
    fixed[rows] = np.sign(side).astype(np.int8)
    return fixed


def _orient_with(
    nb: _Neighbours, normals: np.ndarray, workers: int, fixed: np.ndarray | None = None, rule: str = "outward"
) -> np.ndarray:
    t0 = time.perf_counter()
    sign = nb.scatter(_orient_core(nb, normals[nb.perm], workers, fixed, rule)[0])
    logger.debug("oriented %d normals in %.2f s", len(normals), time.perf_counter() - t0)
    return normals * sign[:, None]


def orient_normals_up(points: np.ndarray, normals: np.ndarray, k: int = 16, *, workers: int = -1) -> np.ndarray:
    """Flip normals into one consistent orientation that faces up: the sensor side of a
    surface scanned from above.

    Normals with ``|n_z| >= UP_NZ`` are turned up outright; the orientation spreads from
    them over the steeper normals (walls, trunks, cliffs) along the minimum spanning
    forest of the neighbour graph (see :func:`orient_normals_mst`), so that a wall takes
    the side of the ground or roof it joins. A piece of the graph with no such normal
    faces up on balance (the sum of its ``n_z`` is not negative).

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    normals : (n, 3) float64
        Normals to orient (any sign; need not be unit length).
    k : int
        Neighbours per point in the graph.
    workers : int
        Threads; -1 uses all cores.

    Returns
    -------
    (n, 3) float64
        ``normals`` with some rows negated; lengths are unchanged.

    Raises
    ------
    InputError
        ``points`` or ``normals`` have the wrong shape or non-finite values.
    ConfigError
        ``k`` is not a positive integer.
    """
    p = _as_points(points)
    v = _as_normals(normals, len(p))
    k = _check_k(k)
    if len(p) == 0:
        return v.copy()
    nb = _Neighbours(p, k, workers)
    return _orient_with(nb, v, workers, rule="up")


def orient_normals_towards(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Flip normals so that each faces the viewpoint: ``(viewpoint - p) . n >= 0``.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float64
    viewpoint : (3,) float64
        Scanner position.

    Returns
    -------
    (n, 3) float64
        ``normals`` with some rows negated.

    Raises
    ------
    InputError
        ``points`` or ``normals`` have the wrong shape or non-finite values.
    ConfigError
        ``viewpoint`` is not three finite numbers.
    """
    p = _as_points(points)
    v = _as_normals(normals, len(p))
    eye = _as_viewpoint(viewpoint)
    facing = np.einsum("ij,ij->i", eye - p, v)
    return np.where((facing < 0)[:, None], -v, v)


def _as_viewpoint(viewpoint: np.ndarray) -> np.ndarray:
    eye = np.asarray(viewpoint, dtype=np.float64)
    if eye.shape != (3,) or not np.isfinite(eye).all():
        raise ConfigError(f"viewpoint must be three finite numbers X,Y,Z, got {viewpoint!r}")
    return eye


def surface_balance(normals: np.ndarray, pieces: np.ndarray, area: np.ndarray | None = None) -> float:
    """How much consistently oriented normals face one way: the length of each piece's
    area-weighted normal sum, added over the pieces, per unit area.

    For a closed surface it is about 0 (the integral of the normal over a closed surface
    vanishes), for an open sheet the mean of ``|n . a|`` over it, ``a`` the direction it
    faces on balance (1 for a plane, about 0.9 for terrain); its sign within each piece
    does not matter.

    Parameters
    ----------
    normals : (n, 3) float64
        Unit normals, consistently signed within each piece.
    pieces : (n,) int
        Piece of each point.
    area : (n,) float64, optional
        Surface area each point stands for (any common scale); equal when not given,
        which suits evenly sampled clouds only.

    Returns
    -------
    float
        In ``[0, 1]``; 0 for no points.
    """
    n = len(normals)
    if n == 0:
        return 0.0
    w = np.ones(n) if area is None else np.asarray(area, np.float64)
    label = np.unique(np.asarray(pieces), return_inverse=True)[1].ravel()
    total = np.column_stack([np.bincount(label, normals[:, c] * w) for c in range(3)])
    return float(np.linalg.norm(total, axis=1).sum() / max(w.sum(), 1e-300))


#: the area a point stands for is capped at this many times the median: a far outlier
#: (whose neighbours are the surface, far away) would otherwise outweigh the whole cloud
AREA_CAP_MEDIANS = 16.0


def _point_area(nb: _Neighbours) -> np.ndarray:
    """(n,) float64, leaf order: the squared distance to the farthest of a point's
    neighbours, in proportion to the surface area it stands for (its k neighbours
    cover a disc of that radius), so that dense parts do not outweigh sparse ones;
    at most ``AREA_CAP_MEDIANS`` times the median."""
    d = nb.points[nb.index[:, -1]] - nb.points
    area = np.einsum("ij,ij->i", d, d)
    if len(area):
        np.minimum(area, AREA_CAP_MEDIANS * np.median(area), out=area)
    return area


def _balance_of(nb: _Neighbours, unoriented: np.ndarray, workers: int) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`surface_balance` of the outward orientation, with its signs and pieces (leaf order)."""
    sign, label = _orient_core(nb, unoriented, workers)
    return surface_balance(unoriented * sign[:, None], label, _point_area(nb)), sign, label


def _rule_of(balance: float) -> str:
    return "up" if balance >= OPEN_BALANCE else "outward"


def choose_orientation(points: np.ndarray, k: int = 16, *, workers: int = -1) -> tuple[str, float]:
    """The rule ``auto`` applies to a cloud: ``"up"`` for an open surface, ``"outward"``
    for a closed one.

    Normals are estimated and propagated over the whole of ``points`` (give a sample of a
    large cloud: :func:`estimate_oriented_normals` decides on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)``), and the cloud is open when
    their :func:`surface_balance` is at least ``OPEN_BALANCE``.

    Parameters
    ----------
    points : (n, 3) float64
    k : int
        Neighbours for PCA and the orientation graph.
    workers : int
        Threads; -1 uses all cores.

    Returns
    -------
    rule : str
        ``"up"`` or ``"outward"``.
    balance : float
        The measured :func:`surface_balance`.

    Raises
    ------
    InputError
        ``points`` is not (n, 3) or has non-finite coordinates.
    ConfigError
        ``k`` is not a positive integer.
    """
    rule, balance, _ = _orientation_and_steep_share(points, k, workers)
    return rule, balance


def _orientation_and_steep_share(points: np.ndarray, k: int, workers: int) -> tuple[str, float, float]:
    """:func:`choose_orientation` and, from the same PCA normals, :func:`steep_share`."""
    p = _as_points(points)
    k = _check_k(k)
    if len(p) < 3:
        return "outward", 0.0, 1.0
    nb = _Neighbours(p, k, workers)
    unoriented = _pca_core(nb, workers)
    balance = _balance_of(nb, unoriented, workers)[0]
    return _rule_of(balance), balance, _steep_share_of(unoriented)


def _steep_share_of(normals: np.ndarray) -> float:
    return float(np.mean(np.abs(normals[:, 2]) < STEEP_NZ))


#: an open cloud (the ``up`` rule) is meshed as a height field seen from above when its
#: height range is at most this fraction of its horizontal extent (aerial tiles measure
#: 0.06-0.1, a terrestrial forest plot 0.44; single range maps and scans of an object 0.65
#: or more: they are open, but seen from the side rather than from above) ...
HEIGHT_FIELD_RATIO = 0.5
#: ... and at most this share of its points have a steep normal (``|n_z|`` below
#: ``STEEP_NZ``, within about 17 degrees of horizontal): surfaces seen from the side, as
#: walls indoors or the trunks and crowns of a terrestrial forest scan (41 % of its points),
#: against 0.4-3.3 % for aerial tiles (facades, the edges of roofs and crowns)
HEIGHT_FIELD_STEEP_SHARE = 0.15
STEEP_NZ = 0.3
#: the horizontal extent is measured between these quantiles of x and y, so that a few
#: outliers do not widen it; the height range is the whole one (outliers in z only make
#: a cloud less of a height field)
_EXTENT_QUANTILES = (0.005, 0.995)


def _decision_sample(points: np.ndarray) -> np.ndarray:
    from .spacing import sample_rows

    p = np.asarray(points)
    return p[sample_rows(len(p), AUTO_SAMPLE)] if len(p) > AUTO_SAMPLE else p


def height_ratio(points: np.ndarray) -> float:
    """Height range over horizontal extent: ``(z range) / max(x range, y range)``, the
    horizontal ranges between the ``_EXTENT_QUANTILES`` of x and y, measured on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` (as ``auto`` decides).

    Parameters
    ----------
    points : (n, 3) float64

    Returns
    -------
    float
        ``inf`` for a cloud without horizontal extent.
    """
    p = _decision_sample(points)
    if len(p) == 0:
        return float("inf")
    lo, hi = np.quantile(p[:, :2], _EXTENT_QUANTILES, axis=0)
    horizontal = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    height = float(p[:, 2].max() - p[:, 2].min())
    return height / horizontal if horizontal > 0 else float("inf")


def steep_share(points: np.ndarray, k: int = 16, *, workers: int = -1) -> float:
    """Share of the points whose PCA normal is steep (``|n_z| < STEEP_NZ``), on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` (their own neighbourhoods)."""
    p = _decision_sample(points)
    if len(p) < 3:
        return 1.0
    return _steep_share_of(pca_normals(p, min(k, len(p) - 1), workers=workers))


def is_height_field(points: np.ndarray, k: int = 16, *, workers: int = -1, steep: float | None = None) -> bool:
    """Whether an open cloud is meshed as a height field seen from above: its
    :func:`height_ratio` is at most ``HEIGHT_FIELD_RATIO`` and its :func:`steep_share` at
    most ``HEIGHT_FIELD_STEEP_SHARE`` (both measured on the same fixed sample of rows, so
    that an in-core and a streamed run decide alike). ``steep``: that share, when already
    measured (see :attr:`OrientedNormals.steep_share`)."""
    ratio = height_ratio(points)
    if ratio > HEIGHT_FIELD_RATIO:
        logger.debug("height over width %.3f: not a height field", ratio)
        return False
    if steep is None:
        steep = steep_share(points, k, workers=workers)
    logger.debug("height over width %.3f, steep normals %.3f", ratio, steep)
    return steep <= HEIGHT_FIELD_STEEP_SHARE


def check_orient(orient: str, viewpoint: np.ndarray | None) -> str:
    """The rule that ``orient`` and ``viewpoint`` ask for together (``auto`` stays ``auto``).

    Raises
    ------
    ConfigError
        An unknown rule, ``viewpoint`` without a viewpoint, or a viewpoint with ``up`` or
        ``outward``.
    """
    if orient not in ORIENT_RULES:
        raise ConfigError(f"--orient must be one of {', '.join(ORIENT_RULES)}, got {orient!r}")
    if viewpoint is not None:
        if orient not in ("auto", "viewpoint"):
            raise ConfigError(f"--orient {orient} contradicts --viewpoint (which orients towards the viewpoint)")
        return "viewpoint"
    if orient == "viewpoint":
        raise ConfigError("--orient viewpoint needs --viewpoint X,Y,Z")
    return orient


@dataclass(frozen=True)
class OrientedNormals:
    """Output of :func:`estimate_oriented_normals`.

    Attributes
    ----------
    normals : (n, 3) float64
        Unit normals.
    pieces : (n,) int64
        A label per point (any integers; equal within a piece): the connected parts of
        the neighbour graph within which the orientation is consistent (with a
        viewpoint, each point is its own piece).
    rule : str
        The rule applied: ``"up"``, ``"outward"`` or ``"viewpoint"``.
    balance : float or None
        The :func:`surface_balance` ``auto`` decided on; None when the rule was given.
    steep_share : float or None
        The :func:`steep_share` of the points, when ``auto`` measured it on the way (from
        the same PCA normals); None otherwise.
    """

    normals: np.ndarray
    pieces: np.ndarray
    rule: str
    balance: float | None = None
    steep_share: float | None = None


def estimate_oriented_normals(
    points: np.ndarray,
    k: int = 16,
    *,
    orient: str = "auto",
    viewpoint: np.ndarray | None = None,
    workers: int = -1,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> OrientedNormals:
    """Oriented unit normals: PCA, then an orientation rule, and which rule it was.

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    k : int
        Neighbours besides the point itself, for both PCA and the orientation graph.
    orient : {"auto", "up", "outward", "viewpoint"}
        ``outward`` and ``up`` propagate one orientation over the neighbour graph (see
        :func:`orient_normals_mst` and :func:`orient_normals_up`); ``viewpoint`` (implied
        by ``viewpoint``) faces every normal towards it; ``auto`` is ``up`` for an open
        surface and ``outward`` for a closed one (:func:`choose_orientation`, on the
        sampled rows ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` of a large
        cloud).
    viewpoint : (3,) float64, optional
        Scanner position, in the coordinates of ``points``.
    workers : int
        Threads; -1 uses all cores.
    reference : ((f,) int, (f, 3) float64), optional
        Rows whose orientation is already decided and a normal giving each one's side;
        see :func:`orient_normals_mst`. Used by the ``outward`` rule only.

    Returns
    -------
    OrientedNormals

    Raises
    ------
    InputError
        ``points`` is not (n, 3) or has non-finite coordinates.
    ConfigError
        ``k`` is not a positive integer, ``viewpoint`` is not three finite numbers, or
        ``orient`` is unknown or contradicts ``viewpoint``.
    """
    p = _as_points(points)
    k = _check_k(k)
    eye = None if viewpoint is None else _as_viewpoint(viewpoint)
    rule = check_orient(orient, eye)
    if len(p) == 0:
        return OrientedNormals(np.zeros((0, 3)), np.zeros(0, np.int64), "outward" if rule == "auto" else rule)
    t0 = time.perf_counter()
    nb = _Neighbours(p, k, workers)  # one neighbour table serves PCA and orientation
    t1 = time.perf_counter()
    unoriented = _pca_core(nb, workers)
    t2 = time.perf_counter()
    balance = steep = None
    done = None
    if rule == "viewpoint":
        out = orient_normals_towards(p, nb.scatter(unoriented), eye)
        pieces = np.arange(len(p), dtype=np.int64)
    else:
        fixed = None
        if reference is not None:
            leaf = np.empty(len(p), np.int64)
            leaf[nb.perm] = np.arange(len(p))
            fixed = _prescribed_signs(unoriented, leaf[np.asarray(reference[0], np.int64)], reference[1])
        if rule == "auto":
            if len(p) <= AUTO_SAMPLE:
                # the whole cloud is the sample: its outward orientation is measured, and kept if chosen
                balance, sign, label = _balance_of(nb, unoriented, workers)
                done = (sign, label) if fixed is None else None
                steep = _steep_share_of(unoriented)
            else:
                from .spacing import sample_rows

                _, balance, steep = _orientation_and_steep_share(p[sample_rows(len(p), AUTO_SAMPLE)], k, workers)
            rule = _rule_of(balance)
            logger.debug("surface balance %.3f: orientation %s", balance, rule)
        if rule == "outward" and done is not None:
            sign, label = done
        else:
            sign, label = _orient_core(nb, unoriented, workers, fixed, rule)
        out = nb.scatter(unoriented * sign[:, None])
        pieces = nb.scatter(label)
    logger.debug(
        "normals of %d points: neighbours %.2f s, PCA %.2f s, orientation (%s) %.2f s",
        len(p),
        t1 - t0,
        t2 - t1,
        rule,
        time.perf_counter() - t2,
    )
    return OrientedNormals(out, pieces, rule, balance, steep)


def estimate_normals(
    points: np.ndarray,
    k: int = 16,
    *,
    viewpoint: np.ndarray | None = None,
    orient: str = "auto",
    workers: int = -1,
    return_pieces: bool = False,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Oriented unit normals: PCA, then orientation by a rule (see :func:`estimate_oriented_normals`).

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    k : int
        Neighbours besides the point itself, for both PCA and the orientation graph.
    viewpoint : (3,) float64, optional
        Scanner position; when given every normal faces it.
    orient : {"auto", "up", "outward", "viewpoint"}
        The orientation rule without a viewpoint: ``auto`` faces open surfaces up and
        closed ones outwards.
    workers : int
        Threads; -1 uses all cores.
    return_pieces : bool
        Also return the piece of each point: the connected parts of the neighbour graph
        within which the orientation is consistent (with a viewpoint, each point is its
        own piece).
    reference : ((f,) int, (f, 3) float64), optional
        Rows whose orientation is already decided and a normal giving each one's side;
        see :func:`orient_normals_mst`. Used by the ``outward`` rule only.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals.
    pieces : (n,) int64
        Only with ``return_pieces``: a label per point (any integers; equal within a piece).

    Raises
    ------
    InputError
        ``points`` is not (n, 3) or has non-finite coordinates.
    ConfigError
        ``k`` is not a positive integer, ``viewpoint`` is not three finite numbers, or
        ``orient`` is unknown or contradicts ``viewpoint``.
    """
    result = estimate_oriented_normals(
        points, k, orient=orient, viewpoint=viewpoint, workers=workers, reference=reference
    )
    return (result.normals, result.pieces) if return_pieces else result.normals
