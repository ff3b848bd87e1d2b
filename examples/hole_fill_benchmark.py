"""Throughput of :func:`hybrid_mesher.holes.fill_holes` on a closed mesh with many small holes.

The mesh is the bumpy-sphere lattice of ``examples/clouds.py`` triangulated as the convex
hull of its directions (``scipy.spatial.ConvexHull`` of the points projected on the unit
sphere: a Delaunay triangulation of the sphere, closed and manifold, here oriented
outward). Small holes are then cut at random, well apart from each other:

* one face (a loop of 3 edges);
* the star of a vertex (the loop is its link, about 6 edges);
* the stars of the two ends of an edge (about 8 edges);
* the stars of a vertex and of its neighbours (about 12 to 18 edges).

A hole is kept only when its boundary is one simple loop of 3 to ``max_hole_edges``
edges and when no vertex of it or of the ring around it belongs to another hole. Only
the call ``fill_holes(points, normals, faces, max_hole_edges=24)`` is timed, after an
unmeasured call on a small mesh has compiled the kernels; the figure is loops filled
per second. Run as a script::

    python examples/hole_fill_benchmark.py --points 1m
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clouds  # noqa: E402

logger = logging.getLogger("hole_fill_benchmark")

RESULT_MARKER = "BENCH_RESULT "
#: hole kinds: how many rings of vertices are removed around the seed
KINDS = ("face", "vertex star", "edge stars", "two-ring")


def sphere_mesh(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ``n``-point bumpy sphere and a closed outward triangulation of it.

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        The exact outward normals.
    faces : (f, 3) int64
        Counter-clockwise seen from outside; every point is a vertex.
    """
    points, normals = clouds.bumpy_sphere_chunk(0, n, n, seed=seed)
    directions = points / np.linalg.norm(points, axis=1, keepdims=True)
    faces = ConvexHull(directions).simplices.astype(np.int64)
    a, b, c = (points[faces[:, i]] for i in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) < 0
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return points, normals, faces


def _adjacency(faces: np.ndarray, n: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Vertex adjacency with the diagonal (n, n) and vertex-to-face incidence (n, f), as 0/1 CSR."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    rows = np.concatenate([e[:, 0], e[:, 1], np.arange(n)])
    cols = np.concatenate([e[:, 1], e[:, 0], np.arange(n)])
    adj = sp.csr_matrix((np.ones(len(rows), np.int32), (rows, cols)), shape=(n, n))
    adj.data[:] = 1
    m = len(faces)
    inc = sp.csr_matrix(
        (np.ones(3 * m, np.int32), (faces.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m)
    )
    return adj, inc


def _indicator(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> sp.csr_matrix:
    out = sp.csr_matrix((np.ones(len(rows), np.int32), (rows, cols)), shape=shape)
    out.data[:] = 1
    return out


def _pattern(mat: sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the non-zeros, rows ascending."""
    coo = mat.tocoo()
    order = np.lexsort((coo.col, coo.row))
    return coo.row[order].astype(np.int64), coo.col[order].astype(np.int64)


def punch_holes(
    faces: np.ndarray, n: int, target: int, rng: np.random.Generator, *, max_edges: int = 24, rounds: int = 12
) -> tuple[np.ndarray, dict[str, int]]:
    """Remove faces so that about ``target`` separate small boundary loops appear.

    Parameters
    ----------
    faces : (f, 3) int64
        Closed, consistently oriented manifold mesh.
    n : int
        Number of vertices.
    target : int
        Holes wanted; drawing stops once reached or after ``rounds`` rounds.
    rng : numpy.random.Generator
    max_edges : int
        Largest loop kept.

    Returns
    -------
    removed : (f,) bool
        Faces to remove.
    kinds : dict
        Holes of each kind.
    """
    adj, inc = _adjacency(faces, n)
    inc_rows = inc.tocsr()
    removed = np.zeros(len(faces), bool)
    blocked = np.zeros(n, bool)
    kinds = dict.fromkeys(KINDS, 0)
    accepted = 0
    for _ in range(rounds):
        free = np.flatnonzero(~blocked)
        if accepted >= target or len(free) == 0:
            break
        k = min(len(free), 2 * (target - accepted) + 1000)
        seed = rng.choice(free, size=k, replace=False)
        kind = rng.integers(0, len(KINDS), size=k)
        cand = np.arange(k)
        # core vertices whose whole star goes (none for a single face)
        core_rows, core_cols = [cand[kind == 1]], [seed[kind == 1]]
        two = cand[kind == 2]
        nbr = adj[seed[two]]
        # the other end of each kind-2 seed's edge: its neighbour of highest index
        r, c = _pattern(nbr)
        other = np.full(len(two), -1, np.int64)
        np.maximum.at(other, r, np.where(c != seed[two][r], c, -1))
        core_rows += [two, two]
        core_cols += [seed[two], other]
        ring = cand[kind == 3]
        r, c = _pattern(adj[seed[ring]])
        core_rows.append(ring[r])
        core_cols.append(c)
        core = _indicator(np.concatenate(core_rows), np.concatenate(core_cols), (k, n))
        fr, ff = _pattern(core @ inc)
        # kind 0: one face of the seed's star
        single = cand[kind == 0]
        starts = inc_rows.indptr[seed[single]]
        fr = np.concatenate([fr, single])
        ff = np.concatenate([ff, inc_rows.indices[starts].astype(np.int64)])
        order = np.lexsort((ff, fr))
        fr, ff = fr[order], ff[order]
        ok = np.ones(k, bool)
        ok[np.setdiff1d(cand, fr)] = False
        # the boundary of each candidate: its directed edges without their reverse in it
        f3 = faces[ff]
        ea = f3.ravel()
        eb = f3[:, [1, 2, 0]].ravel()
        er = np.repeat(fr, 3)
        nn = np.int64(n)
        key = (er * nn + ea) * nn + eb
        back = (er * nn + eb) * nn + ea
        on_boundary = ~np.isin(key, back)
        n_edges = np.bincount(er[on_boundary], minlength=k)
        # a simple loop: as many distinct boundary vertices as boundary edges
        bv = np.unique(er[on_boundary] * nn + ea[on_boundary])
        n_verts = np.bincount(bv // nn, minlength=k)
        ok &= (n_edges >= 3) & (n_edges <= max_edges) & (n_verts == n_edges)
        ok &= ~np.isin(cand, fr[removed[ff]])
        # the hole and the ring around it must be free: of earlier holes ...
        touched = _indicator(er, ea, (k, n))
        dr, dv = _pattern(touched @ adj)
        ok[np.unique(dr[blocked[dv]])] = False
        # ... and of the other candidates (the one of highest random priority wins)
        prio = rng.permutation(k)
        live = ok[dr]
        best = np.full(n, -1, np.int64)
        np.maximum.at(best, dv[live], prio[dr[live]])
        lost = live & (best[dv] != prio[dr])
        ok[np.unique(dr[lost])] = False
        if not ok.any():
            continue
        removed[ff[ok[fr]]] = True
        blocked[dv[ok[dr]]] = True
        for i, name in enumerate(KINDS):
            kinds[name] += int((ok & (kind == i)).sum())
        accepted += int(ok.sum())
        logger.info("round: %d candidates, %d holes kept, %d in all", k, int(ok.sum()), accepted)
    return removed, kinds


def boundary_loops(faces: np.ndarray, n: int) -> np.ndarray:
    """Edge count of every boundary loop of an oriented manifold mesh, (loops,) int64.

    Raises
    ------
    ValueError
        A boundary vertex is not on exactly two boundary edges (the loops are not simple).
    """
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    nn = np.int64(n)
    key = a.astype(np.int64) * nn + b
    open_ = ~np.isin(key, b.astype(np.int64) * nn + a)
    a, b = a[open_], b[open_]
    if len(a) == 0:
        return np.zeros(0, np.int64)
    degree = np.bincount(np.concatenate([a, b]), minlength=n)
    if np.any((degree != 0) & (degree != 2)):
        raise ValueError("boundary loops are not simple")
    graph = sp.csr_matrix((np.ones(len(a), np.int32), (a, b)), shape=(n, n))
    _, label = connected_components(graph, directed=True, connection="weak")
    return np.bincount(np.unique(label[a], return_inverse=True)[1])


def holey_sphere(n: int, *, holes: int, seed: int = 0, max_edges: int = 24):
    """Points, normals and faces of an ``n``-point sphere with about ``holes`` small holes, and the hole counts."""
    t = time.perf_counter()
    points, normals, faces = sphere_mesh(n)
    t_mesh = time.perf_counter() - t
    t = time.perf_counter()
    removed, kinds = punch_holes(faces, n, holes, np.random.default_rng(seed), max_edges=max_edges)
    faces = faces[~removed]
    t_holes = time.perf_counter() - t
    logger.info("mesh of %d faces in %.1f s, holes cut in %.1f s", len(faces), t_mesh, t_holes)
    return points, normals, faces, kinds


def run(n: int, *, holes: int | None = None, max_hole_edges: int = 24, seed: int = 0) -> dict:
    """Build the holey sphere, time ``fill_holes`` on it and check the result.

    Returns
    -------
    dict
        ``points``, ``faces``, ``loops`` (boundary loops before filling), ``loop_edges_min``,
        ``loop_edges_max``, ``holes_found``, ``holes_filled``, ``faces_added``,
        ``fill_s``, ``loops_per_s`` (holes filled per second), ``loops_left`` (after
        filling) and the hole kinds.
    """
    from hybrid_mesher.holes import fill_holes

    holes = int(0.03 * n) if holes is None else holes
    # unmeasured: compiles (or loads from the cache) the kernels
    p, nr, f, _ = holey_sphere(3000, holes=60, seed=seed, max_edges=max_hole_edges)
    fill_holes(p, nr, f, max_hole_edges=max_hole_edges)

    points, normals, faces, kinds = holey_sphere(n, holes=holes, seed=seed, max_edges=max_hole_edges)
    loops = boundary_loops(faces, n)
    t = time.perf_counter()
    result = fill_holes(points, normals, faces, max_hole_edges=max_hole_edges)
    seconds = time.perf_counter() - t
    try:
        left = len(boundary_loops(result.faces, n))
    except ValueError:
        left = -1  # not simple any more: reported, not hidden
    return {
        "points": n,
        "faces": int(len(faces)),
        "loops": int(len(loops)),
        "loop_edges_min": int(loops.min()) if len(loops) else 0,
        "loop_edges_max": int(loops.max()) if len(loops) else 0,
        "holes_found": int(result.holes_found),
        "holes_filled": int(result.holes_filled),
        "faces_added": int(result.faces_added),
        "fill_s": round(seconds, 4),
        "loops_per_s": round(result.holes_filled / seconds, 1) if seconds > 0 else None,
        "loops_left": left,
        "max_hole_edges": max_hole_edges,
        "kinds": kinds,
    }


def summary_line(res: dict) -> str:
    """``hole filling: N small loops, M filled, X loops/s`` and the details."""
    return (
        f"hole filling: {res['loops']:,} small loops ({res['loop_edges_min']}-{res['loop_edges_max']} edges)"
        f" on a {res['points']:,}-point sphere, {res['holes_filled']:,} filled in {res['fill_s']:.2f} s,"
        f" {res['loops_per_s']:,.0f} loops/s, {res['loops_left']:,} loops left"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Time fill_holes on a sphere with many small holes.")
    parser.add_argument("--points", default="1m", help="points of the sphere [%(default)s]")
    parser.add_argument("--holes", type=int, help="holes to cut [3 %% of the points]")
    parser.add_argument("--max-hole-edges", type=int, default=24, help="fill_holes' max_hole_edges [%(default)s]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the hole positions [%(default)s]")
    parser.add_argument("--json", action="store_true", help="also print the result as one JSON line")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    try:
        n = clouds.parse_count(args.points)
    except ValueError as e:
        parser.error(str(e))
    res = run(n, holes=args.holes, max_hole_edges=args.max_hole_edges, seed=args.seed)
    print(summary_line(res), flush=True)
    if args.json:
        print(RESULT_MARKER + json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
