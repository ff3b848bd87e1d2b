"""Orientation signs: the minimum spanning tree over the neighbour graph (Kruskal, with
a sign-carrying union-find), the ``outward`` and ``up`` rules on its pieces, a viewpoint,
and continuing an orientation already decided for some rows."""

from __future__ import annotations

import logging
import time

import numpy as np
from numba import njit

from ..errors import ConfigError
from ..kernels import JIT_HELPER, JIT_KERNEL
from .neighbours import Neighbours, as_normals, as_points, check_k, edge_keys, run_blocks, sorted_edges

logger = logging.getLogger(__name__)

#: MST edge weights are quantised to this many levels so that a linear-time counting
#: sort orders them; the key is sqrt(weight), ~ angle / 2 for nearly parallel side-by-side
#: pairs, which keeps resolution where the tree is decided (one level ~ 0.002 degrees)
_WEIGHT_LEVELS = np.iinfo(np.uint16).max


#: under the ``up`` rule, normals with ``|n_z|`` at least this (45 degrees or less from
#: vertical) are turned up outright; the steeper ones are reached by propagation. Two
#: normals so turned are never more than 90 degrees apart, so the prescribed signs never
#: contradict the agreement of neighbours that the propagation keeps (with a lower limit,
#: rough ground and vegetation lose faces: on the Lone Star scan 0.3 gave 24 % more
#: boundary edges)
UP_NZ = 0.5 ** 0.5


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
def kruskal_signs(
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


def _unit_rows(normals: np.ndarray) -> np.ndarray:
    """The rows of ``normals`` (n, 3) at unit length (zero rows stay zero)."""
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    return normals / np.where(length > 0, length, 1.0)[:, None]


def _spanning_signs(nb: Neighbours, unit: np.ndarray, workers: int, fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pieces and signs of the minimum spanning forest of the neighbour graph weighted
    by the unit normals ``unit`` (leaf order), with the signs ``fixed`` prescribes ((n,)
    int8, 0: free): (label (n,), sign (n,)), as :func:`kruskal_signs`."""
    n, kk = nb.index.shape
    key = np.empty((n, kk), dtype=np.uint16)
    agree = np.empty((n, kk), dtype=np.int8)
    keep = np.empty((n, kk), dtype=np.bool_)
    run_blocks(
        lambda s, e: edge_keys(nb.points, unit, nb.index, _WEIGHT_LEVELS, s, e, key, agree, keep), n, workers
    )
    # a stable counting sort: linear time, ties in row order, so the spanning tree
    # (and every result) is reproducible
    like = np.empty(0, np.int32 if n * kk < 2**31 else np.int64)
    order = sorted_edges(key, keep, like)
    del key, keep
    return kruskal_signs(order, nb.index, agree, fixed)


def orient_core(
    nb: Neighbours, normals: np.ndarray, workers: int, fixed: np.ndarray | None = None, rule: str = "outward"
) -> tuple[np.ndarray, np.ndarray]:
    """Signs (+1/-1) making ``normals`` (leaf order) consistent and facing as ``rule``
    says, and the piece (connected part of the neighbour graph) of each point, both in
    leaf order.

    ``fixed`` ((n,) int8, leaf order, optional) prescribes the sign of some normals (0
    elsewhere): the piece they join keeps those signs. Under ``rule="outward"`` the other
    pieces face outwards (their top faces up); under ``"up"`` every normal with
    ``|n_z| >= UP_NZ`` is prescribed up (``fixed`` is not used) and every piece faces up
    on balance."""
    unit = _unit_rows(normals)
    if rule == "up":
        fixed = _up_signs(unit)
    n, kk = nb.index.shape
    if fixed is None:
        fixed = np.zeros(n, np.int8)
    label, sign = _spanning_signs(nb, unit, workers, fixed)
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


def _continue_core(nb: Neighbours, normals: np.ndarray, kept: np.ndarray, workers: int) -> np.ndarray:
    """Signs (+1/-1, leaf order) spreading the orientation of the ``kept`` normals over
    the pieces they lie in; a piece with none keeps its orientation."""
    n = len(nb.index)
    label, sign = _spanning_signs(nb, _unit_rows(normals), workers, kept.astype(np.int8))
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
    points, normals, k, workers
        As in :func:`orient_normals_mst` (here ``normals`` are already oriented).
    kept : (n,) bool
        Rows whose sign is decided.
    rule : {"outward", "up"}
        The rule the normals were oriented by.

    Returns and raises as :func:`orient_normals_mst`.
    """
    p, v, k = _checked(points, normals, k)
    kept = np.asarray(kept, bool)
    if rule == "up":
        length = np.sqrt(np.einsum("ij,ij->i", v, v))
        kept = kept | (np.abs(v[:, 2]) >= UP_NZ * length) & (length > 0)
    if len(p) == 0 or not kept.any():
        return v.copy()
    t0 = time.perf_counter()
    nb = Neighbours(p, k, workers)
    sign = nb.scatter(_continue_core(nb, v[nb.perm], kept[nb.perm], workers))
    logger.debug("orientation of %d normals continued from %d in %.2f s", len(p), int(kept.sum()),
                 time.perf_counter() - t0)
    return v * sign[:, None]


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
    p, v, k = _checked(points, normals, k)
    if len(p) == 0:
        return v.copy()
    fixed = None if reference is None else prescribed_signs(v, np.asarray(reference[0], np.int64), reference[1])
    nb = Neighbours(p, k, workers)
    return _orient_with(nb, v, workers, None if fixed is None else fixed[nb.perm])


def _checked(points, normals, k) -> tuple[np.ndarray, np.ndarray, int]:
    """The arguments of the orientation functions, checked: points (n, 3), normals (n, 3)
    float64 and the neighbour count."""
    p = as_points(points)
    return p, as_normals(normals, len(p)), check_k(k)


def prescribed_signs(normals: np.ndarray, rows: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n,) int8: the sign turning each of ``normals[rows]`` towards its reference, else 0.

    A reference at right angles to the normal (or zero) gives no side and leaves it free."""
    side = np.einsum("ij,ij->i", normals[rows], np.asarray(reference, np.float64))
    fixed = np.zeros(len(normals), np.int8)
    fixed[rows] = np.sign(side).astype(np.int8)
    return fixed


def _orient_with(
    nb: Neighbours, normals: np.ndarray, workers: int, fixed: np.ndarray | None = None, rule: str = "outward"
) -> np.ndarray:
    t0 = time.perf_counter()
    sign = nb.scatter(orient_core(nb, normals[nb.perm], workers, fixed, rule)[0])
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

    Parameters, returns and raises as :func:`orient_normals_mst` (without ``reference``).
    """
    p, v, k = _checked(points, normals, k)
    if len(p) == 0:
        return v.copy()
    nb = Neighbours(p, k, workers)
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
        As :func:`orient_normals_mst`.
    ConfigError
        ``viewpoint`` is not three finite numbers.
    """
    p = as_points(points)
    v = as_normals(normals, len(p))
    eye = as_viewpoint(viewpoint)
    facing = np.einsum("ij,ij->i", eye - p, v)
    return np.where((facing < 0)[:, None], -v, v)


def as_viewpoint(viewpoint: np.ndarray) -> np.ndarray:
    eye = np.asarray(viewpoint, dtype=np.float64)
    if eye.shape != (3,) or not np.isfinite(eye).all():
        raise ConfigError(f"viewpoint must be three finite numbers X,Y,Z, got {viewpoint!r}")
    return eye
