"""The compiled pass: seed triangles where the front has none, then front edges pivoted
oldest first until the queue is empty (:func:`run_pass`); and given faces entered."""

from __future__ import annotations

import numba
import numpy as np

from ..kernels import JIT_HELPER, JIT_KERNEL
from .ball import BLOCKED, ball_center, ball_is_empty, close_ear, face_allowed, holds_one_of, pivot_edge
from .edges import add_face, on_front, release_edge, release_vertex
from .grid import NO_BLOCK_LIMIT, block_points, block_range, cell_number, cell_of, n_blocks

#: a seed triangle at a vertex is looked for among this many of its nearest unused neighbours
#: (most seeds rest on the nearest few; on a LiDAR tile, where most attempts fail in clutter,
#: 16 tested twice the pairs for 0.02 % more faces)
SEED_NEIGHBOURS = 12


@numba.njit(**JIT_HELPER)
def _find_seed(
    P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, seed_agreement, nb, nbd, near, owner, region,
    max_block, seed_blocked,
):
    """A seed triangle at unused vertex v: two unused neighbours owned by ``region``
    (``owner[q] == region``; every point when ``region`` < 0), normals agreeing, an empty ball on the normal side (all points count).
    Returns (v, u, w) counter-clockwise or (-1, -1, -1).

    Where a ball of this radius fits on v and two neighbours but holds other points
    whichever pair it rests on, ``seed_blocked[v]`` is set and v is not tried again, by
    this ball or a larger one: the points there are crowded, not sparse (a larger ball
    through the same three points holds all that the smaller one holds on its side), so
    only a need for a larger ball (no pair it fits) brings a vertex back to a later pass.
    A region (``region`` >= 0) that found no seed at v without looking at another region's
    points sets ``seed_blocked[v]`` to 2: the pass over all points after the regions need not
    look again (the caller clears the 2s before the next ball, or where it wants that look)."""
    if seed_blocked[v]:
        return -1, -1, -1
    reach2 = 4.0 * radius * radius
    r2 = radius * radius
    # the points within one radius of v: the first to test whether a ball on v is empty
    n_near = np.int64(0)  # (not the literal 0: one version of the helpers it is passed to)
    fits = False
    foreign = False
    ci, cj, ck = cell_of(P[v, 0], P[v, 1], P[v, 2], origin, cell)
    count = 0
    # the neighbourhood's normals must agree with the seed on average (not only its three
    # vertices), so that a few flipped normals cannot start a whole component inside out
    rx = 0.0
    ry = 0.0
    rz = 0.0
    n_ref = 0
    here = cell_number(ci, cj, ck, dims, keys)
    if max_block < NO_BLOCK_LIMIT and block_points(here, ci, cj, ck, dims, keys, starts, rows) > max_block:
        return -1, -1, -1
    for r in range(n_blocks(here)):
        lo, hi = block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            q = order[s]
            dx = P[q, 0] - P[v, 0]
            dy = P[q, 1] - P[v, 1]
            dz = P[q, 2] - P[v, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > reach2:
                continue
            rx += N[q, 0]
            ry += N[q, 1]
            rz += N[q, 2]
            n_ref += 1
            if d2 <= r2 and q != v and n_near < near.shape[0]:
                near[n_near] = q
                n_near += 1
            # (another region's vertices are not looked at: their state belongs to its thread)
            if region >= 0 and owner[q] != region:
                foreign = True
                continue
            if q == v or vhead[q] != -1 or d2 == 0.0:
                continue
            if count < nb.shape[0]:
                # insertion into the distance-sorted neighbour list (ties by index)
                pos = count
                while pos > 0 and (nbd[pos - 1] > d2 or (nbd[pos - 1] == d2 and nb[pos - 1] > q)):
                    nb[pos] = nb[pos - 1]
                    nbd[pos] = nbd[pos - 1]
                    pos -= 1
                nb[pos] = q
                nbd[pos] = d2
                count += 1
    # no unit normal can agree with the neighbourhood better than its mean does: where the
    # normals scatter (vegetation, clutter) no seed is possible, and none is looked for
    if rx * rx + ry * ry + rz * rz <= (seed_agreement * n_ref) ** 2:
        if region >= 0 and not foreign:
            seed_blocked[v] = 2
        return -1, -1, -1
    # a seed lies among the nearest neighbours: farther pairs only cost empty-ball tests
    count = min(count, SEED_NEIGHBOURS)
    for x in range(count):
        for y in range(x + 1, count):
            u = nb[x]
            w = nb[y]
            ok, cx, cy, cz, nx, ny, nz = ball_center(P, v, np.int32(u), np.int32(w), radius, 1.0)
            if not ok:
                continue
            fits = True
            sx = N[v, 0] + N[u, 0] + N[w, 0]
            sy = N[v, 1] + N[u, 1] + N[w, 1]
            sz = N[v, 2] + N[u, 2] + N[w, 2]
            if nx * sx + ny * sy + nz * sz < 0.0:
                u, w = w, u
                ok, cx, cy, cz, nx, ny, nz = ball_center(P, v, np.int32(u), np.int32(w), radius, 1.0)
            if (
                nx * rx + ny * ry + nz * rz <= seed_agreement * n_ref
                or nx * N[v, 0] + ny * N[v, 1] + nz * N[v, 2] <= 0.0
                or nx * N[u, 0] + ny * N[u, 1] + nz * N[u, 2] <= 0.0
                or nx * N[w, 0] + ny * N[w, 1] + nz * N[w, 2] <= 0.0
            ):
                continue
            if holds_one_of(P, cx, cy, cz, radius, near, n_near, u, w, margin):
                continue  # (the same answer as the full test below, found sooner)
            if ball_is_empty(P, cx, cy, cz, radius, v, u, w, origin, cell, dims, keys, starts, rows, order, margin):
                return v, u, w
    if fits and not foreign:
        seed_blocked[v] = 1
    elif region >= 0 and not foreign:
        seed_blocked[v] = 2
    return -1, -1, -1


@numba.njit(**JIT_HELPER)
def _room(ev, counters):
    """Edge slots left: never used, or released."""
    return ev.shape[0] - counters[1] + counters[7]


@numba.njit(**JIT_KERNEL)
def run_pass(
    P,
    N,
    radius,
    origin,
    cell,
    dims,
    keys,
    starts,
    rows,
    order,
    faces,
    ev,
    eopp,
    eopp2,
    enf,
    enext,
    vhead,
    counters,
    queue,
    inq,
    stamp,
    owner,
    region,
    rotate,
    fold_cos,
    eps,
    margin,
    max_neighbors,
    max_block,
    seed_blocked,
    deferred,
    touched,
):
    """One pass at one ball radius: pivot every queued front edge, then seed new components
    (the caller queues the front first, :func:`queue_front`).

    With ``region`` >= 0, only the vertices it owns (``owner[v] == region``) get faces: an
    edge with an end it does not own, or whose ball first touches another region's point,
    stays on the front (``deferred``) for a later pass over all points. Runs without the
    GIL, so regions (disjoint owned sets, each with its own front) can be pivoted by
    parallel threads.
    An edge whose ball (either side) touched a point but made no face there is flagged in
    ``touched``: the next ball skips it (:func:`~hybrid_mesher.pivot.fronts.queue_front`).
    Returns (triangles added, seeds, status) with status 1 when the capacity ran out before
    the next step: the caller grows the arrays and calls again, which goes on exactly where
    this call stopped."""
    start_faces = counters[0]
    n_seeds = 0
    nb = np.empty(max_neighbors, dtype=np.int64)
    nbd = np.empty(max_neighbors, dtype=np.float64)
    near = np.empty(max_neighbors, dtype=np.int64)
    while True:
        while counters[3] > 0:
            if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 2:
                return counters[0] - start_faces, n_seeds, 1
            e = queue[counters[2]]
            counters[2] = (counters[2] + 1) % queue.shape[0]
            counters[3] -= 1
            inq[e] = False
            if enf[e] != 1:
                if enf[e] == 2 and not (
                    on_front(vhead, ev, enext, enf, np.int64(ev[e, 0])) or on_front(vhead, ev, enext, enf, np.int64(ev[e, 1]))
                ):
                    release_edge(e, ev, enf, enext, vhead, counters)  # (kept while queued)
                continue
            a = ev[e, 0]
            b = ev[e, 1]
            if region >= 0 and (owner[a] != region or owner[b] != region):
                deferred[e] = 1  # (an edge at the seam of later passes' regions)
                continue
            touched[e] = 0
            k = pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, 1.0, np.int64(3), fold_cos, eps, max_block)
            if k >= 0 and region >= 0 and owner[k] != region:
                deferred[e] = 1
                continue  # another region's point: the pass over all points decides
            contact = k == BLOCKED
            if k < 0 and rotate:
                k = pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, -1.0, np.int64(2), fold_cos, eps, max_block)
                if k >= 0 and region >= 0 and owner[k] != region:
                    deferred[e] = 1
                    continue
                contact = contact or k == BLOCKED
            if k < 0 or not face_allowed(P, N, np.int64(b), np.int64(a), np.int64(k), vhead, ev, eopp, eopp2, enext, enf):
                contact = contact or k >= 0
                k = close_ear(P, N, e, radius, ev, eopp, eopp2, enf, enext, vhead, fold_cos)
                if k < 0:
                    if contact:
                        touched[e] = 1  # (no larger ball for it: see queue_front)
                    continue
                if region >= 0 and owner[k] != region:
                    deferred[e] = 1  # (a front neighbour at a seam)
                    continue
            add_face(
                np.int64(b), np.int64(a), np.int64(k), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp, np.bool_(True)
            )
        # the front is exhausted: look for a seed among the unused points (grid order keeps
        # consecutive seeds close together)
        found = False
        while counters[5] < order.shape[0]:
            v = order[counters[5]]
            if (region < 0 or owner[v] == region) and vhead[v] == -1:
                s0, s1, s2 = _find_seed(
                    P, N, v, radius, vhead, origin, cell, dims, keys, starts, rows, order, margin, 0.3, nb, nbd, near, owner, region,
                    max_block, seed_blocked,
                )
                if s0 >= 0:
                    if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 3:
                        return counters[0] - start_faces, n_seeds, 1
                    add_face(
                        np.int64(s0), np.int64(s1), np.int64(s2), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp,
                        np.bool_(True),
                    )
                    n_seeds += 1
                    found = True
                    break
            counters[5] += 1
        if not found:
            break
    return counters[0] - start_faces, n_seeds, 0


@numba.njit(**JIT_KERNEL)
def load_faces(init, start, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp):
    """Enter faces ``init[start:]`` into the edge structure. Returns the number of faces
    entered so far: less than ``len(init)`` when the capacity ran out (grow, call again)."""
    for f in range(start, init.shape[0]):
        if counters[0] + 1 > faces.shape[0] or _room(ev, counters) < 3:
            return f
        # nothing is released while loading: given faces may close a vertex and reopen it
        add_face(
            np.int64(init[f, 0]), np.int64(init[f, 1]), np.int64(init[f, 2]), faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp,
            np.bool_(False),
        )
    # initial faces are given; their edges get pivoted at the start of each pass instead
    counters[2] = 0
    counters[3] = 0
    inq[:] = False
    for v in range(vhead.shape[0]):
        if vhead[v] >= 0 and not on_front(vhead, ev, enext, enf, v):
            release_vertex(v, ev, enf, enext, vhead, counters, inq)
    return init.shape[0]
