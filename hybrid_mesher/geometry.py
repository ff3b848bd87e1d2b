"""Small compiled geometry shared by the kernels (pivoting, point insertion, boundary walks, scan sets)."""

from __future__ import annotations

import numba

from .kernels import JIT_HELPER, JIT_TYPED_HELPER

__all__ = ["cross", "in_plane", "point_offset", "triangle_edges"]


@numba.njit(**JIT_HELPER)
def cross(ax, ay, az, bx, by, bz):
    """The cross product ``a x b`` of two vectors given by their components."""
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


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
    nx, ny, nz = cross(ax, ay, az, bx, by, bz)
    return ax, ay, az, bx, by, bz, nx, ny, nz


@numba.njit(**JIT_HELPER)
def in_plane(x, y, z, nx, ny, nz):
    """The part of the vector ``(x, y, z)`` in the plane through 0 with unit normal ``n``:
    ``v - (v . n) n``."""
    h = x * nx + y * ny + z * nz
    return x - h * nx, y - h * ny, z - h * nz


@numba.njit(**JIT_HELPER)
def point_offset(P, q, x, y, z):
    """The vector from ``(x, y, z)`` to the point ``P[q]`` and its squared length.

    Returns
    -------
    dx, dy, dz, d2 : float
    """
    dx = P[q, 0] - x
    dy = P[q, 1] - y
    dz = P[q, 2] - z
    return dx, dy, dz, dx * dx + dy * dy + dz * dz
