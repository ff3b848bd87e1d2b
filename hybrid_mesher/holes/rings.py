"""Opening up stubborn loops: small loops that no patch fits as they are lose the faces
around them, and the larger loop left is filled with their former vertices inside it."""

from __future__ import annotations

import logging

import numpy as np

from ..topology import (
    Boundary, boundary_walk, directed_edges, directed_keys, faces_touching, faces_within_a_ring, keep_rows_in_place,
    replacement_keeps_manifold, vertex_mask,
)
from .rounds import fill_round, loop_widths
from .state import FillState

__all__ = ["LOCAL_RINGS", "RING_GROWTH", "RING_ROUNDS", "open_up_round", "ring_round"]

logger = logging.getLogger(__name__)

#: a loop opened up by removing the faces around a stubborn hole may have up to this many
#: times ``max_hole_edges`` edges
RING_GROWTH = 3
#: rounds of opening up stubborn loops (a loop whose faces around it are folded may need two)
RING_ROUNDS = 2
#: rings of faces around the boundary that hole filling can look at: the first round's
#: faces touch a boundary vertex; the flap round's reach one ring further, and each round of
#: opening up one more beyond the faces it can remove (see :func:`faces_within_a_ring`)
LOCAL_RINGS = RING_ROUNDS + 2


def open_up_round(points, normals, s: FillState, max_hole_edges: int, max_width) -> bool:
    """One round of :func:`ring_round` over the faces one ring around ``s.near``, applied to
    ``s``; False when it removed nothing (no later round would either)."""
    n = s.n
    alive = np.ones(len(s.faces) + len(s.removed), bool)
    alive[s.removed] = False
    kept_rows = np.flatnonzero(alive)  # local rows of ``s.faces``
    del alive
    s.near |= vertex_mask(n, *s.patches)
    # the faces a ring can take or a patch must be checked against: one ring around
    # ``near`` (the patches so far all lie at ``near``)
    local_rows = np.flatnonzero(faces_within_a_ring(s.near, s.faces, s.patches))
    current = np.concatenate([s.faces[local_rows]] + [t.astype(s.faces.dtype) for t in s.patches])
    can_go = np.zeros(len(current), bool)
    can_go[: len(local_rows)] = True if s.removable is None else s.removable[kept_rows[local_rows]]
    used = s.used_points(s.faces, *s.patches)
    gone, gone_label, new = ring_round(
        points, normals, current, can_go, s.free_points(used), max_hole_edges, max_width, near=s.near
    )
    del current, can_go
    if not len(gone):
        return False
    gone = local_rows[gone]  # rows of ``s.faces``
    s.near |= vertex_mask(n, s.faces[gone])
    keep = np.ones(len(s.faces), bool)
    keep[gone] = False
    s.removed = np.concatenate([s.removed, kept_rows[gone]])
    s.removed_label = np.concatenate([s.removed_label, len(s.patches) + gone_label])
    s.faces = keep_rows_in_place(s.faces, keep)  # (the local rows are hole filling's own copy)
    s.patches = s.patches + new
    s.filled += len(new)
    inserted = np.zeros(n, bool)
    inserted[np.concatenate(new).ravel()] = True
    s.points_added += int((inserted & ~used).sum())
    return True


def ring_round(points, normals, faces, removable, unreached, max_hole_edges, max_width=None, near=None):
    """Close small loops that no patch fits as they are (a diagonal the patch needs is already
    an edge elsewhere, a loop pinched or folded by noise) by opening them up: the faces around
    the loop's vertices are removed, and the larger loop left is filled with the loop's former
    vertices as points inside it. Faces around a loop go only if every loop opened by removing
    them gets a patch; a loop merged by the removal with a loop that was too large (a real
    opening) is never filled.

    Returns
    -------
    removed : (r,) int64
        Rows of ``faces`` removed.
    removed_label : (r,) int64
        For each, which of ``patches`` replaces it.
    patches : list of (t, 3) int64

    ``near``: as for :func:`boundary_walk`. With it, ``faces`` need only hold the faces within
    one ring of ``near`` (:func:`faces_within_a_ring`), and ``unreached`` must be exact.
    """
    empty = np.zeros(0, np.int64)
    n = len(points)
    b = boundary_walk(points, faces, near)
    sizes = np.diff(b.cycle_starts)
    small = b.cycle_closed & (sizes >= 3) & (sizes <= max_hole_edges)
    if max_width is not None and small.any():
        small &= loop_widths(points, b) <= max_width
    if not small.any():
        return empty, empty, []
    rings = _ring_faces(b, faces, small, removable, near)
    if rings is None:
        return empty, empty, []
    ring_ids, owner = rings
    opened = _fill_opened(points, normals, faces, b, small, ring_ids, unreached, max_hole_edges, near)
    if opened is None:
        return empty, empty, []
    accepted = _accepted_rings(b, owner, *opened, len(sizes))
    if accepted is None:
        return empty, empty, []
    gone, removed_label, patches = accepted
    removed = ring_ids[gone]
    # a ring whose patch did not survive (its loop was only joined) stays
    stay = removed_label < 0
    removed, removed_label = removed[~stay], removed_label[~stay]
    if not replacement_keeps_manifold(faces, removed, [], patches, n):
        logger.debug("opening up stubborn loops dropped: the patches would not form an oriented manifold")
        return empty, empty, []
    logger.debug("opened up %d stubborn loops: %d faces replaced by %d", len(patches), len(removed),
                 sum(len(t) for t in patches))
    return removed.astype(np.int64), removed_label, patches


def _ring_faces(b: Boundary, faces, small, removable, near):
    """The faces around the small loops that may go: (their rows in ``faces`` (r,), the
    loop each belongs to (r,)), or None. A loop is left alone when a face around it touches
    another loop, a vertex it shares with another loop, or must stay."""
    n = b.n_vertices
    sizes = np.diff(b.cycle_starts)
    loop_of_edge = np.repeat(np.arange(len(sizes)), sizes)
    on_small = small[loop_of_edge]
    # each vertex of a small loop, labelled with its loop (-2: on two loops, left alone)
    label = np.full(n, -1, np.int64)
    v, lid = b.b_from[b.cycle_edges[on_small]], loop_of_edge[on_small]
    first = np.full(n, -1, np.int64)
    first[v[::-1]] = lid[::-1]
    label[v] = lid
    label[v[label[v] != first[v]]] = -2
    # only faces at a loop vertex can be on a ring (all of them lie at ``near`` vertices)
    rows = np.flatnonzero((label[faces] != -1).any(axis=1)) if near is None else np.flatnonzero(faces_touching(near, faces))
    corner = label[faces[rows]]
    ring = (corner >= 0).any(axis=1)
    owner = np.where(ring, corner.max(axis=1), -1)
    bad_face = ring & (((corner >= 0) & (corner != owner[:, None])).any(axis=1) | (corner == -2).any(axis=1))
    if removable is not None:
        bad_face |= ring & ~removable[rows]
    bad_loop = np.zeros(len(sizes), bool)
    bad_loop[corner[bad_face][corner[bad_face] >= 0]] = True
    ring &= ~bad_loop[np.maximum(owner, 0)]
    if not ring.any():
        return None
    ring_local = np.flatnonzero(ring)
    return rows[ring_local], owner[ring_local]


def _fill_opened(points, normals, faces, b: Boundary, small, ring_ids, unreached, max_hole_edges, near):
    """Fill the loops left by removing the faces ``ring_ids``: (the reversed keys of the ring
    faces' half-edges (3 r,), the boundary of the opened mesh, its patches by loop id, the
    loops joined), or None when nothing was filled."""
    n = len(points)
    nk = np.int64(max(n, 1))
    sizes = np.diff(b.cycle_starts)
    loop_of_edge = np.repeat(np.arange(len(sizes)), sizes)
    rf = faces[ring_ids]
    d = directed_edges(rf)
    reversed_keys = directed_keys(d[:, 1], d[:, 0], nk)
    required = np.unique(reversed_keys)
    # boundary edges of loops too large to fill: a merged loop holding one is left alone
    large = b.cycle_closed & (sizes >= 3) & ~small
    excluded = np.unique(directed_keys(b.b_from, b.b_to, nk)[b.cycle_edges[large[loop_of_edge]]])
    keep = np.ones(len(faces), bool)
    keep[ring_ids] = False
    rest = faces[keep]
    # the ring's vertices that no face keeps join the unreached points (``faces`` may be
    # only the mesh around the loops: points beyond it are not unused for that)
    freed = vertex_mask(n, rf) & ~vertex_mask(n, rest[faces_touching(vertex_mask(n, rf), rest)])
    unreached2 = freed if unreached is None else (unreached | freed)
    near_rest = None
    if near is not None:
        near_rest = near.copy()
        near_rest[rf.ravel()] = True
    b2, patches2, joined2, _, _, _ = fill_round(
        points, normals, rest, unreached2, RING_GROWTH * max_hole_edges, required_edges=required, excluded_edges=excluded,
        near=near_rest,
    )
    if not patches2 or len(b2.cycle_edges) == 0:
        return None
    return reversed_keys, b2, patches2, joined2


def _accepted_rings(b: Boundary, owner, reversed_keys, b2: Boundary, patches2, joined2, n_small: int):
    """Which rings go: a small loop's ring goes if every opened loop it borders (through
    shared edges, in groups) was closed. Returns (which ring faces go (r,) bool, the patch
    label of each face that goes (-1: its patch did not survive), the patches), or None."""
    nk = np.int64(max(b.n_vertices, 1))
    # which opened loop each ring edge now borders
    seq2 = b2.cycle_edges
    opened_key = directed_keys(b2.b_from[seq2], b2.b_to[seq2], nk)
    opened_loop = np.repeat(np.arange(len(b2.cycle_starts) - 1), np.diff(b2.cycle_starts))
    order = np.argsort(opened_key)
    pos = np.searchsorted(opened_key[order], reversed_keys)
    found = (pos < len(order)) & (opened_key[order][np.minimum(pos, len(order) - 1)] == reversed_keys)
    edge_opened = np.where(found, opened_loop[order][np.minimum(pos, len(order) - 1)], -1)
    closed2 = np.zeros(len(b2.cycle_starts) - 1, bool)
    closed2[list(patches2)] = True
    closed2[list(joined2)] = True
    # groups: small loops and the opened loops their rings border, joined through shared edges
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_open = len(closed2)
    ring_loop = np.tile(owner, 3)
    link = edge_opened >= 0
    g = coo_matrix(
        (np.ones(int(link.sum())), (ring_loop[link], n_small + edge_opened[link])), shape=(n_small + n_open,) * 2
    )
    _, comp = connected_components(g, directed=False)
    comp_ok = np.ones(comp.max() + 1, bool)
    np.logical_and.at(comp_ok, comp[n_small:], closed2)
    ring_comp = comp[owner]
    gone = comp_ok[ring_comp]
    if not gone.any():
        return None
    accepted = [i for i in sorted(patches2) if comp_ok[comp[n_small + i]]]
    if not accepted:
        return None
    label_of_comp = {c: j for j, c in enumerate(sorted({int(comp[n_small + i]) for i in accepted}))}
    patches = [[] for _ in label_of_comp]
    for i in accepted:
        patches[label_of_comp[int(comp[n_small + i])]].append(patches2[i])
    patches = [np.concatenate(p) for p in patches]
    removed_label = np.array([label_of_comp.get(int(c), -1) for c in ring_comp[gone]], np.int64)
    return gone, removed_label, patches
