"""The Python side of one pivoting front: its arrays (growable), one pass on it, and the
regions' fronts merged into one."""

from __future__ import annotations

import numpy as np

from ..config import TOLERANCES
from ..stats import return_free_pages
from .grid import NO_BLOCK_LIMIT, Grid
from .passes import load_faces, run_pass

def stamp_dtype(n_points: int) -> type:
    """The edge stamps' integer type for a cloud of ``n_points``: int32 (4 bytes an edge
    slot less) while a front's edge creations, a few per face, stay far below 2**31."""
    return np.int32 if n_points < 1 << 27 else np.int64


#: a front's arrays of one entry per edge slot, and the fill of the slots not in use (None:
#: left undefined); the ring buffer ``queue`` is apart (a grown one starts over at 0)
EDGE_ARRAYS = (("ev", None), ("eopp", None), ("eopp2", -1), ("enf", 0), ("enext", None), ("inq", False), ("stamp", None),
               ("deferred", 0), ("touched", 0))
#: those :func:`merge_fronts` carries over (the queue flags restart, the stamps are made anew)
CARRIED_ARRAYS = tuple((name, fill) for name, fill in EDGE_ARRAYS if name not in ("inq", "stamp"))


class Front:
    """Kernel state of one pivoting front (shapes as in :mod:`hybrid_mesher.pivot`), growable.

    ``vhead (n,) int32`` is shared by all fronts of a cloud: -1 for an unused vertex, -2 for
    a closed one whose edges were all released, else its first edge (in the front owning
    the vertex). ``counters (8,) int64``: faces, edge slots used, queue head, queue length,
    first released slot (-1: none), seed cursor, next edge stamp, released slots. Edge
    stamps count creations, so that front edges are revisited oldest first whatever slot
    they took."""

    def __init__(self, vhead: np.ndarray, seed_blocked: np.ndarray, faces: np.ndarray, edge_cap: int) -> None:
        self.faces = faces  # (cap, 3) int32, usually a part of the cloud's output buffer
        self.ev = np.empty((edge_cap, 2), np.int32)
        self.eopp = np.empty(edge_cap, np.int32)
        self.eopp2 = np.full(edge_cap, -1, np.int32)
        self.enf = np.zeros(edge_cap, np.int8)
        self.enext = np.empty((edge_cap, 2), np.int32)
        self.vhead = vhead
        self.seed_blocked = seed_blocked
        self.counters = np.zeros(8, np.int64)
        self.counters[4] = -1
        self.queue = np.empty(edge_cap, np.int32)
        self.inq = np.zeros(edge_cap, np.bool_)
        self.stamp = np.empty(edge_cap, stamp_dtype(len(vhead)))
        # 1 for an edge whose ball touched another region's point first
        self.deferred = np.zeros(edge_cap, np.int8)
        # 1 for a front edge whose ball touched a point but made no face there: the
        # sampling is not too sparse for that ball, and a larger one is not tried
        self.touched = np.zeros(edge_cap, np.int8)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (self.faces, self.ev, self.eopp, self.eopp2, self.enf, self.enext, self.vhead, self.counters, self.queue, self.inq, self.stamp)

    @property
    def n_faces(self) -> int:
        return int(self.counters[0])

    def grow(self, edges_needed: int = 4) -> None:
        """More room for faces and edges (whichever ran short), keeping the state."""
        c = self.counters
        nf, ne = int(c[0]), int(c[1])
        if nf + 3 > len(self.faces):
            faces = np.empty((len(self.faces) + len(self.faces) // 2 + 1024, 3), np.int32)
            faces[:nf] = self.faces[:nf]
            self.faces = faces
        if len(self.ev) - ne + int(c[7]) < edges_needed:
            # (by half: the old and the new arrays are held at once while copying)
            cap = max(len(self.ev) + len(self.ev) // 2 + 1024, ne + edges_needed)
            for name, fill in EDGE_ARRAYS:
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], old.dtype) if fill is None else np.full((cap,) + old.shape[1:], fill, old.dtype)
                new[:ne] = old[:ne]
                setattr(self, name, new)
            # the ring buffer starts over at 0
            head, size, old_cap = int(c[2]), int(c[3]), len(self.queue)
            queue = np.empty(cap, np.int32)
            queue[:size] = self.queue[(head + np.arange(size)) % old_cap]
            self.queue = queue
            c[2] = 0

    def release_edges(self) -> None:
        """Let go of the edge arrays (the faces stay: a caller may still hold them)."""
        for name, _ in EDGE_ARRAYS:
            setattr(self, name, None)
        self.queue = None

    def boundary_edges(self) -> int:
        return int(np.count_nonzero(self.enf[: self.counters[1]] == 1))

    def boundary_vertices(self) -> np.ndarray:
        """(k,) int32 sorted: the vertices of the front edges (edges of one face)."""
        ne = self.counters[1]
        return np.unique(self.ev[:ne][self.enf[:ne] == 1])


def queue_front(front: Front, only_deferred: bool = False) -> None:
    """Give every front edge where the last ball fell through (it touched no point) another
    chance with the next ball, oldest first: appended to the queue in order of creation (an
    edge queued already keeps its place), and the seed search starts over. (Here rather
    than in the kernel: numpy's sort, not a compiled one.)

    With ``only_deferred``, only the edges a region left to the pass over all points (their
    ball first touched another region's point): the others failed for reasons of their
    own, and the next ball tries them."""
    c = front.counters
    live = (front.enf[: c[1]] == 1) & (front.touched[: c[1]] == 0)
    if only_deferred:
        live &= front.deferred[: c[1]] != 0
    edges = np.flatnonzero(live)
    edges = edges[np.argsort(front.stamp[edges], kind="stable")]  # (stamps are distinct)
    edges = edges[~front.inq[edges]]
    front.queue[(c[2] + c[3] + np.arange(len(edges))) % len(front.queue)] = edges
    front.inq[edges] = True
    c[3] += len(edges)
    c[5] = 0


def front_pass(
    P, N, radius: float, grid: Grid, front: Front, rotate_ball: bool, max_neighbors: int, owner: np.ndarray, region: int,
    max_block: int = -1, only_deferred: bool = False,
):
    """One pivoting pass on a front, growing it as needed; returns (triangles added, seeds).

    With ``region`` >= 0, only the points ``owner`` (n,) int8 gives it get faces (a
    region's front); ``region`` -1 pivots over all points (``owner`` is not read).

    With ``max_block`` >= 0, an edge or seed whose 3 x 3 x 3 grid cells hold more points is
    left alone: there the spacing is much finer than this ball needs (or the points are
    volume clutter rather than a surface). With ``only_deferred``, only the front edges
    whose ball first touched another region's point are pivoted again (the pass over all
    points that follows the regions)."""
    if max_block < 0:
        max_block = NO_BLOCK_LIMIT
    added = seeds = 0
    queue_front(front, only_deferred)
    while True:
        a, s, status = run_pass(
            P,
            N,
            radius,
            grid.origin,
            grid.cell,
            grid.dims,
            grid.keys,
            grid.starts,
            grid.rows,
            grid.order,
            *front.arrays(),
            owner,
            np.int64(region),
            rotate_ball,
            -0.5,
            TOLERANCES.angle_epsilon,
            TOLERANCES.empty_ball_margin,
            max_neighbors,
            np.int64(max_block),
            front.seed_blocked,
            front.deferred,
            front.touched,
        )
        added, seeds = added + int(a), seeds + int(s)
        if not status:
            return added, seeds
        front.grow()


def load_front_faces(front: Front, faces: np.ndarray) -> None:
    """Enter given faces (vertex numbers of the sorted cloud) into a front."""
    done = 0
    while True:
        done = load_faces(faces, done, *front.arrays())
        if done == len(faces):
            return
        front.grow()


def face_capacity(n_points: int) -> int:
    """Faces room for a front over ``n_points`` points (a closed surface has 2 n - 4; more
    only around non-manifold vertices, and then the front grows)."""
    return int(2.05 * n_points) + 64


def edge_capacity(n_points: int) -> int:
    """Initial edge slots: released slots are reused, so about the front's neighbourhood."""
    return n_points // 32 + 1024


def region_edge_capacity(n_points: int) -> int:
    """Initial edge slots of a region's front: the inner edges of its front vertices stay
    until they close, so a region ends its pass with about half an edge per point (a
    random sample of a closed surface: 0.45), and a front made that large seldom grows."""
    return n_points // 2 + 1024


def merge_fronts(fronts: list[Front], ranges: list[tuple[int, int]], vhead: np.ndarray, faces: np.ndarray) -> Front:
    """One front holding the live edges of the regions' fronts (renumbered, oldest first,
    region by region) and none of their faces. ``fronts`` is emptied on the way.

    The merged arrays are made one at a time, each as the regions' arrays of that kind are
    freed: the regions' fronts and the merged one (each about 40 bytes an edge, most of
    them the inner edges of front vertices) are never all held at once."""
    seed_blocked = fronts[0].seed_blocked  # (shared by all fronts)
    kept: list[np.ndarray] = []  # per region: its kept edges, oldest first
    new_ids: list[np.ndarray] = []  # per region: merged number of each of its edge slots
    o = 0
    for f, (lo, hi) in zip(fronts, ranges):
        ne = int(f.counters[1])
        ids = np.flatnonzero(f.enf[:ne] != 0)
        ids = ids[np.argsort(f.stamp[ids], kind="stable")].astype(np.int32)
        new_id = np.full(ne, -1, np.int32)
        new_id[ids] = np.arange(o, o + len(ids), dtype=np.int32)
        head = vhead[lo:hi]
        vhead[lo:hi] = np.where(head >= 0, new_id[np.maximum(head, 0)], head)
        # (the queues are empty after a pass, and the merged front numbers its edges anew)
        f.queue = f.inq = f.stamp = None
        kept.append(ids)
        new_ids.append(new_id)
        o += len(ids)
    total = o
    return_free_pages()
    # the pass over all points that follows adds few edges beyond the live ones
    merged = Front(vhead, seed_blocked, faces, 0)
    cap = total + total // 8 + 1024
    for name, fill in CARRIED_ARRAYS:
        like = getattr(fronts[0], name)
        shape, dtype = (cap,) + like.shape[1:], like.dtype
        del like
        new = np.empty(shape, dtype) if fill is None else np.full(shape, fill, dtype)
        o = 0
        for r, ids in enumerate(kept):
            rows = getattr(fronts[r], name)[ids]
            setattr(fronts[r], name, None)  # (freed before the next region's is copied)
            if name == "enext":
                rows = np.where(rows >= 0, new_ids[r][np.maximum(rows, 0)], -1)
            new[o : o + len(ids)] = rows
            o += len(ids)
            del rows
        setattr(merged, name, new)
        del new
        return_free_pages()  # (the regions' arrays of this kind, before the next kind is made)
    fronts.clear()
    merged.queue = np.empty(cap, np.int32)
    merged.inq = np.zeros(cap, np.bool_)
    merged.stamp = np.empty(cap, stamp_dtype(len(vhead)))
    merged.stamp[:total] = np.arange(total)
    merged.counters[1] = merged.counters[6] = total
    return merged
