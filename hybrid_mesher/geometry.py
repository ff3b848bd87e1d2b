"""Small compiled geometry shared by the pivoting and the scan-set kernels."""

from __future__ import annotations

import numba

from .kernels import JIT_TYPED_HELPER

__all__ = ["triangle_edges"]


@numba.njit("(float64[:, ::1], int64, int64, int64)", **JIT_TYPED_HELPER)
def triangle_edges(P, i, j, k):
    """Edge vectors of triangle (i, j, k) of the points ``P`` ((n, 3) float64) from corner i,
    and their cross product: ``a = P[j] - P[i]``, ``b = P[k] - P[i]``, ``n = a x b``
    (twice the area, along the counter-clockwise normal).

    Returns
    -------
    ax, ay, az, bx, by, bz, nx, ny, nz : float
    """
    ax = P[j, 0] - P[i, 0]
    ay = P[j, 1] - P[i, 1]
    az = P[j, 2] - P[i, 2]
    bx = P[k, 0] - P[i, 0]
    by = P[k, 1] - P[i, 1]
    bz = P[k, 2] - P[i, 2]
    return ax, ay, az, bx, by, bz, ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
