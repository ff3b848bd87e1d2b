"""Ball pivoting as a whole: the passes with growing balls, the first one region by
region on large clouds, and the faces in input numbers."""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import Settings
from .fronts import Front, edge_capacity, face_capacity, front_pass, load_front_faces, merge_fronts, region_edge_capacity
from ..stats import PassStats
from .grid import MAX_BLOCK_POINTS, Grid, build_grid
from .order import cell_sorted, permute_rows, renumber
from .split import join_fronts, split_front

logger = logging.getLogger(__name__)

#: statistics of one pivoting pass (the record the run's report lists)
PivotPass = PassStats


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


# --------------------------------------------------------------------------- driver

#: points per region of the parallel first pass (the region count depends on the cloud only,
#: never on the number of threads, so that the output does not either)
REGION_POINTS: int = Settings.region_points
#: most regions of the parallel first pass
MAX_REGIONS = 16


def _region_ranges(points: np.ndarray, grid: Grid, n_regions: int) -> list[tuple[int, int]]:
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


def _pivot_region(P, N, grid: Grid, front: Front, owner: np.ndarray, region: int, radius: float, rotate_ball: bool,
                  max_neighbors: int) -> int:
    """First pass on one region's points, against the whole cloud; returns its seeds."""
    return front_pass(P, N, radius, grid, front, rotate_ball, max_neighbors, owner, region)[1]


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
        ``points`` (float64) and ``normals`` (float32) are C-contiguous arrays the caller
        lets this function reorder during the call (instead of making sorted copies); their
        order is restored before it returns or raises. Without it, the sorted copy of the
        normals is float32 (the kernels' one type for them).

    Returns
    -------
    PivotResult
    """
    n = len(points)
    if in_place:
        for a, dtype in ((points, np.float64), (normals, np.float32)):
            if a.dtype != dtype or not a.flags.c_contiguous or not a.flags.writeable:
                raise ValueError("in_place needs writeable C-contiguous float64 points and float32 normals")
    else:
        points = np.asarray(points)
        normals = np.asarray(normals)
    if n == 0:
        return PivotResult(np.zeros((0, 3), np.int32), [PivotPass(float(d), 0, 0) for d in diameters], 0)
    d0 = float(diameters[0])
    perm, first, P, N = cell_sorted(points, normals, d0, in_place)
    held = [first]  # handed over: the grid is freed after the first pass
    del first
    try:
        return _pivot_sorted(P, N, perm, held, diameters, initial_faces, rotate_ball, max_neighbors, on_pass, region_points, workers)
    finally:
        if in_place:
            permute_rows(points, normals, perm, True)


def _pivot_sorted(P, N, perm, held, diameters, initial_faces, rotate_ball, max_neighbors, on_pass, region_points, workers):
    """:func:`ball_pivot` on the cell-sorted cloud; faces are returned in input numbers.
    ``held``: a list holding the first ball's grid, emptied here."""
    first = held.pop()
    n = len(P)
    vhead = np.full(n, -1, np.int32)
    seed_blocked = np.zeros(n, np.int8)
    n_regions = 1
    if region_points > 0 and (initial_faces is None or len(initial_faces) == 0):
        n_regions = min(MAX_REGIONS, n // region_points)
    # one output buffer, a part for each front: the faces are compacted and renumbered in
    # it at the end (no second copy of them)
    if n_regions > 1:
        radius = 0.5 * float(diameters[0])
        buffer, parts, front, added, seeds = _pivot_regions(
            P, N, first, vhead, seed_blocked, n_regions, radius, rotate_ball, max_neighbors, workers
        )
    else:
        buffer, parts, front, added, seeds = _whole_front(n, perm, vhead, seed_blocked, initial_faces)
    first_grid = [first]  # (freed by the first pass: not held beside the next ball's grid)
    del first
    split = (n_regions, workers, parts) if n_regions > 1 else None
    passes, front = _passes(P, N, first_grid, front, vhead, diameters, split, (added, seeds), rotate_ball, max_neighbors, on_pass)
    boundary = front.boundary_edges()
    boundary_vertices = perm[front.boundary_vertices()]
    parts.append(front.faces[: front.n_faces])
    del front, vhead, seed_blocked  # only the faces are needed from here on
    faces = _compact(buffer, parts)
    del parts
    renumber(faces, perm)
    return PivotResult(faces, passes, boundary, boundary_vertices)


def _pivot_regions(P, N, grid: Grid, vhead, seed_blocked, n_regions: int, radius: float, rotate_ball, max_neighbors, workers):
    """The first pass region by region, up to ``workers`` at once, then the regions' fronts
    merged: (output buffer, the regions' faces in it, merged front, faces added, seeds)."""
    t0 = time.perf_counter()
    n = len(P)
    ranges = _region_ranges(P, grid, n_regions)
    caps = [face_capacity(hi - lo) for lo, hi in ranges]
    buffer = np.empty((sum(caps) + max(1024, n // 8), 3), np.int32)
    offsets = np.concatenate([[0], np.cumsum(caps)])
    owner = np.full(n, -1, np.int8)
    for r, (lo, hi) in enumerate(ranges):
        owner[lo:hi] = r
    # made here, not in the threads: what the C allocator gives a thread stays with it
    # when freed, and the merged front (made here) can then reuse the regions' memory
    fronts = [Front(vhead, seed_blocked, buffer[o : o + c], region_edge_capacity(hi - lo)) for (lo, hi), o, c in zip(ranges, offsets, caps)]
    with ThreadPoolExecutor(max(1, min(int(workers), len(ranges)))) as pool:
        runs = [
            pool.submit(_pivot_region, P, N, grid, front, owner, r, radius, rotate_ball, max_neighbors)
            for r, front in enumerate(fronts)
        ]
        seeds = sum(run.result() for run in runs)
    del runs
    # the first pass over all points looks again at the regions' seedless points
    seed_blocked[seed_blocked == 2] = 0
    added = sum(f.n_faces for f in fronts)
    parts = [f.faces[: f.n_faces] for f in fronts]
    front = merge_fronts(fronts, ranges, vhead, buffer[offsets[-1] :])
    del fronts
    logger.debug(
        "first pass in %d regions: %d triangles, %d live edges (%.2f s)",
        len(ranges),
        added,
        int(front.counters[1]),
        time.perf_counter() - t0,
    )
    return buffer, parts, front, added, seeds


def _whole_front(n: int, perm, vhead, seed_blocked, initial_faces):
    """One front over the whole cloud, holding the given faces: as :func:`_pivot_regions`."""
    buffer = np.empty((face_capacity(n), 3), np.int32)
    front = Front(vhead, seed_blocked, buffer, edge_capacity(n))
    if initial_faces is not None and len(initial_faces):
        rank_of = np.empty(n, np.int32)
        rank_of[perm] = np.arange(n, dtype=np.int32)
        load_front_faces(front, np.ascontiguousarray(rank_of[np.asarray(initial_faces, np.int64)]))
        del rank_of
    return buffer, [], front, 0, 0


def _passes(P, N, first_grid: list, front: Front, vhead, diameters, split, region_counts, rotate_ball, max_neighbors, on_pass):
    """The passes over all points, one per diameter: (passes, the last front).

    After a first pass in regions (``split``: regions, workers, the faces parts of the
    fronts so far, extended here), the first pass over all points pivots only the edges
    the regions left (its faces and seeds count ``region_counts`` too), and the later
    passes are pivoted region by region as well (:func:`_split_pass`). ``first_grid``
    holds the first ball's grid, emptied by the first pass."""
    after_regions = split is not None
    no_owner = np.zeros(0, np.int8)
    passes: list[PivotPass] = []
    # points of given faces were reached before the first pass; the regions' ones by it
    reached_before = 0 if after_regions else int(np.count_nonzero(vhead != -1))
    for i, d in enumerate(diameters):
        radius = 0.5 * float(d)
        if not (front.enf[: front.counters[1]] == 1).any() and (vhead != -1).all():
            # no front edge and no unused point: the pass would find nothing
            added = seeds = 0
        else:
            t0 = time.perf_counter()
            grid = first_grid[0] if i == 0 else build_grid(P, 2.0 * radius)
            # the larger balls of later passes only go where the spacing calls for them
            if i and after_regions:
                held = [front]  # (freed once split: not held beside the regions' fronts)
                del front
                front, added, seeds = _split_pass(P, N, radius, grid, held, split, rotate_ball, max_neighbors)
            else:
                added, seeds = front_pass(
                    P, N, radius, grid, front, rotate_ball, max_neighbors, no_owner, -1, MAX_BLOCK_POINTS if i else -1,
                    only_deferred=(i == 0 and after_regions),
                )
            del grid
            logger.debug("pass over all points, diameter %.6g: %.2f s", d, time.perf_counter() - t0)
        if i == 0:
            first_grid.clear()  # the first ball's grid is not held beside the next one
            added, seeds = added + region_counts[0], seeds + region_counts[1]
        reached = int(np.count_nonzero(vhead != -1))
        passes.append(PivotPass(float(d), int(added), int(seeds), reached - reached_before))
        reached_before = reached
        logger.info("pass diameter %.6g: %d triangles (%d seeds)", d, added, seeds)
        if on_pass is not None:
            on_pass(len(passes), len(diameters))
    return passes, front


def _split_pass(P, N, radius: float, grid: Grid, held: list, split, rotate_ball, max_neighbors):
    """A later pass region by region, up to ``workers`` threads at once, then over all
    points for the edges the regions left: (joined front, triangles added, seeds).
    ``held``: a list holding the front, emptied here.

    The regions are ranges of the sorted points with about equal numbers of front edges
    (the work of a later pass is mostly at them); they depend on the front only."""
    t0 = time.perf_counter()
    n_regions, workers, parts = split
    front = held.pop()
    ne = int(front.counters[1])
    starts = np.sort(front.ev[:ne, 0][front.enf[:ne] == 1])
    if len(starts) >= n_regions:
        cuts = starts[len(starts) * np.arange(1, n_regions) // n_regions]
    else:
        cuts = len(P) * np.arange(1, n_regions) // n_regions
    parts.append(front.faces[: front.n_faces])
    fronts, aside, owner = split_front(front, cuts, n_regions)
    del front
    with ThreadPoolExecutor(max(1, min(int(workers), n_regions))) as pool:
        runs = [
            pool.submit(_timed_pass, P, N, radius, grid, f, rotate_ball, max_neighbors, owner, r)
            for r, f in enumerate(fronts)
        ]
        counts = np.array([run.result() for run in runs]).reshape(-1, 3)
    del runs
    parts.extend(f.faces[: f.n_faces] for f in fronts)
    total = sum(int(f.counters[1]) for f in fronts) + len(aside["ev"])
    front = join_fronts(fronts, aside, np.empty((total // 16 + 1024, 3), np.int32))
    del fronts, aside
    t1 = time.perf_counter()
    ne = int(front.counters[1])
    left = int(np.count_nonzero((front.deferred[:ne] != 0) & (front.enf[:ne] == 1)))
    added, seeds = front_pass(P, N, radius, grid, front, rotate_ball, max_neighbors, owner, -1, MAX_BLOCK_POINTS, only_deferred=True)
    front.seed_blocked[front.seed_blocked == 2] = 0  # (the next ball looks again)
    logger.debug(
        "  in %d regions: %d triangles (%.2f s; CPU s by region: %s); %d edges left to all points: %d triangles (%.2f s)",
        n_regions, int(counts[:, 0].sum()), t1 - t0, " ".join(f"{c:.2f}" for c in counts[:, 2]), left, added,
        time.perf_counter() - t1,
    )
    return front, int(counts[:, 0].sum()) + added, int(counts[:, 1].sum()) + seeds


def _timed_pass(P, N, radius, grid, front, rotate_ball, max_neighbors, owner, region):
    """A later pass on one region's front: (triangles added, seeds, CPU seconds)."""
    t0 = time.thread_time()
    added, seeds = front_pass(P, N, radius, grid, front, rotate_ball, max_neighbors, owner, region, MAX_BLOCK_POINTS)
    return added, seeds, time.thread_time() - t0


def _compact(buffer: np.ndarray, parts: list[np.ndarray]) -> np.ndarray:
    """The fronts' faces ``parts`` moved to the start of ``buffer``, in order: that view.

    A part still in the buffer only moves back (the parts before it fit their room), and
    a front that grew has its own array; where such an array comes before a part still in
    the buffer, writing it could overwrite that part, and the parts go to a new array."""
    lo, hi = buffer.ctypes.data, buffer.ctypes.data + buffer.nbytes
    inside = [len(p) > 0 and lo <= p.ctypes.data < hi for p in parts]
    last_inside = max((i for i, b in enumerate(inside) if b), default=-1)
    grown_before = any(len(p) and not b for p, b in zip(parts[:last_inside], inside[:last_inside]))
    if grown_before or sum(len(p) for p in parts) > len(buffer):
        return np.concatenate(parts) if parts else buffer[:0]
    o = 0
    for part in parts:
        if len(part) and part.ctypes.data != buffer[o:].ctypes.data:
            # (numpy buffers an overlapping move; a front that grew has its own array)
            buffer[o : o + len(part)] = part
        o += len(part)
    return buffer[:o]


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
    # in two regions and with a second ball: the fronts of large clouds split and joined too
    ball_pivot(points, normals, [0.5, 0.75], region_points=10)
    if initial_faces:
        ball_pivot(points, normals, [0.5], initial_faces=np.array([[0, 1, 5]]))
