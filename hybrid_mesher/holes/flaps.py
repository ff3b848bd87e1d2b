"""Flaps: faces hanging into a hole by a vertex of their own, usually folded over it. A loop
that no patch fits gets a second chance without its flaps."""

from __future__ import annotations

import logging

import numpy as np

from ..topology import Boundary, directed_keys, faces_touching, replacement_keeps_manifold, vertex_mask
from .rounds import fill_round
from .state import FillState

__all__ = ["find_flaps", "remove_flaps"]

logger = logging.getLogger(__name__)


def find_flaps(b: Boundary, loop_ids, removable: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces hanging into the given loops by a vertex of their own: two consecutive loop edges
    a -> tip -> c belong to one face (the tip has no other face). Such a flap usually lies
    folded over the hole; without it the loop runs a -> c and is one edge shorter.

    Returns the flap face ids and their ``a`` and ``c`` vertices (first occurrence per face)."""
    ids = np.asarray(loop_ids, np.int64)
    sizes = np.diff(b.cycle_starts)[ids] if len(ids) else np.zeros(0, np.int64)
    ids, sizes = ids[sizes >= 4], sizes[sizes >= 4]  # a shorter loop would not stay a loop
    if len(ids) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    # every edge of the loops in turn (positions in ``cycle_edges``), and the one before it
    lo = b.cycle_starts[ids]
    run_start = np.cumsum(sizes) - sizes
    pos = np.repeat(lo - run_start, sizes) + np.arange(int(sizes.sum()))
    prev_pos = pos - 1
    prev_pos[run_start] += sizes
    e, prev = b.cycle_edges[pos], b.cycle_edges[prev_pos]
    f = b.b_face[e]
    hit = f == b.b_face[prev]
    fid, fa, fc = f[hit], b.b_from[prev[hit]], b.b_to[e[hit]]
    fid, first = np.unique(fid, return_index=True)
    fa, fc = fa[first], fc[first]
    if removable is not None:
        ok = removable[fid]
        fid, fa, fc = fid[ok], fa[ok], fc[ok]
    return fid, fa, fc


def remove_flaps(points, normals, s: FillState, b: Boundary, failed: dict[int, str], max_hole_edges: int, insert_later: bool) -> None:
    """Fill again the loops of ``b`` left open (``failed``) without the flaps hanging into
    them, and apply that to ``s`` where it fills the loop along a flap's third edge and keeps
    an oriented manifold."""
    n = s.n
    flaps, flap_a, flap_c = find_flaps(b, sorted(failed), s.removable)
    if not len(flaps):
        return
    faces, new = s.faces, s.patches
    keep = np.ones(len(faces), bool)
    keep[flaps] = False
    unreached2 = s.free_points(s.used_points(faces[keep], *new))
    nk = np.int64(max(n, 1))
    required = np.unique(directed_keys(flap_a, flap_c, nk))
    near_first = s.near | vertex_mask(n, faces[flaps], *new)
    # the boundary at ``near_first`` is all this round looks at: the faces touching it
    first = faces[keep & faces_touching(near_first, faces)]
    first = np.concatenate([first] + [t.astype(faces.dtype) for t in new]) if new else first
    b2, patches2, joined2, _, _, _ = fill_round(
        points, normals, first, unreached2, max_hole_edges, required_edges=required, near=near_first,
        insert_later=insert_later,
    )
    if not patches2:
        return
    gone, gone_label, new2, tips = _flaps_that_go(b2, patches2, joined2, faces[flaps], flaps, flap_a, flap_c, n, len(new))
    if len(gone) and replacement_keeps_manifold(faces, gone, new, new2, n):
        logger.debug("removed %d flaps; %d more loops filled", len(gone), len(new2))
        keep = np.ones(len(faces), bool)
        keep[gone] = False
        s.removed = gone.astype(np.int64)
        s.removed_label = gone_label
        s.patches = new + new2
        # points new to the mesh: unreached before, and not a flap's tip
        inserted = unreached2.copy()
        inserted[tips] = False
        s.points_added += int(inserted[np.unique(np.concatenate(new2))].sum()) if new2 else 0
        s.filled += len(new2)
        s.near |= vertex_mask(n, faces[gone])
        s.faces = faces[keep]  # (the caller's faces are left as they are)
    elif len(gone):
        logger.debug("flap removal dropped: the patches would not form an oriented manifold")


def _flaps_that_go(b2: Boundary, patches2, joined2, f, flaps, flap_a, flap_c, n: int, n_patches: int):
    """The flaps (faces ``f`` (k, 3), rows ``flaps``) whose loop along the third edge
    ``flap_a -> flap_c`` was filled: (their rows, the label of the patch replacing each,
    counted after the ``n_patches`` already there, the patches kept, every flap's tip)."""
    nk = np.int64(max(n, 1))
    loop_of_edge: dict[int, int] = {}
    for i in list(patches2) + sorted(joined2):
        e = b2.cycle_edges[b2.cycle_starts[i] : b2.cycle_starts[i + 1]]
        for key in directed_keys(b2.b_from[e], b2.b_to[e], nk).tolist():
            loop_of_edge[key] = i
    flap_loop = np.array([loop_of_edge.get(k, -1) for k in directed_keys(flap_a, flap_c, nk).tolist()], np.int64)
    tips = np.where((f != flap_a[:, None]) & (f != flap_c[:, None]), f, -1).max(axis=1)
    kept = set(patches2)
    # a flap that stays keeps its tip: a patch of another loop that took the tip as an
    # unreached point would meet the flap there, so it goes too (until nothing changes)
    patch_ids = np.array(sorted(patches2), np.int64)
    patch_vertices = np.concatenate([patches2[i].ravel() for i in patch_ids.tolist()])
    patch_of = np.repeat(patch_ids, [patches2[i].size for i in patch_ids.tolist()])
    while True:
        stays = ~np.isin(flap_loop, list(kept))
        stay_tip = vertex_mask(n, tips[stays])
        blocked = set(np.unique(patch_of[stay_tip[patch_vertices]]).tolist()) & kept
        if not blocked:
            break
        kept -= blocked
    order2 = sorted(kept)
    label_of = {i: n_patches + j for j, i in enumerate(order2)}
    gone = flaps[~stays]
    gone_label = np.array([label_of[i] for i in flap_loop[~stays].tolist()], np.int64)
    return gone, gone_label, [patches2[i] for i in order2], tips
