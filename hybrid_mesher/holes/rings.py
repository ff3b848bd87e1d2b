"""Opening up stubborn loops: small loops that no patch fits as they are lose the faces
around them, and the larger loop left is filled with their former vertices inside it."""

from __future__ import annotations

import logging

import numpy as np

from ..topology import (
    Boundary, boundary_walk, directed_edges, directed_keys, faces_touching, faces_within_a_ring, keep_rows_in_place,
    replacement_keeps_manifold, undirected_keys, vertex_mask,
)
from .rounds import fill_round, loop_widths
from .state import FillState

__all__ = ["LOCAL_RINGS", "RING_GROWTH", "RING_ROUNDS", "open_up_round", "ring_round"]

logger = logging.getLogger(__name__)

#: a loop opened up by removing the faces around a stubborn hole may have up to this many
#: times ``max_hole_edges`` edges
RING_GROWTH = 3
#: rounds of opening up stubborn loops. A second round looks again at the loops through what
#: the first changed (one whose faces around it are folded may need it), but on none of the
#: shared scans, random samples and LiDAR tiles measured did it change a face, while its two
#: walks of the whole boundary cost a tenth of a forest tile's run
RING_ROUNDS = 1
#: rings of faces around the boundary that hole filling can look at: the first round's
#: faces touch a boundary vertex; the flap round's reach one ring further, and each round of
#: opening up one more beyond the faces it can remove (see :func:`faces_within_a_ring`)
LOCAL_RINGS = RING_ROUNDS + 2


def open_up_round(
    points, normals, s: FillState, max_hole_edges: int, max_width, insert_later: bool = False, changed: np.ndarray | None = None,
) -> np.ndarray | None:
    """One round of :func:`ring_round` over the faces one ring around ``s.near``, applied to
    ``s``. The patches so far may lose faces too (a ring of a loop left open often takes a
    face of the patch beside it): a patch that loses faces merges with the one replacing them.

    ``changed`` ((n,) bool): the vertices the round before changed; only the loops through
    them are opened up (the others are as that round left them, and would be left so again). Returns the vertices this round changed, or None when it removed nothing (no
    later round would either)."""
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
    patch_faces = np.zeros(len(current), bool)
    patch_faces[len(local_rows) :] = True
    used = s.used_points(s.faces, *s.patches)
    gone, gone_label, new = ring_round(
        points, normals, current, can_go | patch_faces, s.free_points(used), max_hole_edges, max_width, near=s.near,
        patch_faces=patch_faces, keep_points=not insert_later, only_through=changed,
    )
    del current, can_go, patch_faces
    if not len(gone):
        return None
    in_patch = gone >= len(local_rows)
    if in_patch.any():
        s.patches, new, gone_label, s.removed_label = _merge_patches(
            s.patches, new, gone[in_patch] - len(local_rows), gone_label, in_patch, s.removed_label
        )
    gone = local_rows[gone[~in_patch]]  # rows of ``s.faces``
    changed = vertex_mask(n, s.faces[gone], *new)
    s.near |= changed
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
    return changed


def _merge_patches(new, new3, taken, gone_label, in_patch, removed_label):
    """Fold the patches that a ring round took faces from into the patches replacing them.

    ``taken`` are positions in the concatenation of ``new`` (the patches so far), removed
    for the patches ``gone_label[in_patch]`` of ``new3`` (``gone_label`` covers every face
    the round removed, ``in_patch`` says which were patch faces). A patch of ``new`` that
    loses faces is emptied and its remaining faces join the new patch (two new patches
    that took from one old patch become one), so every patch still replaces a set of input
    rows of its own: ``removed_label`` (input row -> patch) is relabelled accordingly.

    Returns ``new``, ``new3``, ``gone_label`` of the faces not in a patch, ``removed_label``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_old, n_new = len(new), len(new3)
    ends = np.cumsum([len(t) for t in new])
    old_of = np.searchsorted(ends, taken, side="right")  # the patch of ``new`` of each taken face
    keep = [np.ones(len(t), bool) for t in new]
    for j, pos in zip(old_of.tolist(), taken.tolist()):
        keep[j][pos - (ends[j] - len(new[j]))] = False
    # old and new patches joined by a taken face form one patch
    a, b = old_of, n_old + gone_label[in_patch]
    _, comp = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(n_old + n_new,) * 2), directed=False
    )
    touched = np.zeros(n_old, bool)
    touched[old_of] = True
    # each component holding a new patch becomes one patch, in the order of its first new patch
    order = {}
    for k in range(n_new):
        order.setdefault(int(comp[n_old + k]), len(order))
    merged = [[] for _ in order]
    for j in np.flatnonzero(touched).tolist():
        merged[order[int(comp[j])]].append(new[j][keep[j]])
    for k in range(n_new):
        merged[order[int(comp[n_old + k])]].append(new3[k])
    label_of_new = np.array([order[int(comp[n_old + k])] for k in range(n_new)], np.int64)
    relabel = np.arange(n_old, dtype=np.int64)
    for j in np.flatnonzero(touched).tolist():
        relabel[j] = n_old + order[int(comp[j])]
    new = [t[:0] if touched[j] else t for j, t in enumerate(new)]
    new3 = [np.concatenate(m) for m in merged]
    removed_label = relabel[removed_label] if len(removed_label) else removed_label
    return new, new3, label_of_new[gone_label[~in_patch]], removed_label


def ring_round(
    points, normals, faces, removable, unreached, max_hole_edges, max_width=None, near=None, patch_faces=None,
    keep_points=True, only_through=None,
):
    """Close small loops that no patch fits as they are (a diagonal the patch needs is already
    an edge elsewhere, a loop pinched or folded by noise) by opening them up: the faces around
    the loop's vertices are removed, and the larger loop left is filled with the loop's former
    vertices as points inside it. Loops that share a vertex or a face around them are opened
    together. Faces around a loop go only if every loop opened by removing them gets a patch;
    a loop merged by the removal with a loop that was too large (a real opening) is never
    filled.

    Returns
    -------
    removed : (r,) int64
        Rows of ``faces`` removed.
    removed_label : (r,) int64
        For each, which of ``patches`` replaces it.
    patches : list of (t, 3) int64

    ``near``: as for :func:`boundary_walk`. With it, ``faces`` need only hold the faces within
    one ring of ``near`` (:func:`faces_within_a_ring`), and ``unreached`` must be exact.
    ``patch_faces``: (m,) bool, the faces of patches made earlier (removable too). With
    ``keep_points``, loops opened together or through such faces are opened only if every
    point their faces used stays used (without, the points left out are inserted afterwards).
    ``only_through``: (n,) bool, only the loops through one of these vertices are opened.
    """
    empty = np.zeros(0, np.int64)
    n = len(points)
    b = boundary_walk(points, faces, near)
    sizes = np.diff(b.cycle_starts)
    small = b.cycle_closed & (sizes >= 3) & (sizes <= max_hole_edges)
    if only_through is not None:
        through = np.zeros(len(sizes), bool)
        through[np.repeat(np.arange(len(sizes)), sizes)[only_through[b.b_from[b.cycle_edges]]]] = True
        small &= through
    if max_width is not None and small.any():
        small &= loop_widths(points, b) <= max_width
    if not small.any():
        return empty, empty, []
    rings = _ring_faces(b, faces, small, removable, near)
    if rings is None:
        return empty, empty, []
    ring_ids, owner, merges = rings
    ring_ids, owner = _with_enclosed_faces(faces, ring_ids, owner, removable, n)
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
    if keep_points:
        risky = np.zeros(len(patches), bool)
        risky[removed_label[merges[owner[gone][~stay]]]] = True
        if patch_faces is not None:
            risky[removed_label[patch_faces[removed]]] = True
        removed, removed_label, patches = _without_points_lost(faces, removed, removed_label, patches, risky, n)
        if not patches:
            return empty, empty, []
    if not replacement_keeps_manifold(faces, removed, [], patches, n):
        removed, removed_label, patches = _patches_that_fit(faces, removed, removed_label, patches, n)
        if not patches:
            return empty, empty, []
    logger.debug("opened up %d stubborn loops: %d faces replaced by %d", len(patches), len(removed),
                 sum(len(t) for t in patches))
    return removed.astype(np.int64), removed_label, patches


def _keep_patches(removed, removed_label, patches, kept: np.ndarray):
    """Only the patches where ``kept`` ((p,) bool) holds, and the removed rows they replace."""
    new_label = np.cumsum(kept) - 1
    goes = kept[removed_label]
    return removed[goes], new_label[removed_label[goes]], [t for t, k in zip(patches, kept.tolist()) if k]


def _without_points_lost(faces, removed, removed_label, patches, risky: np.ndarray, n: int):
    """Reopening a patch or opening several loops together is worth it only if no point
    their faces used is left out (the tip of a fin far from the loops' plane, which no
    patch takes): the ``risky`` patches ((p,) bool) that would leave one out stay as they
    were."""
    if not risky.any():
        return removed, removed_label, patches
    keep = np.ones(len(faces), bool)
    keep[removed] = False
    at_removed = vertex_mask(n, faces[removed])
    lost = at_removed & ~vertex_mask(n, faces[keep & faces_touching(at_removed, faces)], *patches)
    dropped = np.zeros(len(patches), bool)
    dropped[removed_label[lost[faces[removed]].any(axis=1)]] = True
    dropped &= risky
    if not dropped.any():
        return removed, removed_label, patches
    return _keep_patches(removed, removed_label, patches, ~dropped)


def _patches_that_fit(faces, removed, removed_label, patches, n: int):
    """One patch may clash with the mesh or with another one: keep those that fit, in order."""
    fits = []
    for j, t in enumerate(patches):
        trial = removed[np.isin(removed_label, fits + [j])]
        if replacement_keeps_manifold(faces, trial, [patches[i] for i in fits], [t], n):
            fits.append(j)
    logger.debug("opening up stubborn loops: %d of %d patches would not form an oriented manifold",
                 len(patches) - len(fits), len(patches))
    kept = np.zeros(len(patches), bool)
    kept[fits] = True
    return _keep_patches(removed, removed_label, patches, kept)


def _with_enclosed_faces(faces, ring_ids, owner, removable, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ring faces ``ring_ids`` (with their loop ``owner``) and the faces they enclose:
    a face whose three edges are all edges of ring faces (a loop folded around it by noise)
    would be left as an island in the opened loop, which no patch can take. It goes with
    the ring across its first edge."""
    nk = np.int64(max(n, 1))
    rf = faces[ring_ids].astype(np.int64)
    d = directed_edges(rf)
    keys = undirected_keys(d[:, 0], d[:, 1], nk)
    cand = np.flatnonzero(vertex_mask(n, rf)[faces].all(axis=1))
    on_ring = np.zeros(len(faces), bool)
    on_ring[ring_ids] = True
    cand = cand[~on_ring[cand]]
    if removable is not None:
        cand = cand[removable[cand]]
    if len(cand) == 0:
        return ring_ids, owner
    dc = directed_edges(faces[cand])
    ck = undirected_keys(dc[:, 0], dc[:, 1], nk)
    order = np.argsort(keys, kind="stable")
    pos = np.minimum(np.searchsorted(keys[order], ck), len(order) - 1)
    found = keys[order][pos] == ck
    edge_owner = np.where(found, np.tile(owner, 3)[order[pos]], -1).reshape(3, len(cand))
    enclosed = (edge_owner >= 0).all(axis=0)
    if not enclosed.any():
        return ring_ids, owner
    return np.concatenate([ring_ids, cand[enclosed]]), np.concatenate([owner, edge_owner[0][enclosed]])


def _ring_faces(b: Boundary, faces, small, removable, near):
    """The faces around the small loops that may go: (their rows in ``faces`` (r,), the
    loop each belongs to (r,), which loops lead a group of several (l,) bool), or None.
    Loops that share a vertex or a face of their rings (pinched by noise) are opened
    together, as the group of their first loop; a loop is left alone when a face around it
    must stay."""
    n = b.n_vertices
    sizes = np.diff(b.cycle_starts)
    loop_of_edge = np.repeat(np.arange(len(sizes)), sizes)
    on_small = small[loop_of_edge]
    # each vertex of a small loop, labelled with its loop
    label = np.full(n, -1, np.int64)
    v, lid = b.b_from[b.cycle_edges[on_small]], loop_of_edge[on_small]
    first = np.full(n, -1, np.int64)
    first[v[::-1]] = lid[::-1]
    label[v] = lid
    # only faces at a loop vertex can be on a ring (all of them lie at ``near`` vertices)
    rows = np.flatnonzero((label[faces] != -1).any(axis=1)) if near is None else np.flatnonzero(faces_touching(near, faces))
    corner = label[faces[rows]]
    merges = _group_loops(label, first, v, lid, corner, len(sizes))
    if merges.any():
        corner = label[faces[rows]]
    ring = (corner >= 0).any(axis=1)
    owner = np.where(ring, corner.max(axis=1), -1)
    if removable is not None:
        bad_face = ring & ~removable[rows]
        bad_loop = np.zeros(len(sizes), bool)
        bad_loop[corner[bad_face][corner[bad_face] >= 0]] = True
        ring &= ~bad_loop[np.maximum(owner, 0)]
    if not ring.any():
        return None
    ring_local = np.flatnonzero(ring)
    return rows[ring_local], owner[ring_local], merges


def _group_loops(label, first, v, lid, corner, n_loops: int) -> np.ndarray:
    """Relabel in place the vertices ``v`` of loops ``lid`` that share a vertex (``first``:
    the first loop at each vertex) or a face (``corner``: the labels of the faces around
    them) with the first loop of their group; returns which loops lead a group of several."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pa = np.concatenate([first[v], corner[:, 0], corner[:, 0], corner[:, 1]])
    pb = np.concatenate([lid, corner[:, 1], corner[:, 2], corner[:, 2]])
    pair = (pa >= 0) & (pb >= 0) & (pa != pb)
    merges = np.zeros(n_loops, bool)
    if not pair.any():
        return merges
    _, group = connected_components(
        coo_matrix((np.ones(int(pair.sum())), (pa[pair], pb[pair])), shape=(n_loops, n_loops)), directed=False
    )
    lead = np.full(group.max() + 1, n_loops, np.int64)
    np.minimum.at(lead, group, np.arange(n_loops))
    merges[lead[group[pa[pair]]]] = True
    label[v] = lead[group[lid]]
    return merges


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
    required = np.sort(reversed_keys)  # (only searched: repeats do no harm)
    # boundary edges of loops too large to fill: a merged loop holding one is left alone
    large = b.cycle_closed & (sizes >= 3) & ~small
    excluded = np.sort(directed_keys(b.b_from, b.b_to, nk)[b.cycle_edges[large[loop_of_edge]]])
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
