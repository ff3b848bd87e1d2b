"""The front's edge list in compiled code: each vertex's linked list of edges, edges created,
released and queued, and faces added (arrays as in :mod:`hybrid_mesher.pivot`)."""

from __future__ import annotations

import numba
import numpy as np

from ..kernels import JIT_HELPER

@numba.njit(**JIT_HELPER)
def find_edge(vhead, ev, enext, a, b):
    e = vhead[a]
    while e >= 0:
        if ev[e, 0] == a:
            if ev[e, 1] == b:
                return e
            e = enext[e, 0]
        else:
            if ev[e, 0] == b:
                return e
            e = enext[e, 1]
    return -1


@numba.njit(**JIT_HELPER)
def on_front(vhead, ev, enext, enf, v):
    """True when vertex v has an incident edge used by only one face."""
    e = vhead[v]
    while e >= 0:
        if enf[e] == 1:
            return True
        e = enext[e, 0] if ev[e, 0] == v else enext[e, 1]
    return False


@numba.njit(**JIT_HELPER)
def _new_edge(a, b, opp, ev, eopp, eopp2, enf, enext, vhead, counters, stamp):
    e = counters[4]
    if e >= 0:  # a released slot
        counters[4] = enext[e, 0]
        counters[7] -= 1
    else:
        e = counters[1]
        counters[1] += 1
    ev[e, 0] = a
    ev[e, 1] = b
    eopp[e] = opp
    eopp2[e] = -1
    enf[e] = 1
    stamp[e] = counters[6]
    counters[6] += 1
    enext[e, 0] = max(vhead[a], -1)
    vhead[a] = e
    enext[e, 1] = max(vhead[b], -1)
    vhead[b] = e
    return e


@numba.njit(**JIT_HELPER)
def _push(queue, inq, counters, e):
    if inq[e]:
        return
    cap = queue.shape[0]
    queue[(counters[2] + counters[3]) % cap] = e
    counters[3] += 1
    inq[e] = True


@numba.njit(**JIT_HELPER)
def _unlink(v, e, ev, enext, vhead):
    """Take edge e out of vertex v's list (v is closed: an empty list becomes -2)."""
    prev = -1
    f = vhead[v]
    while f != e:
        prev = f
        f = enext[f, 0] if ev[f, 0] == v else enext[f, 1]
    nxt = enext[e, 0] if ev[e, 0] == v else enext[e, 1]
    if prev < 0:
        vhead[v] = nxt if nxt >= 0 else -2
    elif ev[prev, 0] == v:
        enext[prev, 0] = nxt
    else:
        enext[prev, 1] = nxt


@numba.njit(**JIT_HELPER)
def release_edge(e, ev, enf, enext, vhead, counters):
    """Free the slot of an interior edge between two closed vertices."""
    _unlink(ev[e, 0], e, ev, enext, vhead)
    _unlink(ev[e, 1], e, ev, enext, vhead)
    enf[e] = 0
    enext[e, 0] = counters[4]
    counters[4] = e
    counters[7] += 1


@numba.njit(**JIT_HELPER)
def release_vertex(u, ev, enf, enext, vhead, counters, inq):
    """Vertex u has no front edge left, so no face will ever be added at it: free its edges
    whose other end is closed too (no test looks at edges between closed vertices).
    Edges still queued are freed when they come off the queue."""
    e = vhead[u]
    while e >= 0:
        s = 0 if ev[e, 0] == u else 1
        nxt = enext[e, s]
        if not inq[e] and not on_front(vhead, ev, enext, enf, np.int64(ev[e, 1 - s])):
            release_edge(e, ev, enf, enext, vhead, counters)
        e = nxt


@numba.njit(**JIT_HELPER)
def add_face(a, b, c, faces, ev, eopp, eopp2, enf, enext, vhead, counters, queue, inq, stamp, release):
    """Append triangle (a, b, c); glue to existing front edges, create the others; with
    ``release``, free the edges around vertices it closes."""
    f = counters[0]
    faces[f, 0] = a
    faces[f, 1] = b
    faces[f, 2] = c
    counters[0] += 1
    for t in range(3):
        u = a if t == 0 else (b if t == 1 else c)
        w = b if t == 0 else (c if t == 1 else a)
        o = c if t == 0 else (a if t == 1 else b)
        e = find_edge(vhead, ev, enext, u, w)
        if e >= 0:
            enf[e] = 2
            eopp2[e] = o
        else:
            e = _new_edge(u, w, o, ev, eopp, eopp2, enf, enext, vhead, counters, stamp)
            _push(queue, inq, counters, e)
    if release:
        for t in range(3):
            u = a if t == 0 else (b if t == 1 else c)
            if not on_front(vhead, ev, enext, enf, u):
                release_vertex(u, ev, enf, enext, vhead, counters, inq)
