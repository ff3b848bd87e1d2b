"""One round of hole filling: every small closed loop of the mesh, each by the cheapest way
that fits it.

Three-edge loops are tested all at once (one reversed triangle each); loops of up to
``BATCH_MAX_EDGES`` edges with nothing inside them are closed in one compiled batch by
their minimum-area triangulation (:func:`~.planar.fill_batch`); the others, with points to
insert or fragments inside, go one at a time through :class:`~.patch.PatchFiller`.
"""

from __future__ import annotations

import math

import numpy as np

from ..topology import Boundary, boundary_walk, directed_keys
from .patch import PLANE_DISTANCE_FACTOR, RIM_MIN_COS, SHAPE_WEIGHT, PatchFiller
from .planar import fill_batch, plane_bases, row_cross, sin2_min_angle, triangle_normals, unit_rows

__all__ = ["BATCH_MAX_EDGES", "fill_round", "loop_widths"]

#: loops of up to this many edges without other surface near them are closed in compiled
#: batches by their minimum-area triangulation; longer ones (rare) by Delaunay in Python
BATCH_MAX_EDGES = 24


def _fill_triangles(points, b: Boundary, edges: np.ndarray, filler: PatchFiller) -> np.ndarray:
    """Vectorized test of the three-edge loops ``edges`` (t, 3): True where the single
    reversed triangle closes the loop."""
    loop = b.b_from[edges]
    tris = loop[:, [0, 2, 1]]
    tn = triangle_normals(points, tris)
    nref = b.b_area[edges].sum(axis=1)
    ok = (np.einsum("ij,ij->i", tn, nref) > 0) & (sin2_min_angle(points, tris, tn) >= filler.min_quality)
    rim = unit_rows(b.b_area[edges])
    ok &= (np.einsum("ij,ikj->ik", unit_rows(tn), rim) >= RIM_MIN_COS).all(axis=1)
    return ok


def _loop_edges(b: Boundary, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The boundary edges of the cycles ``ids`` (k,), one run per cycle: edge ids (e,), run
    offsets (k + 1,) and the position in ``ids`` of each edge's cycle (e,)."""
    starts, sizes = b.cycle_starts[ids], np.diff(b.cycle_starts)[ids]
    pos = np.repeat(starts - np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes) + np.arange(sizes.sum())
    return b.cycle_edges[pos], np.concatenate([[0], np.cumsum(sizes)]), np.repeat(np.arange(len(ids)), sizes)


def _run_against_faces(points: np.ndarray, b: Boundary, ids: np.ndarray) -> np.ndarray:
    """(k,) bool: which cycles ``ids`` run against their faces (a fragment's outer rim, a
    fold): any patch's area vector is the reversed loop's Newell vector, and it does not
    face the loop's faces. Cycles whose faces give no normal are not judged here."""
    edges, offsets, loop_of = _loop_edges(b, ids)
    pf, pt = points[b.b_from[edges]], points[b.b_to[edges]]
    centre = np.add.reduceat(pf, offsets[:-1], axis=0) / np.diff(offsets)[:, None]
    newell = np.add.reduceat(row_cross(pf - centre[loop_of], pt - centre[loop_of]), offsets[:-1], axis=0)
    nref = np.add.reduceat(b.b_area[edges], offsets[:-1], axis=0)
    return ((newell * nref).sum(axis=1) >= 0) & nref.any(axis=1)


def _fill_simple_loops(
    points, b: Boundary, candidates: np.ndarray, filler: PatchFiller, insert_later: bool = False
) -> tuple[np.ndarray, list]:
    """Close, in compiled code, the candidate loops that need nothing but their own vertices:
    no repeated vertex, and no unreached point (unless ``insert_later``: the caller inserts
    them into the patches) or fragment rim near them (those go through :meth:`PatchFiller.fill`,
    which can insert points and join fragments).

    Returns the loop ids tried and, for each, its patch (t, 3) or None when none fits; the
    accepted patches' edges are registered with ``filler``."""
    ids = np.flatnonzero(candidates)
    if len(ids) == 0:
        return ids, []
    edges, offsets, loop_of = _loop_edges(b, ids)
    sizes = np.diff(offsets)
    verts = b.b_from[edges]
    # repeated vertices: a loop touching itself is no polygon
    order = np.lexsort((verts, loop_of))
    same = (verts[order][1:] == verts[order][:-1]) & (loop_of[order][1:] == loop_of[order][:-1])
    simple = np.ones(len(ids), bool)
    simple[loop_of[order][1:][same]] = False
    p = points[verts]
    centre = np.add.reduceat(p, offsets[:-1], axis=0) / sizes[:, None]
    radius = np.sqrt(np.maximum.reduceat(((p - centre[loop_of]) ** 2).sum(axis=1), offsets[:-1]))
    reach = radius * math.hypot(1.0, PLANE_DISTANCE_FACTOR)
    if filler.tree is not None and not insert_later:
        simple &= filler.tree.query_ball_point(centre, reach, return_length=True) == 0
    if filler.rim_tree is not None:
        simple &= ~_rims_inside(points, filler, verts, offsets, loop_of, centre, radius, reach, b.b_area[edges])
    ids, keep = ids[simple], np.repeat(simple, sizes)
    sizes = sizes[simple]
    if len(ids) == 0:
        return ids, []
    verts, edges = verts[keep], edges[keep]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    nref = np.add.reduceat(b.b_area[edges], offsets[:-1], axis=0)
    rim = unit_rows(b.b_area[edges])
    n = np.int64(max(len(points), 1))
    n_inner = int((sizes - 3).sum())
    added = np.full(1 << max(4, int(math.ceil(math.log2(4 * n_inner + 16)))), -1, np.int64)
    tris = np.empty((int((sizes - 2).sum()), 3), np.int64)
    ok = np.zeros(len(ids), np.bool_)
    fill_batch(
        np.ascontiguousarray(points), verts.astype(np.int64), offsets, np.ascontiguousarray(nref), np.ascontiguousarray(rim),
        filler.edge_keys, n, added, filler.min_quality, RIM_MIN_COS, SHAPE_WEIGHT, tris, ok,
    )
    tri_offsets = offsets - 2 * np.arange(len(offsets))
    out = [tris[tri_offsets[j] : tri_offsets[j + 1]] if ok[j] else None for j in range(len(ids))]
    accepted = [t for t in out if t is not None]
    if accepted:
        filler.accept(np.concatenate(accepted), np.zeros(0, np.int64))
    return ids, out


#: rim vertices looked at around a loop of the compiled batch; a loop with more within
#: reach goes through :meth:`PatchFiller.fill`
BATCH_RIM_NEIGHBOURS = 16


def _rims_inside(points, filler: PatchFiller, verts, offsets, loop_of, centre, radius, reach, edge_area) -> np.ndarray:
    """(l,) bool: which loops (vertices ``verts`` in runs at ``offsets``) may hold surface
    inside them: a vertex of another loop's outer rim near the loop's plane, facing its
    way and inside the loop projected along its normal (what :meth:`PatchFiller.islands`
    looks for). The others need nothing but their own vertices."""
    n_loops = len(offsets) - 1
    own = np.add.reduceat(np.isin(verts, filler.rim_idx), offsets[:-1])
    maybe = np.flatnonzero(filler.rim_tree.query_ball_point(centre, reach, return_length=True) > own)
    out = np.zeros(n_loops, bool)
    if len(maybe) == 0:
        return out
    k = min(BATCH_RIM_NEIGHBOURS, len(filler.rim_idx))
    dist, pos = filler.rim_tree.query(centre[maybe], k=k, distance_upper_bound=float(reach[maybe].max()))
    dist, pos = dist.reshape(len(maybe), k), pos.reshape(len(maybe), k)
    within = dist <= reach[maybe][:, None]
    # more rim vertices within reach than were looked at: left to the general filler
    out[maybe[within[:, -1]]] = True
    hit_loop = np.broadcast_to(maybe[:, None], pos.shape)[within]
    hit_rim = pos[within]
    hit = filler.rim_idx[hit_rim]
    nk = np.int64(max(len(points), 1))
    # a loop's own vertices are not inside it
    foreign = ~np.isin(hit_loop * nk + hit, loop_of * nk + verts)
    normal = unit_rows(np.add.reduceat(edge_area, offsets[:-1], axis=0))
    x = points[hit] - centre[hit_loop]
    m = normal[hit_loop]
    foreign &= np.abs((x * m).sum(axis=1)) <= PLANE_DISTANCE_FACTOR * radius[hit_loop]
    foreign &= (filler.rim_dir[hit_rim] * m).sum(axis=1) > 0
    hit_loop, x = hit_loop[foreign], x[foreign]
    if len(hit_loop) == 0:
        return out
    # crossing-number test of each (point, loop) pair against its loop's edges, in the
    # plane of the loop's normal
    sizes = np.diff(offsets)
    pair = np.repeat(np.arange(len(hit_loop)), sizes[hit_loop])
    lp = hit_loop[pair]
    corner = np.arange(len(pair)) - np.repeat(np.cumsum(sizes[hit_loop]) - sizes[hit_loop], sizes[hit_loop])
    a_v = verts[offsets[lp] + corner]
    b_v = verts[offsets[lp] + (corner + 1) % sizes[lp]]
    e1, e2 = plane_bases(normal[lp])
    qa, qb, qp = points[a_v] - centre[lp], points[b_v] - centre[lp], x[pair]
    ax, ay = (qa * e1).sum(axis=1), (qa * e2).sum(axis=1)
    bx, by = (qb * e1).sum(axis=1), (qb * e2).sum(axis=1)
    px, py = (qp * e1).sum(axis=1), (qp * e2).sum(axis=1)
    spans = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = ax + (py - ay) * (bx - ax) / (by - ay)
    crossings = np.bincount(pair[spans & (px < cross_x)], minlength=len(hit_loop))
    out[hit_loop[crossings % 2 == 1]] = True
    return out


def _loops_holding(b: Boundary, keys: np.ndarray) -> np.ndarray:
    """(n_cycles,) bool: which cycles of ``b`` hold one of the directed boundary edges ``keys``
    (sorted ``from * n + to``)."""
    n = np.int64(max(b.n_vertices, 1))
    seq, starts = b.cycle_edges, b.cycle_starts
    sizes = np.diff(starts)
    hit = _in_sorted(directed_keys(b.b_from[seq], b.b_to[seq], n), keys)
    has = np.zeros(len(sizes), bool)
    nz = sizes > 0
    has[nz] = np.add.reduceat(hit, starts[:-1][nz]) > 0
    return has


def _in_sorted(x: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """(len(x),) bool: which of ``x`` are in the sorted array ``keys`` (a binary search each:
    no sort of ``x`` and ``keys`` together, as ``np.isin`` does)."""
    if len(keys) == 0:
        return np.zeros(len(x), bool)
    pos = np.minimum(np.searchsorted(keys, x), len(keys) - 1)
    return keys[pos] == x


def loop_widths(points: np.ndarray, b: Boundary) -> np.ndarray:
    """(n_cycles,) float64: twice the area over the perimeter of each boundary cycle (its
    radius for a round hole, its width for a long crack)."""
    seq, starts = b.cycle_edges, b.cycle_starts
    sizes = np.diff(starts)
    out = np.zeros(len(sizes))
    nz = sizes > 0
    if not nz.any():
        return out
    pf, pt = points[b.b_from[seq]], points[b.b_to[seq]]
    area = 0.5 * np.linalg.norm(np.add.reduceat(np.cross(pf, pt), starts[:-1][nz], axis=0), axis=1)
    perimeter = np.add.reduceat(np.linalg.norm(pt - pf, axis=1), starts[:-1][nz])
    out[nz] = 2.0 * area / np.maximum(perimeter, 1e-300)
    return out


def fill_round(
    points, normals, faces, unreached, max_hole_edges, required_edges=None, excluded_edges=None, insert_later=False,
    max_width=None, near=None,
):
    """One filling round over the closed loops of ``faces``.

    With ``required_edges`` (sorted directed-edge keys ``from * n + to``), only loops holding
    one of those boundary half-edges are attempted; with ``excluded_edges``, no loop holding one
    of those is. Returns the boundary, the patches by loop id, the loop ids closed as fragments
    inside a patch, the loops left open (id -> reason), the points inserted and the eligibility
    mask. ``near``: as for :func:`~hybrid_mesher.topology.boundary_walk`."""
    b = boundary_walk(points, faces, near)
    eligible = _eligible_loops(points, b, max_hole_edges, max_width, required_edges, excluded_edges)
    patches: dict[int, np.ndarray] = {}
    failed: dict[int, str] = {}
    joined: set[int] = set()  # outer rims of fragments inside a hole, closed by that hole's patch
    if not eligible.any():
        return b, patches, joined, failed, 0, eligible
    filler = PatchFiller(points, normals, faces, b, unreached)
    handled = _fill_three_edge_loops(points, b, eligible, filler, insert_later, patches, failed)
    handled |= _fill_batched_loops(points, b, eligible, filler, insert_later, patches, failed)
    points_added = _fill_each_loop(b, eligible, handled, normals, filler, patches, failed, joined)
    for i in joined:
        failed.pop(i, None)
    return b, patches, joined, failed, points_added, eligible


def _eligible_loops(points, b: Boundary, max_hole_edges, max_width, required_edges, excluded_edges) -> np.ndarray:
    """(n_cycles,) bool: the closed cycles a round attempts (see :func:`fill_round`)."""
    sizes = np.diff(b.cycle_starts)
    eligible = b.cycle_closed & (sizes >= 3) & (sizes <= max_hole_edges)
    if max_width is not None and eligible.any():
        eligible &= loop_widths(points, b) <= max_width
    if required_edges is not None and eligible.any():
        eligible &= _loops_holding(b, required_edges)
    if excluded_edges is not None and len(excluded_edges) and eligible.any():
        eligible &= ~_loops_holding(b, excluded_edges)
    return eligible


def _fill_three_edge_loops(points, b: Boundary, eligible, filler: PatchFiller, insert_later, patches, failed) -> set[int]:
    """The three-edge loops without unreached points nearby: one triangle each, tested at
    once. Adds to ``patches`` and ``failed``; returns the loop ids handled."""
    tri_ids = np.flatnonzero(eligible & (np.diff(b.cycle_starts) == 3))
    if len(tri_ids) == 0:
        return set()
    e3 = b.cycle_edges[b.cycle_starts[tri_ids][:, None] + np.arange(3)]
    if filler.tree is not None and not insert_later:
        v = points[b.b_from[e3]]
        c = v.mean(axis=1)
        r = np.linalg.norm(v - c[:, None, :], axis=2).max(axis=1)
        near = filler.tree.query_ball_point(c, r * math.hypot(1.0, PLANE_DISTANCE_FACTOR), return_length=True)
        simple = near == 0
        tri_ids, e3 = tri_ids[simple], e3[simple]
    ok = _fill_triangles(points, b, e3, filler)
    loops3 = b.b_from[e3]
    for i, loop in zip(tri_ids[ok].tolist(), loops3[ok]):
        patches[i] = loop[None, [0, 2, 1]]
    for i in tri_ids[~ok].tolist():
        failed[i] = "its triangle faces away or folds back"
    return set(tri_ids.tolist())


def _fill_batched_loops(points, b: Boundary, eligible, filler: PatchFiller, insert_later, patches, failed) -> set[int]:
    """The loops of four edges or more: fragments' outer rims refused at once (most loops of a
    scan with many fragments), then the short ones closed in the compiled batch. Adds to
    ``patches`` and ``failed``; returns the loop ids handled."""
    sizes = np.diff(b.cycle_starts)
    longer = np.flatnonzero(eligible & (sizes >= 4))
    against = longer[_run_against_faces(points, b, longer)] if len(longer) else longer
    for i in against.tolist():
        failed[i] = "loop runs against its faces (outer rim or fold)"
    handled = set(against.tolist())
    in_batch = eligible & (sizes >= 4) & (sizes <= BATCH_MAX_EDGES)
    in_batch[against] = False
    batch_ids, batch_tris = _fill_simple_loops(points, b, in_batch, filler, insert_later)
    for i, tris in zip(batch_ids.tolist(), batch_tris):
        if tris is None:
            failed[i] = "no minimum-area triangulation within the constraints"
        else:
            patches[i] = tris
    handled.update(batch_ids.tolist())
    return handled


def _fill_each_loop(b: Boundary, eligible, handled: set[int], normals, filler: PatchFiller, patches, failed, joined) -> int:
    """The eligible loops not ``handled`` yet, one at a time through the general filler (a
    patch may close fragments' rims inside it: those join ``handled`` and ``joined``). Adds
    to ``patches`` and ``failed``; returns the points inserted."""
    points_added = 0
    starts = b.cycle_starts
    for i in np.flatnonzero(eligible).tolist():
        if i in handled:
            continue
        e = b.cycle_edges[starts[i] : starts[i + 1]]
        loop = b.b_from[e]
        nref = b.b_area[e].sum(axis=0)
        if not nref.any() and normals is not None:
            nref = normals[loop].sum(axis=0)  # zero-area faces around the loop
        result = filler.fill(loop, nref, unit_rows(b.b_area[e]))
        if isinstance(result, str):
            failed[i] = result
            continue
        tris, used, islands = result
        filler.accept(tris, used)
        points_added += len(used)
        patches[i] = tris
        handled.update(islands)
        joined.update(islands)
    return points_added
