"""The k-nearest-neighbour table of a cloud and the PCA normals over it (compiled), with
the graph edges between neighbours that orientation propagates over."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ..errors import ConfigError, InputError
from ..kernels import JIT_HELPER, JIT_KERNEL

logger = logging.getLogger(__name__)

#: rows per neighbour query; bounds the query's temporary distance/index arrays
_CHUNK = 200_000


def as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be an (n, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise InputError(f"points contain {int((~np.isfinite(p).all(axis=1)).sum())} rows with NaN or inf coordinates")
    return p


def as_normals(normals: np.ndarray, n: int) -> np.ndarray:
    v = np.asarray(normals, dtype=np.float64)
    if v.shape != (n, 3):
        raise InputError(f"normals must be an ({n}, 3) array matching the points, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError(f"normals contain {int((~np.isfinite(v).all(axis=1)).sum())} rows with NaN or inf components")
    return v


def check_k(k: int) -> int:
    if int(k) != k or k < 1:
        raise ConfigError(f"the number of neighbours k must be a positive integer, got {k!r}")
    return int(k)


def run_blocks(kernel: Callable[[int, int], None], n: int, workers: int) -> None:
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


class Neighbours:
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
def edge_keys(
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
def sorted_edges(key: np.ndarray, keep: np.ndarray, like: np.ndarray) -> np.ndarray:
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


def pca_core(nb: Neighbours, workers: int) -> np.ndarray:
    """Unit normals (leaf order) with the deterministic sign."""
    out = np.empty((len(nb.points), 3))
    run_blocks(lambda s, e: _pca_kernel(nb.points, nb.index, s, e, out), len(out), workers)
    return out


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
    p = as_points(points)
    k = check_k(k)
    if len(p) == 0:
        return np.zeros((0, 3))
    t0 = time.perf_counter()
    nb = Neighbours(p, k, workers)
    out = nb.scatter(pca_core(nb, workers))
    logger.debug("PCA normals of %d points in %.2f s", len(p), time.perf_counter() - t0)
    return out
