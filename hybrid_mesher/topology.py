"""Vectorized mesh topology: edges, boundary loops and the invariants the tests assert."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np

from .hashing import table_slot
from .kernels import JIT_KERNEL

__all__ = ["MeshReport", "mesh_report", "directed_edges", "half_edge_twins", "open_half_edges", "vertex_mask",
           "faces_touching", "keep_rows_in_place", "copy_kept_rows", "boundary_edges", "boundary_loops"]

logger = logging.getLogger(__name__)


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """Directed half-edges of triangles.

    Parameters
    ----------
    faces : (m, 3) int
        Triangle vertex indices.

    Returns
    -------
    (3m, 2) int64
        Edge ``k * m + f`` goes from ``faces[f, k]`` to ``faces[f, (k + 1) % 3]``.
    """
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


@numba.njit(**JIT_KERNEL)
def half_edge_twins(keys, reversed_keys):
    """For each half-edge (directed key ``from * n + to``, all >= 0), the one half-edge with
    its reversed key, or -1 when there is none or several, or when its own key repeats
    (an orientation conflict links nothing). A hash table instead of a sort of all keys."""
    m = keys.shape[0]
    size = 16
    while size < 2 * m:
        size *= 2
    table = np.full(size, -1, np.int64)
    first = np.empty(size, np.int64)
    count = np.zeros(size, np.int64)
    for h in range(m):
        s = table_slot(table, keys[h])
        if table[s] == -1:
            table[s] = keys[h]
            first[s] = h
        count[s] += 1
    twin = np.full(m, -1, np.int64)
    for h in range(m):
        if count[table_slot(table, keys[h])] != 1:
            continue
        s = table_slot(table, reversed_keys[h])
        if table[s] == reversed_keys[h] and count[s] == 1:
            twin[h] = first[s]
    return twin


@numba.njit(**JIT_KERNEL)
def open_half_edges(faces, n):
    """(3 m,) bool: whether half-edge ``h = k * m + j`` (edge k of face j) lies in no other
    face. Faces are listed by vertex (a counting sort), and each edge a -> b is looked
    for among the faces at a: a few memory reads per edge, no sort of all edge keys."""
    m = faces.shape[0]
    start = np.zeros(n + 1, np.int64)
    for f in range(m):
        for k in range(3):
            start[faces[f, k] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    at_vertex = np.empty(3 * m, np.int64)
    for f in range(m):
        for k in range(3):
            v = faces[f, k]
            at_vertex[fill[v]] = f
            fill[v] += 1
    open_edge = np.zeros(3 * m, np.bool_)
    for f in range(m):
        for k in range(3):
            a = faces[f, k]
            b = faces[f, (k + 1) % 3]
            shared = False
            for i in range(start[a], start[a + 1]):
                g = at_vertex[i]
                if g != f and (faces[g, 0] == b or faces[g, 1] == b or faces[g, 2] == b):
                    shared = True
                    break
            open_edge[k * m + f] = not shared
    return open_edge


def vertex_mask(n: int, *arrays: np.ndarray) -> np.ndarray:
    """(n,) bool: the vertices appearing in any of the index arrays (faces, edges, lists)."""
    mask = np.zeros(n, bool)
    for a in arrays:
        mask[np.asarray(a).ravel()] = True
    return mask


def faces_touching(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the faces (m, 3) with a vertex in ``mask`` ((n,) bool)."""
    out = np.empty(len(faces), bool)
    # a block at a time: one gather over contiguous indices is faster than three over
    # columns, and the indices' intp copy stays small
    for s in range(0, len(faces), _TOUCH_ROWS):
        corner = np.take(mask, faces[s : s + _TOUCH_ROWS])
        np.logical_or(corner[:, 0], corner[:, 1], out=out[s : s + _TOUCH_ROWS])
        out[s : s + _TOUCH_ROWS] |= corner[:, 2]
    return out


#: rows looked at a time by :func:`faces_touching`
_TOUCH_ROWS = 1 << 16


#: rows moved at a time by :func:`keep_rows_in_place` (its only temporary)
_COMPACT_ROWS = 1 << 16


def keep_rows_in_place(rows: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The rows of ``rows`` where ``keep`` holds, moved to its start in order; returns that
    leading view. Unlike ``rows[keep]`` it holds no second copy of a large mesh: rows go
    forward a block at a time, and a kept row never moves behind one not yet moved.

    Parameters
    ----------
    rows : (m, k) array, overwritten
    keep : (m,) bool
    """
    return rows[: copy_kept_rows(rows, keep, rows)]


def copy_kept_rows(rows: np.ndarray, keep: np.ndarray, out: np.ndarray) -> int:
    """Write the rows of ``rows`` where ``keep`` holds to the start of ``out``, in order, a
    block at a time (``out`` may be ``rows`` itself: a row is written at or before the
    place it is read from); returns how many. No index array or copy of all the rows.

    Parameters
    ----------
    rows : (m, k) array
    keep : (m,) bool
    out : (>= kept, k) array
    """
    done = 0
    for lo in range(0, len(rows), _COMPACT_ROWS):
        block = rows[lo : lo + _COMPACT_ROWS][keep[lo : lo + _COMPACT_ROWS]]
        out[done : done + len(block)] = block
        done += len(block)
    return done


def _edge_keys(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    return edges[:, 0] * np.int64(n_vertices) + edges[:, 1]


def boundary_edges(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Directed boundary half-edges: those whose undirected edge belongs to one face only.

    Parameters
    ----------
    faces : (m, 3) int
    n_vertices : int

    Returns
    -------
    (b, 2) int64
        Half-edges as they appear in their face (so the hole lies on their right).
    """
    d = directed_edges(faces)
    if len(d) == 0:
        return d
    key = _edge_keys(np.sort(d, axis=1), n_vertices)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return d[counts[inverse] == 1]


def boundary_loops(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Label boundary half-edges by connected boundary component.

    Parameters
    ----------
    faces : (m, 3) int
    n_vertices : int

    Returns
    -------
    edges : (b, 2) int64
        Boundary half-edges.
    labels : (b,) int64
        Component label of each edge, ``0 .. n_loops - 1``.
    """
    be = boundary_edges(faces, n_vertices)
    if len(be) == 0:
        return be, np.zeros(0, dtype=np.int64)
    verts, local = np.unique(be, return_inverse=True)
    local = local.reshape(-1, 2)
    # imported here: scipy.sparse costs a fifth of a second of start-up that meshing never needs
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(len(verts), len(verts)))
    _, vertex_label = connected_components(graph, directed=False)
    return be, vertex_label[local[:, 0]].astype(np.int64)


@dataclass(frozen=True)
class MeshReport:
    """Topological invariants of a triangle mesh (the same definitions as an independent checker).

    Attributes
    ----------
    faces_bad_index : faces with an index outside ``[0, n_vertices)``
    faces_degenerate : faces that repeat a vertex
    faces_duplicate : faces that repeat another face's vertex set
    edges_boundary : undirected edges in exactly one face
    edges_nonmanifold : undirected edges in more than two faces
    edges_orientation_conflict : directed edges used by more than one face
    boundary_loops : connected components of the boundary-edge graph
    vertices_used : vertices referenced by at least one face
    """

    faces: int
    faces_bad_index: int
    faces_degenerate: int
    faces_duplicate: int
    edges_boundary: int
    edges_nonmanifold: int
    edges_orientation_conflict: int
    boundary_loops: int
    vertices_used: int

    @property
    def is_clean(self) -> bool:
        """True for an edge-manifold, consistently oriented mesh without bad, degenerate or repeated faces."""
        return not (
            self.faces_bad_index
            or self.faces_degenerate
            or self.faces_duplicate
            or self.edges_nonmanifold
            or self.edges_orientation_conflict
        )


def mesh_report(faces: np.ndarray, n_vertices: int) -> MeshReport:
    """Count the topological defects of a triangle mesh.

    Parameters
    ----------
    faces : (m, 3) int
    n_vertices : int

    Returns
    -------
    MeshReport
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    bad = ((f < 0) | (f >= n_vertices)).any(axis=1)
    f = f[~bad]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    fs = np.sort(f, axis=1)
    # rows compared whole: a packed integer key would overflow beyond ~2 million vertices
    order = np.lexsort(fs.T[::-1])
    sorted_rows = fs[order]
    duplicates = int((sorted_rows[1:] == sorted_rows[:-1]).all(axis=1).sum()) if len(fs) > 1 else 0
    d = directed_edges(f)
    if len(d):
        _, counts = np.unique(_edge_keys(np.sort(d, axis=1), n_vertices), return_counts=True)
        _, directed_counts = np.unique(_edge_keys(d, n_vertices), return_counts=True)
        _, labels = boundary_loops(f, n_vertices)
        n_loops = int(labels.max()) + 1 if len(labels) else 0
    else:
        counts = directed_counts = np.zeros(0, dtype=np.int64)
        n_loops = 0
    return MeshReport(
        faces=int(len(f) + bad.sum()),
        faces_bad_index=int(bad.sum()),
        faces_degenerate=int(degenerate.sum()),
        faces_duplicate=int(duplicates),
        edges_boundary=int((counts == 1).sum()),
        edges_nonmanifold=int((counts > 2).sum()),
        edges_orientation_conflict=int((directed_counts > 1).sum()),
        boundary_loops=n_loops,
        vertices_used=int(len(np.unique(f))),
    )
