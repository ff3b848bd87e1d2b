"""Vectorized mesh topology: edges, twins, boundary loops and the invariants the tests assert.

The one home of the mesh's combinatorics: directed half-edges and their keys
(``from * n + to``), twins, the faces around a set of vertices, the oriented-manifold
check, and the boundary, both as connected components (:func:`boundary_loops`) and as
simple cycles walked around each hole (:func:`boundary_walk`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numba
import numpy as np

from .geometry import cross, in_plane
from .kernels import JIT_HELPER, JIT_KERNEL

__all__ = ["MeshReport", "mesh_report", "directed_edges", "half_edge_twins", "open_half_edges", "vertex_mask",
           "faces_touching", "keep_rows_in_place", "copy_kept_rows", "boundary_edges", "boundary_loops",
           "directed_keys", "undirected_keys", "face_adjacency", "leading_room", "append_rows", "is_oriented_manifold", "faces_within_a_ring", "rows_within_rings",
           "replacement_keeps_manifold", "Boundary", "boundary_walk", "open_boundary_edges"]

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


def half_edge_twins(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """For edge ``k`` of each face ``f`` (``faces[f, k] -> faces[f, (k + 1) % 3]``), the one
    half-edge running the other way.

    Parameters
    ----------
    faces : (m, 3) int
        Triangles over ``n_vertices`` vertices.

    Returns
    -------
    (m, 3) int32 (int64 from 2**31 half-edges or vertices)
        ``3 g + kk`` for edge ``kk`` of face ``g``, or -1 when there is none or several,
        or when the edge itself repeats (an orientation conflict links nothing).
    """
    return edge_links(faces, n_vertices, twins=True, open_edges=False)[0]


def open_half_edges(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(3 m,) bool: whether half-edge ``h = k * m + j`` (edge k of face j of ``faces``,
    (m, 3) int) lies in no other face."""
    return edge_links(faces, n_vertices, twins=False, open_edges=True)[1]


def edge_links(faces: np.ndarray, n_vertices: int, *, twins: bool, open_edges: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`half_edge_twins` ((m, 3), or (0, 3) without ``twins``) and
    :func:`open_half_edges` ((3 m,), or (0,) without ``open_edges``) in one pass."""
    f = np.asarray(faces)
    m = len(f)
    small = 3 * m < 2**31 and n_vertices < 2**31
    f = np.ascontiguousarray(f, np.int32 if small else np.int64)  # (one compiled version)
    twin = np.full((m if twins else 0, 3), -1, np.int32 if small else np.int64)
    is_open = np.zeros(3 * m if open_edges else 0, np.bool_)
    if m:
        _edge_links(f, np.int64(max(n_vertices, 1)), twin, is_open)
    return twin, is_open


@numba.njit(**JIT_HELPER)
def _faces_by_vertex(faces, n):
    """The faces at each vertex, by a counting sort: those at ``v`` are
    ``at_vertex[start[v] : start[v + 1]]``, in face order, once per corner at ``v``."""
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
    return start, at_vertex


@numba.njit(**JIT_KERNEL)
def _edge_links(faces, n, twin, is_open):
    """Writes :func:`edge_links` into ``twin`` ((m, 3), -1 filled) and ``is_open`` ((3 m,)
    False filled), each when it has rows.

    The faces are listed by vertex (a counting sort) and each edge a -> b is looked for
    among the faces at a: a few reads of nearby rows per edge, where a hash table of all
    edge keys misses the cache at every look-up."""
    m = faces.shape[0]
    want_twins = twin.shape[0] > 0
    want_open = is_open.shape[0] > 0
    start, at_vertex = _faces_by_vertex(faces, n)
    for f in range(m):
        for k in range(3):
            a = faces[f, k]
            b = faces[f, (k + 1) % 3]
            shared = False
            same = 0
            back = 0
            code = -1
            last = -1
            for i in range(start[a], start[a + 1]):
                g = at_vertex[i]
                if g == last:  # (a face with a twice is listed twice in a row)
                    continue
                last = g
                if g != f and (faces[g, 0] == b or faces[g, 1] == b or faces[g, 2] == b):
                    shared = True
                    if not want_twins:
                        break
                if want_twins:
                    for kk in range(3):
                        u = faces[g, kk]
                        w = faces[g, (kk + 1) % 3]
                        if u == a and w == b:
                            same += 1
                        elif u == b and w == a:
                            back += 1
                            code = 3 * g + kk
            if want_open:
                is_open[k * m + f] = not shared
            if want_twins:
                if a == b:  # (a degenerate edge is its own reverse)
                    back = same
                    code = 3 * f + k
                if same == 1 and back == 1:
                    twin[f, k] = code


def face_adjacency(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(m, 3) int32: the face across each edge ``faces[f, k] -> faces[f, (k + 1) % 3]`` of
    ``faces`` (m, 3) over ``n_vertices``, -1 for none.

    Only edges shared by exactly two faces with opposite directions are linked; edges
    of a non-manifold or inconsistently oriented spot count as boundary (as for
    :func:`half_edge_twins`).
    """
    out = half_edge_twins(faces, n_vertices)
    np.floor_divide(out, 3, out=out)  # (-1 stays -1)
    return out.astype(np.int32, copy=False)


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


def leading_room(rows: np.ndarray) -> np.ndarray | None:
    """The array that ``rows`` (m, k) is the leading part of (its base, same dtype and row
    layout), whose rows after the first m are room to write more in place; None if none.
    (A mesher's faces are often the start of the buffer it filled.)"""
    base = rows.base
    if (
        not isinstance(base, np.ndarray) or base.ndim != rows.ndim or base.dtype != rows.dtype
        or base.shape[1:] != rows.shape[1:] or not base.flags.c_contiguous or not rows.flags.c_contiguous
        or base.ctypes.data != rows.ctypes.data or not base.flags.writeable
    ):
        return None
    return base


def append_rows(rows: np.ndarray, more: np.ndarray, in_place: bool = False) -> np.ndarray:
    """``rows`` followed by ``more``: with ``in_place``, written after ``rows`` in the array
    it leads when that has room (:func:`leading_room`: no second copy of a large mesh; the
    caller gives that room up), else a new array."""
    room = leading_room(rows) if in_place else None
    n, k = len(rows), len(more)
    if room is None or len(room) < n + k:
        return np.concatenate([rows, np.asarray(more).astype(rows.dtype, copy=False)])
    room[n : n + k] = more
    return room[: n + k]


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
    return directed_keys(edges[:, 0], edges[:, 1], np.int64(n_vertices))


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
    """Label boundary half-edges by connected boundary component; ``faces`` and
    ``n_vertices`` as in :func:`boundary_edges`.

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
    """Count the topological defects of the triangle mesh ``faces`` ((m, 3) int) over
    ``n_vertices`` vertices, as a :class:`MeshReport`."""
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


# --------------------------------------------------------------------------------------------
# boundary cycles: the walk around each hole
# --------------------------------------------------------------------------------------------


#: a fan walk around a vertex gives up after this many faces (only reached on broken topology)
_FAN_MAX_STEPS = 1024


@dataclass(frozen=True)
class Boundary:
    """Half-edge view of a mesh's boundary: its half-edges and the cycles they form."""

    n_vertices: int
    edge_keys: np.ndarray  # (e,) int64 sorted undirected edge keys lo * n + hi
    b_from: np.ndarray  # (b,) int64 global vertex each boundary half-edge leaves
    b_to: np.ndarray  # (b,) int64 global vertex it enters
    b_face: np.ndarray  # (b,) int64 face owning it
    b_area: np.ndarray  # (b, 3) float64 area vector (2 * area * unit normal) of that face
    cycle_edges: np.ndarray  # (c,) int64 boundary edge ids, cycles concatenated in walk order
    cycle_starts: np.ndarray  # (n_cycles + 1,) int64 offsets into cycle_edges
    cycle_closed: np.ndarray  # (n_cycles,) bool False for chains the walk could not close


@numba.njit(**JIT_HELPER)
def _next_by_fan(cur, b_he, he_next, he_twin, he_bid):
    """Boundary edge leaving the end vertex of ``cur`` in the same face fan (-1 if none)."""
    h = he_next[b_he[cur]]
    for _ in range(_FAN_MAX_STEPS):
        bid = he_bid[h]
        if bid >= 0:
            return bid
        t = he_twin[h]
        if t < 0:
            return -1
        h = he_next[t]
    return -1


@numba.njit(**JIT_HELPER)
def _next_by_angle(cur, start, used, b_from, b_to, out_ptr, out_ids, vpos, b_area):
    """Unused boundary edge leaving the end of ``cur`` with the smallest clockwise turn from
    the reversed incoming edge, in the tangent plane of the incoming edge's face (-1 if none)."""
    # (in scalars: array expressions would each compile a loop of their own)
    v = b_to[cur]
    u = b_from[cur]
    nx = b_area[cur, 0]
    ny = b_area[cur, 1]
    nz = b_area[cur, 2]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn > 0.0:
        nx = nx / nn
        ny = ny / nn
        nz = nz / nn
    ax = vpos[u, 0] - vpos[v, 0]
    ay = vpos[u, 1] - vpos[v, 1]
    az = vpos[u, 2] - vpos[v, 2]
    ax, ay, az = in_plane(ax, ay, az, nx, ny, nz)
    best = -1
    best_turn = 10.0
    for q in range(out_ptr[v], out_ptr[v + 1]):
        c = out_ids[q]
        if used[c] and c != start:
            continue
        w = b_to[c]
        bx = vpos[w, 0] - vpos[v, 0]
        by = vpos[w, 1] - vpos[v, 1]
        bz = vpos[w, 2] - vpos[v, 2]
        bx, by, bz = in_plane(bx, by, bz, nx, ny, nz)
        cx, cy, cz = cross(ax, ay, az, bx, by, bz)
        ccw = math.atan2(cx * nx + cy * ny + cz * nz, ax * bx + ay * by + az * bz)
        turn = -ccw if ccw < 0.0 else 2.0 * math.pi - ccw  # clockwise angle in (0, 2 pi]
        if turn < best_turn:
            best_turn = turn
            best = c
    return best


@numba.njit(**JIT_KERNEL)
def _walk_cycles(start_order, b_from, b_to, b_he, he_next, he_twin, he_bid, out_ptr, out_ids, vpos, b_area):
    """Chain boundary half-edges into cycles and split each at repeated vertices.

    ``b_from``/``b_to`` are compact boundary-vertex ids; walks start from edges in
    ``start_order``. At each vertex the successor of an incoming edge is the outgoing boundary
    edge of the same face fan (exact on an oriented edge-manifold mesh); where that fails, the
    smallest clockwise turn decides. A closed walk that passes a vertex twice is cut there into
    simple cycles; a walk that gets stuck is returned as an open chain.
    """
    nb = b_from.shape[0]
    used = np.zeros(nb, np.bool_)
    seq = np.empty(nb, np.int64)
    starts = np.empty(nb + 1, np.int64)
    closed = np.empty(nb, np.bool_)
    walk = np.empty(nb, np.int64)
    stack = np.empty(nb, np.int64)
    pos = np.full(vpos.shape[0], -1, np.int64)
    n_cycles = 0
    n_seq = 0
    for s in start_order:
        if used[s]:
            continue
        length = 0
        cur = s
        is_closed = False
        while True:
            used[cur] = True
            walk[length] = cur
            length += 1
            nxt = _next_by_fan(cur, b_he, he_next, he_twin, he_bid)
            if nxt < 0 or (used[nxt] and nxt != s) or b_from[nxt] != b_to[cur]:
                nxt = _next_by_angle(cur, s, used, b_from, b_to, out_ptr, out_ids, vpos, b_area)
            if nxt < 0:
                break
            if nxt == s:
                is_closed = True
                break
            cur = nxt
        if not is_closed:
            starts[n_cycles] = n_seq
            for i in range(length):
                seq[n_seq] = walk[i]
                n_seq += 1
            closed[n_cycles] = False
            n_cycles += 1
            continue
        top = 0
        for i in range(length):
            e = walk[i]
            a = b_from[e]
            p = pos[a]
            if p >= 0:
                # the walk came back to a: edges since its first visit form a simple cycle
                starts[n_cycles] = n_seq
                for j in range(p, top):
                    seq[n_seq] = stack[j]
                    n_seq += 1
                    pos[b_from[stack[j]]] = -1
                closed[n_cycles] = True
                n_cycles += 1
                top = p
            stack[top] = e
            pos[a] = top
            top += 1
        starts[n_cycles] = n_seq
        for j in range(top):
            seq[n_seq] = stack[j]
            n_seq += 1
            pos[b_from[stack[j]]] = -1
        closed[n_cycles] = True
        n_cycles += 1
    starts[n_cycles] = n_seq
    return seq, starts[: n_cycles + 1].copy(), closed[:n_cycles].copy()


def boundary_walk(points: np.ndarray, faces: np.ndarray, near: np.ndarray | None = None) -> Boundary:
    """Half-edge structure of the boundary and its cycles (vectorized apart from the walk).

    ``near`` ((n,) bool), when given, holds every vertex of the boundary (and may hold
    more): only the faces touching those are looked at. Every edge at such a vertex lies
    in those faces, so the boundary, and the edge keys at those vertices, come out as over
    the whole mesh, in time that follows the holes rather than the mesh.
    """
    if near is None:
        return _walk_boundary(points, faces)
    rows = np.flatnonzero(faces_touching(near, faces))
    b = _walk_boundary(points, faces[rows], near)
    return replace(b, b_face=rows[b.b_face])


def faces_within_a_ring(near: np.ndarray, faces: np.ndarray, patches: list[np.ndarray]) -> np.ndarray:
    """(m,) bool: the faces with a vertex at most one edge away from ``near`` (through
    ``faces`` or ``patches``). Every face a round of opening up or of flap removal can
    change or must check lies among those and ``patches``."""
    reach = near | vertex_mask(len(near), faces[faces_touching(near, faces)], *patches)
    return faces_touching(reach, faces)


def open_boundary_edges(faces: np.ndarray, n: int) -> np.ndarray:
    """(b, 2) int64: the edges of ``faces`` (m, 3) used by one face only."""
    if len(faces) == 0:
        return np.zeros((0, 2), np.int64)
    once = np.flatnonzero(open_half_edges(faces.astype(np.int64, copy=False), max(n, 1)))
    k, j = np.divmod(once, len(faces))
    return np.column_stack([faces[j, k], faces[j, (k + 1) % 3]])


def _walk_boundary(points: np.ndarray, faces: np.ndarray, near: np.ndarray | None = None) -> Boundary:
    """:func:`boundary_walk` over the faces given (all of them: no row selection)."""
    n = len(points)
    m = len(faces)
    nk = np.int64(max(n, 1))
    # (twins of all the faces given: those of the half-edges the walk turns around, at a
    # boundary vertex, are the same as among the faces touching one, which lists all theirs;
    # taken before the int64 copy below, as edge_links takes the faces as they come)
    twin_code, is_boundary = edge_links(faces, n, twins=True, open_edges=True)
    faces = faces.astype(np.int64, copy=False)  # (the kernels below take int64: one version of each)
    is_boundary = is_boundary.reshape(3, m)  # half-edge k * m + j
    lo = np.minimum(faces, np.roll(faces, -1, axis=1)).T  # (3, m): edge k of face j
    hi = np.maximum(faces, np.roll(faces, -1, axis=1)).T
    # (sorted, not made unique: they are only searched, and the sort is most of a unique)
    if near is None:
        ukeys = np.sort((lo * nk + hi).ravel())
    else:
        # faces touching ``near`` only: an edge away from it may have its other face left
        # out; the edges indexed are those between two ``near`` vertices (the only ones a
        # patch between loop vertices could repeat)
        both = near[lo] & near[hi]
        is_boundary &= both
        ukeys = np.sort(lo[both] * nk + hi[both])
    del lo, hi
    if not is_boundary.any():
        empty = np.zeros(0, np.int64)
        no_cycles = np.zeros(1, np.int64), np.zeros(0, bool)
        return Boundary(n, ukeys, empty, empty, empty, np.zeros((0, 3)), empty, *no_cycles)

    # the walk only turns around boundary vertices: keep the faces touching one
    on_boundary = np.zeros(n, bool)
    on_boundary[faces[is_boundary.any(axis=0)]] = True
    sel = np.flatnonzero(on_boundary[faces].any(axis=1))
    ms = len(sel)
    ds = directed_edges(faces[sel])  # local half-edge h = k * ms + j is edge k of face sel[j]
    b_he = np.flatnonzero(is_boundary[:, sel].ravel())  # same (k, face) order as topology.boundary_edges

    # twins: the unique half-edge running the other way, when this one is unique too
    code = twin_code[sel].T.ravel().astype(np.int64)  # (3 g + kk, in the order h)
    del twin_code
    at_sel = np.full(m, -1, np.int64)
    at_sel[sel] = np.arange(ms)
    twin_row = at_sel[np.maximum(code, 0) // 3]
    he_twin = np.where((code >= 0) & (twin_row >= 0), (code % 3) * ms + twin_row, -1)
    del code, twin_row, at_sel
    he_next = (np.arange(3 * ms, dtype=np.int64) + ms) % (3 * ms)
    he_bid = np.full(3 * ms, -1, dtype=np.int64)
    he_bid[b_he] = np.arange(len(b_he))

    b_from = ds[b_he, 0]
    b_to = ds[b_he, 1]
    b_face = sel[b_he % ms]
    f = faces[b_face]
    b_area = _face_cross(points, f)

    verts, local = np.unique(np.concatenate([b_from, b_to]), return_inverse=True)
    lf, lt = local[: len(b_he)].astype(np.int64), local[len(b_he) :].astype(np.int64)
    out_ids = np.argsort(lf, kind="stable").astype(np.int64)
    out_degree = np.bincount(lf, minlength=len(verts))
    out_ptr = np.concatenate([[0], np.cumsum(out_degree)]).astype(np.int64)
    # open chains (only where orientation conflicts unbalance a vertex) are walked first, from
    # their surplus ends, so that they do not swallow the closed loops they touch
    surplus = out_degree > np.bincount(lt, minlength=len(verts))
    start_order = np.argsort(~surplus[lf], kind="stable").astype(np.int64)
    seq, starts, closed = _walk_cycles(
        start_order, lf, lt, b_he.astype(np.int64), he_next, he_twin, he_bid, out_ptr, out_ids,
        np.ascontiguousarray(points[verts]), b_area,
    )
    return Boundary(n, ukeys, b_from, b_to, b_face, b_area, seq, starts, closed)


def _face_cross(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float64: ``(p1 - p0) x (p2 - p0)`` of each face, as ``np.cross`` computes it
    (the same products and differences, so the same values) without its axis shuffles."""
    p0 = points[faces[:, 0]]
    a = points[faces[:, 1]] - p0
    c = points[faces[:, 2]] - p0
    del p0
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * c[:, 2] - a[:, 2] * c[:, 1]
    out[:, 1] = a[:, 2] * c[:, 0] - a[:, 0] * c[:, 2]
    out[:, 2] = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
    return out


def directed_keys(a: np.ndarray, b: np.ndarray, n) -> np.ndarray:
    """Keys ``a * n + b`` of the half-edges ``a[i] -> b[i]`` ((e,) int64 each; ``n`` the
    int64 vertex count, at least 1): one number per directed edge, sortable and hashable."""
    return a * n + b


def undirected_keys(a: np.ndarray, b: np.ndarray, n) -> np.ndarray:
    """Keys ``lo * n + hi`` of the undirected edges ``a[i] - b[i]`` ((e,) int64 each; ``n``
    the int64 vertex count, at least 1)."""
    return np.minimum(a, b) * n + np.maximum(a, b)


def is_oriented_manifold(faces: np.ndarray, n: int) -> bool:
    """Whether ``faces`` (m, 3) over ``n`` vertices use no directed edge twice and no
    undirected edge more than twice (an edge-manifold, consistently oriented mesh)."""
    d = directed_edges(faces)
    nk = np.int64(max(n, 1))
    dkey = directed_keys(d[:, 0], d[:, 1], nk)
    ukey = undirected_keys(d[:, 0], d[:, 1], nk)
    _, counts = np.unique(ukey, return_counts=True)
    return len(np.unique(dkey)) == len(dkey) and bool((counts <= 2).all())


def replacement_keeps_manifold(faces, removed, kept_patches, patches, n: int) -> bool:
    """Whether removing the rows ``removed`` of ``faces`` and adding ``patches`` (beside the
    ``kept_patches`` already added) leaves an oriented manifold. Only faces around the changed
    vertices can break: those are checked, not the whole mesh."""
    keep = np.ones(len(faces), bool)
    keep[removed] = False
    touched = vertex_mask(n, faces[removed], *patches)
    around = [faces[keep & touched[faces].any(axis=1)]] + [t[touched[t].any(axis=1)] for t in kept_patches]
    around = np.concatenate(around)
    return is_oriented_manifold(np.concatenate([around] + list(patches)), n)


def rows_within_rings(near: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """(r,) int64 sorted: the rows of ``faces`` (m, 3) with a vertex at most ``rings - 1``
    edges from ``near`` ((n,) bool)."""
    reach = near
    for _ in range(rings - 1):
        reach = reach | vertex_mask(len(near), faces[faces_touching(reach, faces)])
    return np.flatnonzero(faces_touching(reach, faces))
