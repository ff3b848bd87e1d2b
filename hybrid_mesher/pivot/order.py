"""The cloud in cell order for the pivot, and the faces back in input numbers (compiled,
in place: no copy of a large cloud)."""

from __future__ import annotations

import numba
import numpy as np

from ..kernels import JIT_KERNEL
from .grid import Grid, build_grid

@numba.njit(**JIT_KERNEL)
def permute_rows(a, b, perm, inverse):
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
def renumber(faces, perm):
    """Vertex numbers of the sorted cloud to the input's, in place."""
    for f in range(faces.shape[0]):
        for c in range(3):
            faces[f, c] = perm[faces[f, c]]


def cell_sorted(points: np.ndarray, normals: np.ndarray, cell: float, in_place: bool):
    """The points sorted by cell of a grid of ``cell``: the neighbours every pivot visits then
    lie close together in memory (several times fewer cache misses on large clouds).

    Returns
    -------
    perm : (n,) int32
        Input index of each sorted point.
    grid : Grid
        The grid over the sorted points (its order is the identity).
    points : (n, 3) float64
    normals : (n, 3) float32
        Sorted: copies, or the given arrays reordered when ``in_place``.
    """
    grid = build_grid(points, cell)
    perm = grid.order
    grid = Grid(grid.origin, grid.cell, grid.dims, grid.keys, grid.starts, np.arange(len(points), dtype=np.int32), grid.rows)
    if in_place:
        permute_rows(points, normals, perm, False)
        return perm, grid, points, normals
    # np.take: several times faster than fancy indexing for rows
    return (
        perm,
        grid,
        np.asarray(np.take(points, perm, axis=0), np.float64),
        np.asarray(np.take(normals, perm, axis=0), np.float32),
    )
