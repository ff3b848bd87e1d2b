"""Fragments: pieces of a few faces that a ball left beside the surface.

A ball resting on three points of a random sample can close a small pouch or a lone
triangle that its front never joins to the rest: the surface then passes over those
points with larger faces. Such pieces are taken out before hole filling (a lone triangle
turned over by noise inside a hole would keep the hole's patch out) and their points
handed to point insertion, which puts them into the surface when they lie on it; the faces
of a piece whose points stay unused are kept.
"""

from __future__ import annotations

import logging

import numba
import numpy as np

from .kernels import JIT_KERNEL

__all__ = ["FRAGMENT_MAX_FACES", "fragment_faces", "warm_up"]

logger = logging.getLogger(__name__)

#: connected pieces of at most this many faces count as fragments ...
FRAGMENT_MAX_FACES = 8
#: ... when the mesh holds at least this many times as many faces as the piece
FRAGMENT_MESH_RATIO = 100


@numba.njit(**JIT_KERNEL)
def _small_piece_faces(faces, n, max_faces):
    """(m,) bool: the faces of pieces of at most ``max_faces`` faces, by a union-find over
    the vertices joined by the faces' edges. (scipy's ``connected_components`` over the
    same graph takes five times as long on a 2 M-face mesh, most of it building the sparse
    matrix; int32 parents and counts halve the memory the pass reads and holds.)"""
    parent = np.empty(n, np.int32)
    for v in range(n):
        parent[v] = v
    m = faces.shape[0]
    for f in range(m):
        for k in range(1, 3):
            a, b = faces[f, 0], faces[f, k]
            while parent[a] != a:  # path halving
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
    for v in range(n):  # every vertex straight to its root (roots have the smallest number)
        parent[v] = parent[parent[v]]
    size = np.zeros(n, np.int32)
    for f in range(m):
        size[parent[faces[f, 0]]] += 1
    small = np.empty(m, np.bool_)
    for f in range(m):
        small[f] = size[parent[faces[f, 0]]] <= max_faces
    return small


def fragment_faces(faces: np.ndarray, n_vertices: int, max_faces: int = FRAGMENT_MAX_FACES) -> np.ndarray:
    """Which faces belong to a small piece of the mesh, connected to nothing else.

    Parameters
    ----------
    faces : (m, 3) int
        Triangles; pieces are joined through shared vertices.
    n_vertices : int
        Number of vertices the faces index.
    max_faces : int
        Pieces of at most this many faces are fragments, when the mesh holds at least
        ``FRAGMENT_MESH_RATIO`` times as many faces (a small mesh has none).

    Returns
    -------
    (m,) bool
    """
    m = len(faces)
    if m < FRAGMENT_MESH_RATIO * max(max_faces, 1):
        return np.zeros(m, bool)
    faces = np.asarray(faces)
    if faces.dtype not in (np.int32, np.int64):
        faces = faces.astype(np.int64)
    # (int32 faces, as a mesher makes them, are not copied)
    return _small_piece_faces(np.ascontiguousarray(faces), np.int64(n_vertices), np.int64(max_faces))


def warm_up() -> None:
    """Load the compiled kernel (for the int32 faces of a reconstruction) ahead of use."""
    _small_piece_faces(np.array([[0, 1, 2]], np.int32), np.int64(3), np.int64(FRAGMENT_MAX_FACES))
