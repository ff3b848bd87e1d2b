"""Shared test helpers: small synthetic clouds with their true normals, PLY file writers, paths.

Import them with ``from helpers import sphere_cloud`` (the fixtures built on them are in
``conftest.py``). Each cloud generator returns ``(points, normals)``: ``(n, 3) float64``
coordinates and unit outward normals.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np
import plyfile

REPO_ROOT = Path(__file__).resolve().parent.parent
#: read-only data shared by the developers' machines; tests that need it skip without it
SHARED_DATA = Path(os.environ.get("HYBRID_MESHER_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
EXAMPLE_CLOUD = REPO_ROOT / "examples" / "data" / "bunny_res3.ply"

_GOLDEN = (1.0 + 5.0**0.5) / 2.0


def _jitter(points: np.ndarray, normals: np.ndarray, jitter: float, seed: int) -> np.ndarray:
    """Move points along their normals by up to ``jitter`` (keeps the true normals valid)."""
    if jitter == 0:
        return points
    rng = np.random.default_rng(seed)
    return points + normals * rng.uniform(-jitter, jitter, size=(len(points), 1))


def sphere_cloud(
    n: int = 500, radius: float = 1.0, center=(0.0, 0.0, 0.0), jitter: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Evenly spread points on a sphere (Fibonacci lattice).

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Outward unit normals.
    """
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * k / _GOLDEN
    normals = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    points = np.asarray(center, dtype=np.float64) + radius * normals
    return _jitter(points, normals, jitter * radius, seed), normals


def torus_cloud(
    n_major: int = 48, n_minor: int = 16, major: float = 1.0, minor: float = 0.3, jitter: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points on a torus around the z axis, on a staggered (u, v) grid.

    Returns
    -------
    points : (n_major * n_minor, 3) float64
    normals : (n_major * n_minor, 3) float64
        Outward unit normals (away from the tube's centre circle).
    """
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    u = 2.0 * np.pi * (i + 0.5 * (j % 2)) / n_major
    v = 2.0 * np.pi * j / n_minor
    u, v = u.ravel(), v.ravel()
    normals = np.column_stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    ring = np.column_stack([major * np.cos(u), major * np.sin(u), np.zeros_like(u)])
    points = ring + minor * normals
    return _jitter(points, normals, jitter * minor, seed), normals


def plane_grid_cloud(
    nx: int = 20, ny: int = 20, spacing: float = 1.0, jitter: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A regular grid in the z = 0 plane; ``jitter`` moves points in-plane by up to that fraction of ``spacing``.

    Returns
    -------
    points : (nx * ny, 3) float64
    normals : (nx * ny, 3) float64
        All ``(0, 0, 1)``.
    """
    x, y = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    points = np.column_stack([x.ravel(), y.ravel(), np.zeros(nx * ny)])
    if jitter:
        rng = np.random.default_rng(seed)
        points[:, :2] += rng.uniform(-jitter * spacing, jitter * spacing, size=(len(points), 2))
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return points, normals


def plane_grid_mesh(coordinates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A square grid at z = 0 with ``coordinates`` (k,) along x and along y, triangulated.

    Returns
    -------
    points : (k * k, 3) float64
        Point ``i * k + j`` at ``(coordinates[i], coordinates[j], 0)``.
    faces : (2 (k - 1)^2, 3) int64
        Two triangles per cell, facing +z.
    """
    k = len(coordinates)
    x, y = np.meshgrid(coordinates, coordinates, indexing="ij")
    points = np.column_stack([x.ravel(), y.ravel(), np.zeros(k * k)])
    i, j = np.meshgrid(np.arange(k - 1), np.arange(k - 1), indexing="ij")
    v = (i * k + j).ravel()
    faces = np.concatenate([np.column_stack([v, v + k, v + k + 1]), np.column_stack([v, v + k + 1, v + 1])])
    return points, faces


def random_sphere_cloud(n: int = 10000, radius: float = 1.0, noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Independent, area-uniform random points on a sphere (a Poisson-like sample, as
    resampled and merged scans are), optionally moved along the normal by Gaussian noise of
    ``noise`` times the mean spacing ``sqrt(area / n)``.

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Outward unit normals of the sphere at the (unmoved) points.
    """
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = radius * normals
    if noise:
        spacing = radius * np.sqrt(4.0 * np.pi / n)
        points = points + normals * rng.normal(0.0, noise * spacing, size=(n, 1))
    return points, normals


def random_torus_cloud(
    n: int = 20000, major: float = 1.0, minor: float = 0.35, bands: int = 0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Independent, area-uniform random points on a torus around the z axis.

    With ``bands`` > 0 the ring is cut into ``2 * bands`` equal sectors, every other one
    sampled at a quarter of the density of the rest (density varying 4x).

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Outward unit normals (away from the tube's centre circle).
    """
    rng = np.random.default_rng(seed)
    us, vs, have = [], [], 0
    while have < n:
        m = 2 * (n - have) + 1000
        u, v = rng.uniform(0.0, 2.0 * np.pi, m), rng.uniform(0.0, 2.0 * np.pi, m)
        weight = (major + minor * np.cos(v)) / (major + minor)  # area element of the torus
        if bands:
            sparse = np.floor(u / (2.0 * np.pi) * 2 * bands) % 2 == 1
            weight = weight * np.where(sparse, 0.25, 1.0)
        keep = rng.uniform(size=m) < weight
        us.append(u[keep])
        vs.append(v[keep])
        have += int(keep.sum())
    u, v = np.concatenate(us)[:n], np.concatenate(vs)[:n]
    normals = np.column_stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    ring = np.column_stack([major * np.cos(u), major * np.sin(u), np.zeros(n)])
    return ring + minor * normals, normals


CLOUDS: dict[str, Callable[..., tuple[np.ndarray, np.ndarray]]] = {
    "sphere": sphere_cloud,
    "torus": torus_cloud,
    "plane": plane_grid_cloud,
    "random-sphere": random_sphere_cloud,
    "random-torus": random_torus_cloud,
}


def vertex_array(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    coord_dtype: str = "f4",
    extra: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """A structured vertex array ``x, y, z[, nx, ny, nz][, extra...]`` for writing PLY files."""
    fields = [(c, coord_dtype) for c in ("x", "y", "z")]
    if normals is not None:
        fields += [(c, "f4") for c in ("nx", "ny", "nz")]
    extra = extra or {}
    fields += [(name, np.asarray(values).dtype.str) for name, values in extra.items()]
    v = np.empty(len(points), dtype=fields)
    for k, c in enumerate(("x", "y", "z")):
        v[c] = points[:, k]
    if normals is not None:
        for k, c in enumerate(("nx", "ny", "nz")):
            v[c] = normals[:, k]
    for name, values in extra.items():
        v[name] = values
    return v


def write_ply_file(
    path: str | os.PathLike,
    vertex: np.ndarray,
    *,
    text: bool = False,
    byte_order: str = "<",
    faces: np.ndarray | None = None,
) -> Path:
    """Write a PLY file with plyfile (the reference writer), optionally with a face element."""
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        f = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        f["vertex_indices"] = faces
        elements.append(plyfile.PlyElement.describe(f, "face"))
    plyfile.PlyData(elements, text=text, byte_order=byte_order).write(str(path))
    return Path(path)
