"""A front split into regions' fronts for a pass pivoted by parallel threads, and joined
again after it.

Each vertex's edges form one linked list (``vhead``, ``enext``) in one front, so a thread
may only touch vertices whose lists lie whole in its front, and whose neighbours' lists
do too (closing a vertex reads and unlinks its neighbours'). The points are cut into
ranges of the cell-sorted order; an edge between two ranges puts its end in the lower one
on the seam, and the seam vertices' edges are set aside for the pass over all points. The
vertices up to two edges from the seam belong to no region (their lists are partial or
next to partial ones): an edge at them is left to that pass too. Every other vertex
belongs to the region of its range, with all its edges in that region's front."""

from __future__ import annotations

import numba
import numpy as np

from ..kernels import JIT_KERNEL
from ..stats import return_free_pages
from .fronts import CARRIED_ARRAYS, Front

#: edge arrays moved between fronts, besides the end points ``ev`` (the vertices' lists,
#: ``enext``, are linked anew)
_FIELDS = tuple(name for name, _ in CARRIED_ARRAYS if name not in ("ev", "enext"))


def _live_edges(front: Front) -> np.ndarray:
    """Slots of the front's edges (front or interior), oldest first."""
    ne = int(front.counters[1])
    ids = np.flatnonzero(front.enf[:ne] != 0)
    return ids[np.argsort(front.stamp[ids], kind="stable")]


def _take(front: Front, ids: np.ndarray) -> dict[str, np.ndarray]:
    taken = {name: getattr(front, name)[ids] for name in _FIELDS}
    taken["ev"] = front.ev[ids]
    return taken


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {name: np.concatenate([p[name] for p in parts]) for name in _FIELDS + ("ev",)}


@numba.njit(**JIT_KERNEL)
def _link(ev, m, enext, vhead):
    """Link edges ``ev[:m]`` into their vertices' lists, newest first as the pass adds them
    (the ``vhead`` of their vertices are -1 before)."""
    for e in range(m):
        for s in range(2):
            v = ev[e, s]
            enext[e, s] = vhead[v]
            vhead[v] = e


def front_of_edges(vhead: np.ndarray, seed_blocked: np.ndarray, faces: np.ndarray, edges: dict[str, np.ndarray], spare: int) -> Front:
    """A front holding ``edges`` (oldest first) with room for ``spare`` more, its vertices'
    lists linked anew and their ``vhead`` set."""
    m = len(edges["ev"])
    front = Front(vhead, seed_blocked, faces, m + spare)
    front.grow(m)  # (when the capacity given is too small)
    front.ev[:m] = edges["ev"]
    for name in _FIELDS:
        getattr(front, name)[:m] = edges[name]
    front.stamp[:m] = np.arange(m)
    front.counters[1] = front.counters[6] = m
    if m:
        vhead[front.ev[:m].ravel()] = -1
        _link(front.ev, m, front.enext, vhead)
    return front


def split_front(front: Front, cuts: np.ndarray, n_regions: int):
    """The edges of ``front`` shared out: (regions' fronts, the seam's edges, owner).

    ``cuts`` (n_regions - 1,) are the first sorted point numbers of regions 1, 2, ...;
    ``owner`` (n,) int8 gives each point its region, -1 for none. The regions' fronts
    get faces arrays of their own (they grow as needed)."""
    vhead = front.vhead
    n = len(vhead)
    ids = _live_edges(front)
    ev = front.ev[ids]
    region = np.zeros(n, np.int8)
    for cut in cuts:
        region[cut:] += 1
    r0, r1 = region[ev[:, 0]], region[ev[:, 1]]
    seam = np.zeros(n, np.bool_)
    seam[np.where(r0 < r1, ev[:, 0], ev[:, 1])[r0 != r1]] = True
    set_aside = seam[ev[:, 0]] | seam[ev[:, 1]]
    near = seam.copy()
    for _ in range(2):  # the vertices within two edges of the seam
        touch = near[ev[:, 0]] | near[ev[:, 1]]
        near[ev[touch].ravel()] = True
    owner = np.where(near, np.int8(-1), region)
    del near, seam, region
    picks = [ids[set_aside]] + [ids[~set_aside & (r0 == r)] for r in range(n_regions)]
    del ids, ev, r0, r1, set_aside
    aside, *taken = _take_all(front, picks)
    # the pass over all points pivots the set-aside front edges: no region does
    aside["deferred"][:] = aside["enf"] == 1
    fronts = []
    for r in range(n_regions):
        mine, taken[r] = taken[r], None  # (each region's copies go once its front holds them)
        mine["deferred"][:] = 0
        m = len(mine["ev"])
        fronts.append(front_of_edges(vhead, front.seed_blocked, np.empty((m // 4 + 1024, 3), np.int32), mine, m // 8 + 1024))
        del mine
    return fronts, aside, owner


def _take_all(front: Front, picks: list[np.ndarray]) -> list[dict[str, np.ndarray]]:
    """The edges ``picks`` (slot lists) of ``front``, each kind of array taken for all of
    them and then let go (the arrays not taken go first): the split's copies are never
    held beside the whole front, nor the regions' fronts beside it."""
    for name in ("enext", "queue", "inq", "stamp"):
        setattr(front, name, None)
    taken: list[dict[str, np.ndarray]] = [{} for _ in picks]
    for name in ("ev",) + _FIELDS:
        arr = getattr(front, name)
        setattr(front, name, None)
        for t, pick in zip(taken, picks):
            t[name] = arr[pick]
        del arr
    return_free_pages()
    return taken


def join_fronts(fronts: list[Front], aside: dict[str, np.ndarray], faces: np.ndarray) -> Front:
    """One front holding the seam's edges set aside and the live edges of the regions'
    fronts (in that order, each oldest first), none of their faces; ``faces`` its room."""
    vhead, seed_blocked = fronts[0].vhead, fronts[0].seed_blocked
    parts = [aside]
    for f in fronts:
        parts.append(_take(f, _live_edges(f)))
        f.release_edges()  # (each region's edges go as they are taken)
    edges = _concat(parts)
    del parts
    return_free_pages()
    had = vhead >= 0  # (a vertex whose edges were all released is -2 already)
    total = len(edges["ev"])
    merged = front_of_edges(vhead, seed_blocked, faces, edges, total // 8 + 1024)
    linked = np.zeros(len(vhead), np.bool_)
    linked[edges["ev"].ravel()] = True
    vhead[had & ~linked] = -2
    return merged
