"""The ball in compiled code: its centre on a triangle, the pivot of an edge to the first
point it touches, the tests a new face must pass, and ears closed at once."""

from __future__ import annotations

import math

import numba
import numpy as np

from ..geometry import cross, in_plane, point_offset, triangle_edges
from ..kernels import JIT_HELPER
from .edges import find_edge, on_front
from .grid import NO_BLOCK_LIMIT, block_points, block_range, cell_number, cell_of, n_blocks

#: what :func:`pivot_edge` returns when the first point its ball touches has a normal that
#: disagrees (-1: the ball touches no point)
BLOCKED = -2


@numba.njit(**JIT_HELPER)
def _circumcenter(P, i, j, k):
    """Circumcenter, squared circumradius and unnormalised normal (pj-pi)x(pk-pi)."""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, np.int64(i), np.int64(j), np.int64(k))
    n2 = nx * nx + ny * ny + nz * nz
    a2 = ax * ax + ay * ay + az * az
    b2 = bx * bx + by * by + bz * bz
    if n2 <= 1e-24 * a2 * b2 or n2 == 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    # ((|a|^2 b - |b|^2 a) x (a x b)) / (2 |a x b|^2)
    wx = a2 * bx - b2 * ax
    wy = a2 * by - b2 * ay
    wz = a2 * bz - b2 * az
    cx = (wy * nz - wz * ny) / (2.0 * n2)
    cy = (wz * nx - wx * nz) / (2.0 * n2)
    cz = (wx * ny - wy * nx) / (2.0 * n2)
    r2 = cx * cx + cy * cy + cz * cz
    return True, P[i, 0] + cx, P[i, 1] + cy, P[i, 2] + cz, r2, nx, ny, nz


@numba.njit(**JIT_HELPER)
def ball_center(P, i, j, k, radius, side):
    """Center of the ball of ``radius`` through points i, j, k on the ``side`` (+1/-1) of
    the oriented normal (pj-pi)x(pk-pi). Returns ok, center, unit normal."""
    ok, cx, cy, cz, r2, nx, ny, nz = _circumcenter(P, np.int64(i), np.int64(j), np.int64(k))
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    h2 = radius * radius - r2
    if h2 < 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx /= nl
    ny /= nl
    nz /= nl
    h = side * math.sqrt(h2)
    return True, cx + h * nx, cy + h * ny, cz + h * nz, nx, ny, nz


@numba.njit(**JIT_HELPER)
def _inside_wedge(P, v, p, q, dx, dy, dz):
    """Does direction d from v point into triangle (v, p, q) (strictly, near its plane)?"""
    ax, ay, az, bx, by, bz, nx, ny, nz = triangle_edges(P, np.int64(v), np.int64(p), np.int64(q))
    # a x d and d x b must both point along the face normal
    s1 = nx * (ay * dz - az * dy) + ny * (az * dx - ax * dz) + nz * (ax * dy - ay * dx)
    s2 = nx * (dy * bz - dz * by) + ny * (dz * bx - dx * bz) + nz * (dx * by - dy * bx)
    if s1 <= 0.0 or s2 <= 0.0:
        return False
    # only directions close to the face's plane overlap it; steep ones pass above or below
    nl2 = nx * nx + ny * ny + nz * nz
    d2 = dx * dx + dy * dy + dz * dz
    h = nx * dx + ny * dy + nz * dz
    return h * h < 0.5 * nl2 * d2


@numba.njit(**JIT_HELPER)
def _sector_free(P, v, w, vhead, ev, eopp, eopp2, enf, enext):
    """True when the new edge v-w does not run into any face around v."""
    dx = P[w, 0] - P[v, 0]
    dy = P[w, 1] - P[v, 1]
    dz = P[w, 2] - P[v, 2]
    e = vhead[v]
    while e >= 0:
        s = 0 if ev[e, 0] == v else 1
        # faces (ev0, ev1, eopp) and (ev1, ev0, eopp2), each seen from v as (v, p, q) CCW
        if s == 0:
            if _inside_wedge(P, v, ev[e, 1], eopp[e], dx, dy, dz):
                return False
            if enf[e] == 2 and _inside_wedge(P, v, eopp2[e], ev[e, 1], dx, dy, dz):
                return False
        else:
            if _inside_wedge(P, v, eopp[e], ev[e, 0], dx, dy, dz):
                return False
            if enf[e] == 2 and _inside_wedge(P, v, ev[e, 0], eopp2[e], dx, dy, dz):
                return False
        e = enext[e, s]
    return True


@numba.njit(**JIT_HELPER)
def _wedge_clear(P, N, v, p, q, vhead, ev, enext):
    """True when no edge at v runs into the new face's corner (v, p, q).

    The sector test on the new edges alone misses a new corner that swallows a whole old one
    (both new edges pass beside the old face while its edges lie inside the new corner).
    Directions are compared in v's tangent plane: the corner's own plane tilts wherever v or
    a neighbour lies off the surface by noise, and would show neighbours inside it that are not."""
    ax, ay, az, bx, by, bz, fx, fy, fz = triangle_edges(P, np.int64(v), np.int64(p), np.int64(q))
    nx = np.float64(N[v, 0])  # (float64 like the edges: one version of in_plane)
    ny = np.float64(N[v, 1])
    nz = np.float64(N[v, 2])
    if nx * fx + ny * fy + nz * fz < 0.0:  # the face was made by the rotated ball
        nx = -nx
        ny = -ny
        nz = -nz
    # corner sides in the tangent plane; the corner is convex and turns a -> b around n
    ax, ay, az = in_plane(ax, ay, az, nx, ny, nz)
    bx, by, bz = in_plane(bx, by, bz, nx, ny, nz)
    cx, cy, cz = cross(ax, ay, az, bx, by, bz)
    if nx * cx + ny * cy + nz * cz <= 0.0:
        return True  # corner degenerate or reflex in projection: nothing to compare
    e = vhead[v]
    while e >= 0:
        s = 0 if ev[e, 0] == v else 1
        w = ev[e, 1 - s]
        if w != p and w != q:
            dx = P[w, 0] - P[v, 0]
            dy = P[w, 1] - P[v, 1]
            dz = P[w, 2] - P[v, 2]
            h = dx * nx + dy * ny + dz * nz
            d2 = dx * dx + dy * dy + dz * dz
            if h * h < 0.5 * d2:  # steep edges pass above or below
                dx -= h * nx
                dy -= h * ny
                dz -= h * nz
                s1 = nx * (ay * dz - az * dy) + ny * (az * dx - ax * dz) + nz * (ax * dy - ay * dx)
                s2 = nx * (dy * bz - dz * by) + ny * (dz * bx - dx * bz) + nz * (dx * by - dy * bx)
                if s1 > 0.0 and s2 > 0.0:
                    return False
        e = enext[e, s]
    return True


@numba.njit(**JIT_HELPER)
def face_allowed(P, N, a, b, k, vhead, ev, eopp, eopp2, enext, enf):
    """Can triangle (a, b, k) be added without breaking edge-manifoldness or orientation,
    and without overlapping the faces around its vertices?

    It contains the directed edges a->b, b->k, k->a; any of them that already exists must be
    a front edge directed the other way (so the new face glues onto it). Each edge it adds
    must leave both its vertices through a free sector."""
    if vhead[k] != -1 and not on_front(vhead, ev, enext, enf, k):  # closed
        return False
    for t in range(3):
        u = a if t == 0 else (b if t == 1 else k)
        w = b if t == 0 else (k if t == 1 else a)
        e = find_edge(vhead, ev, enext, u, w)
        if e >= 0:
            if enf[e] != 1 or ev[e, 0] != w:
                return False
        elif vhead[u] >= 0 and vhead[w] >= 0:
            if not _sector_free(P, u, w, vhead, ev, eopp, eopp2, enf, enext):
                return False
            if not _sector_free(P, w, u, vhead, ev, eopp, eopp2, enf, enext):
                return False
        elif vhead[u] >= 0:
            if not _sector_free(P, u, w, vhead, ev, eopp, eopp2, enf, enext):
                return False
        elif vhead[w] >= 0:
            if not _sector_free(P, w, u, vhead, ev, eopp, eopp2, enf, enext):
                return False
    if vhead[a] >= 0 and not _wedge_clear(P, N, a, b, k, vhead, ev, enext):
        return False
    if vhead[b] >= 0 and not _wedge_clear(P, N, b, k, a, vhead, ev, enext):
        return False
    if vhead[k] >= 0 and not _wedge_clear(P, N, k, a, b, vhead, ev, enext):
        return False
    return True


@numba.njit(**JIT_HELPER)
def _turn(y, x, eps):
    """How far the ball turns to reach direction (x, y), as a number in [0, 4) growing with
    the angle over [0, 2 pi) (a "diamond angle": a division instead of an arc tangent; only
    the order of the candidates matters). Angles within ``eps`` below zero count as zero."""
    if y >= 0.0:
        if x >= 0.0:
            return 0.0 if y == 0.0 else y / (x + y)
        return 1.0 + (-x) / (y - x)
    if x > 0.0 and -y <= eps * x:
        return 0.0  # just behind the start: numerically the start
    if x <= 0.0:
        return 2.0 + (-y) / (-x - y)
    return 3.0 + x / (x - y)


@numba.njit(**JIT_HELPER)
def pivot_edge(P, N, e, radius, ev, eopp, origin, cell, dims, keys, starts, rows, order, side, min_agree, fold_cos, eps, max_block):
    """Pivot the ball around front edge e; return the first point it hits (-1: none; BLOCKED:
    one whose normals disagree).

    The edge a->b belongs to face (a, b, c); the new face is (b, a, k). With side=+1 the
    ball is on the normal side; with side=-1 it rests on the other side and rolls the
    opposite way (the "rotated" ball). The first point hit is taken only when at least
    ``min_agree`` of the new triangle's three vertex normals face its side: all three for
    the normal-side ball; two for the rotated one, which thus bridges a flipped normal but
    does not creep on along the far sheet of a thin part (whose normals all face away)."""
    a = ev[e, 0]
    b = ev[e, 1]
    c = eopp[e]
    ok, c0x, c0y, c0z, n0x, n0y, n0z = ball_center(P, a, b, c, radius, side)
    if not ok:
        return -1
    mx = 0.5 * (P[a, 0] + P[b, 0])
    my = 0.5 * (P[a, 1] + P[b, 1])
    mz = 0.5 * (P[a, 2] + P[b, 2])
    ux = P[b, 0] - P[a, 0]
    uy = P[b, 1] - P[a, 1]
    uz = P[b, 2] - P[a, 2]
    ul = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux = side * ux / ul
    uy = side * uy / ul
    uz = side * uz / ul
    v0x = c0x - mx
    v0y = c0y - my
    v0z = c0z - mz
    reach2 = 4.0 * radius * radius
    # the ball's centre runs on a circle of radius h0 around the edge: only points within
    # one radius of that circle can be touched (a cheap test before the exact one)
    h0sq = v0x * v0x + v0y * v0y + v0z * v0z
    r2_loose = radius * radius * (1.0 + 1e-6)
    ci, cj, ck = cell_of(mx, my, mz, origin, cell)
    best = -1
    best_angle = 1e300
    best_agrees = False
    here = cell_number(ci, cj, ck, dims, keys)
    if max_block < NO_BLOCK_LIMIT and block_points(here, ci, cj, ck, dims, keys, starts, rows) > max_block:
        return -1  # the ball is far larger than the spacing here: it is not needed here
    for r in range(n_blocks(here)):
        lo, hi = block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            k = order[s]
            if k == a or k == b or k == c:
                continue
            dx, dy, dz, d2 = point_offset(P, k, mx, my, mz)
            if d2 > reach2:
                continue
            # distance to the circle <= r  <=>  d2 + h0^2 - r^2 <= 2 h0 |w|, with w the
            # part of (k - m) across the edge
            t = dx * ux + dy * uy + dz * uz
            lhs = d2 + h0sq - r2_loose
            if lhs > 0.0 and lhs * lhs > 4.0 * h0sq * (d2 - t * t):
                continue
            ok, c1x, c1y, c1z, n1x, n1y, n1z = ball_center(P, b, a, k, radius, side)
            if not ok:
                continue
            # never fold back onto the face we pivot from
            if n1x * n0x + n1y * n0y + n1z * n0z < fold_cos:
                continue
            v1x = c1x - mx
            v1y = c1y - my
            v1z = c1z - mz
            sin_t = ux * (v0y * v1z - v0z * v1y) + uy * (v0z * v1x - v0x * v1z) + uz * (v0x * v1y - v0y * v1x)
            cos_t = v0x * v1x + v0y * v1y + v0z * v1z
            angle = _turn(sin_t, cos_t, eps)
            if angle < best_angle or (angle == best_angle and k < best):
                best_angle = angle
                best = k
                # how many of the three vertex normals face the new triangle's side
                # (only the first point hit counts, so only it is looked at)
                agree = (
                    (n1x * N[k, 0] + n1y * N[k, 1] + n1z * N[k, 2] > 0.0)
                    + (n1x * N[a, 0] + n1y * N[a, 1] + n1z * N[a, 2] > 0.0)
                    + (n1x * N[b, 0] + n1y * N[b, 1] + n1z * N[b, 2] > 0.0)
                )
                best_agrees = agree >= min_agree
    # the first point the ball touches decides; if its normal disagrees the ball is blocked
    if best >= 0 and not best_agrees:
        return BLOCKED
    return best


@numba.njit(**JIT_HELPER)
def close_ear(P, N, e, radius, ev, eopp, eopp2, enf, enext, vhead, fold_cos):
    """Close the front at edge e = a->b with a neighbouring front vertex.

    Candidates are x with a front edge b->x and y with a front edge y->a: the triangle
    (b, a, x) or (b, a, y) then glues onto two front edges at once. It is taken when a ball
    of ``radius`` fits through it, its normal agrees with the vertex normals and it does not
    fold back onto the faces it joins. Returns the chosen vertex or -1."""
    a = ev[e, 0]
    b = ev[e, 1]
    c = eopp[e]
    ok, _, _, _, n0x, n0y, n0z = ball_center(P, a, b, c, radius, 1.0)
    if not ok:
        return -1
    best = -1
    best_r2 = 1e300
    for end in range(2):
        v = b if end == 0 else a
        f = vhead[v]
        while f >= 0:
            side = 0 if ev[f, 0] == v else 1
            nxt = enext[f, side]
            # b->x leaves b (side 0); y->a enters a (side 1)
            if f != e and enf[f] == 1 and side == end:
                k = ev[f, 1] if end == 0 else ev[f, 0]
                ok, _, _, _, r2, nx, ny, nz = _circumcenter(P, np.int64(b), np.int64(a), np.int64(k))
                # a triangular hole (all three edges on the front) closes whatever its size
                closes = (
                    find_edge(vhead, ev, enext, np.int64(k), np.int64(a))
                    if end == 0
                    else find_edge(vhead, ev, enext, np.int64(b), np.int64(k))
                ) >= 0
                if ok and (r2 <= radius * radius or closes) and (r2 < best_r2 or (r2 == best_r2 and k < best)):
                    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
                    nx /= nl
                    ny /= nl
                    nz /= nl
                    sx = N[a, 0] + N[b, 0] + N[k, 0]
                    sy = N[a, 1] + N[b, 1] + N[k, 1]
                    sz = N[a, 2] + N[b, 2] + N[k, 2]
                    # the face on the other glued edge must not fold either
                    g = eopp[f]
                    ok2, _, _, _, _, gx, gy, gz = _circumcenter(P, np.int64(ev[f, 0]), np.int64(ev[f, 1]), np.int64(g))
                    if ok2:
                        gl = math.sqrt(gx * gx + gy * gy + gz * gz)
                        fold2 = (nx * gx + ny * gy + nz * gz) / gl
                    else:
                        fold2 = 1.0
                    if (
                        nx * sx + ny * sy + nz * sz > 0.0
                        and nx * n0x + ny * n0y + nz * n0z >= fold_cos
                        and fold2 >= fold_cos
                        and face_allowed(P, N, np.int64(b), np.int64(a), np.int64(k), vhead, ev, eopp, eopp2, enext, enf)
                    ):
                        best = k
                        best_r2 = r2
            f = nxt
    return best


@numba.njit(**JIT_HELPER)
def ball_is_empty(P, cx, cy, cz, radius, i, j, k, origin, cell, dims, keys, starts, rows, order, margin):
    lim = (radius * (1.0 - margin)) ** 2
    ci, cj, ck = cell_of(cx, cy, cz, origin, cell)
    here = cell_number(ci, cj, ck, dims, keys)
    for r in range(n_blocks(here)):
        lo, hi = block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        for s in range(lo, hi):
            q = order[s]
            if point_offset(P, q, cx, cy, cz)[3] < lim and q != i and q != j and q != k:
                return False
    return True


@numba.njit(**JIT_HELPER)
def holds_one_of(P, cx, cy, cz, radius, near, n_near, u, w, margin):
    """Whether the ball (centre c, ``radius``) holds one of ``near[:n_near]`` other than u, w.
    A ball resting on a vertex holds its nearest neighbours first: testing them before the
    whole grid block settles most blocked seed balls in a few steps."""
    lim = (radius * (1.0 - margin)) ** 2
    for t in range(n_near):
        q = near[t]
        if q == u or q == w:
            continue
        dx = P[q, 0] - cx
        dy = P[q, 1] - cy
        dz = P[q, 2] - cz
        if dx * dx + dy * dy + dz * dz < lim:
            return True
    return False
