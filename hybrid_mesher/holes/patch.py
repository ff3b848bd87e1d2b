"""The patch filler: one loop at a time, by Delaunay with the points inside it, or by the
minimum-area triangulation of its own vertices.

A patch is accepted only when it is an oriented disk whose border is exactly the loop
(traversed against the existing faces), none of its interior edges exists in the mesh, all
its triangles face the side of the loop's average face normal and none folds back onto the
face across a loop edge (:meth:`PatchFiller.patch_problem`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from ..config import TOLERANCES
from ..topology import Boundary, directed_edges, directed_keys, undirected_keys
from .planar import (
    area2, dp_triangulation, plane_basis, points_in_polygon, polygon_is_simple, polygons_touch, row_cross,
    sin2_min_angle, triangle_normals, unit_rows,
)

__all__ = ["MAX_DP_EDGES", "PLANE_DISTANCE_FACTOR", "PatchFiller", "RIM_MIN_COS", "SHAPE_WEIGHT"]

#: a patch triangle and the existing face across a loop edge must not fold back onto each other:
#: the cosine between their normals must be at least this (-0.9 ~ a dihedral opening of 25 degrees)
RIM_MIN_COS = -0.9
#: unreached points farther than this fraction of the loop radius from the loop plane are not inserted
PLANE_DISTANCE_FACTOR = 0.5
#: weight of the squared edge lengths in the dynamic-programming cost (area + w * sum of l^2): only
#: breaks ties between triangulations of (nearly) equal area towards short diagonals
SHAPE_WEIGHT = 0.01
#: loops longer than this are not triangulated by the O(k^3) dynamic programme (Delaunay only)
MAX_DP_EDGES = 400


class PatchFiller:
    """State shared by the loops of one hole-filling round: the points free to insert, the
    fragment rims that may lie inside a loop, the edges the mesh and the accepted patches hold."""

    def __init__(self, points, normals, faces, boundary: Boundary, unreached):
        self.points = points
        self.normals = normals
        self.b = boundary
        self.n = np.int64(max(len(points), 1))
        self.edge_keys = boundary.edge_keys
        self.added_edges: set[int] = set()
        self.min_quality = TOLERANCES.min_triangle_quality
        if unreached is not None:
            free = unreached.copy()
            free[faces.ravel()] = False  # a point some face uses is reached whatever the mask says
            self.free_idx = np.flatnonzero(free)
        else:
            self.free_idx = np.zeros(0, np.int64)
        self.taken = np.zeros(len(self.free_idx), bool)
        # (only asked for points within a distance, in sorted order or counted: an unbalanced
        # tree gives the same answers and builds in half the time)
        free_points = points[self.free_idx]
        self.tree = cKDTree(free_points, balanced_tree=False, compact_nodes=False) if len(free_points) else None
        # Surface lying inside a hole (a fragment, an island) has an outer rim: a loop running
        # against its faces. Index the vertices of such rims and of open chains, each with the
        # summed area vector of its boundary edges' faces.
        seq, starts = boundary.cycle_edges, boundary.cycle_starts
        lengths = np.diff(starts)
        if len(seq):
            pf, pt = points[boundary.b_from[seq]], points[boundary.b_to[seq]]
            newell = -np.add.reduceat(np.cross(pf, pt), starts[:-1], axis=0)  # of the reversed loops
            outer = (newell * np.add.reduceat(boundary.b_area[seq], starts[:-1], axis=0)).sum(axis=1) <= 0
            outer |= ~boundary.cycle_closed
        else:
            outer = np.zeros(0, bool)
        on_rim = np.repeat(outer, lengths)
        rim_edges = seq[on_rim]
        self.rim_from = boundary.b_from[rim_edges]
        self.rim_cycle = np.repeat(np.arange(len(lengths)), lengths)[on_rim]
        self.rim_idx, inv = np.unique(self.rim_from, return_inverse=True)
        # (summed in edge order, as ``np.add.at`` would, a column at a time)
        rim_area = boundary.b_area[rim_edges]
        self.rim_dir = np.stack([np.bincount(inv, rim_area[:, j], len(self.rim_idx)) for j in range(3)], axis=1)
        self.rim_tree = cKDTree(points[self.rim_idx]) if len(self.rim_idx) else None
        # the rim edges leaving each rim vertex, in a run of their own: which cycles pass a
        # vertex is then a lookup, not a search of every rim edge
        self.rim_order = np.argsort(inv, kind="stable")
        self.rim_ptr = np.concatenate([[0], np.cumsum(np.bincount(inv, minlength=len(self.rim_idx)))])
        # the vertices of the loop being filled (set and cleared by :meth:`fill`), and a
        # scratch mask: membership tests of a few points against one loop or patch
        self.in_loop = np.zeros(len(points), bool)
        self.scratch = np.zeros(len(points), bool)

    # --- mesh edge index ---------------------------------------------------------------------

    def edges_exist(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        key = undirected_keys(a, b, self.n)
        if len(self.edge_keys):
            i = np.minimum(np.searchsorted(self.edge_keys, key), len(self.edge_keys) - 1)
            hit = self.edge_keys[i] == key
        else:
            hit = np.zeros(len(key), bool)
        if self.added_edges:
            hit |= np.fromiter((x in self.added_edges for x in key.tolist()), bool, len(key))
        return hit

    def accept(self, tris: np.ndarray, cand_pos: np.ndarray) -> None:
        d = directed_edges(tris)
        self.added_edges.update(undirected_keys(d[:, 0], d[:, 1], self.n).tolist())
        self.taken[cand_pos] = True

    # --- patch checks ------------------------------------------------------------------------

    def patch_problem(self, tris, e_from, e_to, nref, rim_normals, n_islands=0) -> str | None:
        """Why ``tris`` is not an oriented disk with ``n_islands`` holes, bordered exactly by the
        reversed loop edges ``e_from -> e_to``, that fits the mesh; None when it is."""
        if len(tris) == 0:
            return "empty patch"
        tn = triangle_normals(self.points, tris)
        if (sin2_min_angle(self.points, tris, tn) < self.min_quality).any():
            return "degenerate triangle"
        if (tn @ nref <= 0).any():
            return "triangle facing away from the loop normal"
        n = self.n
        d = directed_edges(tris)
        dkey = directed_keys(d[:, 0], d[:, 1], n)
        ukey, uinv, ucount = np.unique(undirected_keys(d[:, 0], d[:, 1], n),
                                       return_inverse=True, return_counts=True)
        sorted_dkey = np.sort(dkey)
        if (sorted_dkey[1:] == sorted_dkey[:-1]).any() or (ucount > 2).any():
            return "patch not an oriented manifold"
        rev = directed_keys(e_to, e_from, n)
        border = dkey[ucount[uinv] == 1]
        if len(border) != len(rev) or not np.array_equal(np.sort(border), np.sort(rev)):
            return "patch border is not the loop"
        v = np.sort(tris, axis=None)
        n_vertices = 1 + int(np.count_nonzero(v[1:] != v[:-1]))
        if n_vertices - len(ukey) + len(tris) != 1 - n_islands:  # Euler characteristic
            return "patch not a disk"
        inner = ukey[ucount == 2]
        if self.edges_exist(inner // n, inner % n).any():
            return "patch edge already in the mesh"
        # no fold-back onto the face across each loop edge
        order = np.argsort(dkey)
        face_of_rev = order[np.searchsorted(dkey[order], rev)] % len(tris)
        cos = (unit_rows(tn[face_of_rev]) * rim_normals).sum(axis=1)
        if (cos < RIM_MIN_COS).any():
            return "patch folds back onto a neighbouring face"
        return None

    # --- what lies inside a loop ---------------------------------------------------------------

    def _near_plane(self, tree, idx, loop, centre, radius, n):
        """Positions in ``idx`` of the points near the loop's plane and sphere, loop excluded."""
        near = np.asarray(
            tree.query_ball_point(centre, radius * math.hypot(1.0, PLANE_DISTANCE_FACTOR), return_sorted=True),
            dtype=np.int64,
        )
        near = near[~self.in_loop[idx[near]]]
        return near[np.abs((self.points[idx[near]] - centre) @ n) <= PLANE_DISTANCE_FACTOR * radius]

    def candidates(self, loop, centre, radius, n, basis, poly2):
        """Free unreached points inside the projected loop and near its plane."""
        if self.tree is None:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        near = self._near_plane(self.tree, self.free_idx, loop, centre, radius, n)
        near = near[~self.taken[near]]
        if self.normals is not None:
            near = near[self.normals[self.free_idx[near]] @ n > 0]  # not the far side of a thin part
        q2 = (self.points[self.free_idx[near]] - centre) @ basis.T
        inside = points_in_polygon(q2, poly2)
        return near[inside], q2[inside]

    def islands(self, loop, centre, radius, n, basis, poly2, tol):
        """Outer rims of surface lying inside the projected loop, near its plane and facing its
        way: a list of (cycle id, vertices (k,), 2-D polygon (k, 2)), or None when such a rim is
        only partly inside, shares more than one vertex with the loop or touches another rim
        (the loop cannot be patched)."""
        if self.rim_tree is None:
            return []
        near = self._near_plane(self.rim_tree, self.rim_idx, loop, centre, radius, n)
        near = near[self.rim_dir[near] @ n > 0]
        hit = near[points_in_polygon((self.points[self.rim_idx[near]] - centre) @ basis.T, poly2)]
        out = []
        b = self.b
        for c in np.unique(self.rim_cycle[self._rim_edges_at(hit)]).tolist():
            if not b.cycle_closed[c]:
                return None
            v = b.b_from[b.cycle_edges[b.cycle_starts[c] : b.cycle_starts[c + 1]]]
            x = self.points[v] - centre
            q = x @ basis.T
            shared = self.in_loop[v]  # an island may hang on the loop by one vertex
            if shared.sum() > 1 or any(np.isin(v, o[1]).any() for o in out):
                return None
            if (np.abs(x @ n) > PLANE_DISTANCE_FACTOR * radius).any():
                return None
            if not points_in_polygon(q[~shared], poly2).all():
                return None
            if area2(q) <= 0 or not polygon_is_simple(q, tol) or polygons_touch(q, v, poly2, loop, tol):
                return None
            if any(polygons_touch(q, v, o[2], o[1], tol) for o in out):
                return None
            out.append((c, v, q))
        return out

    def _rim_edges_at(self, pos: np.ndarray) -> np.ndarray:
        """The rim edges (positions in ``rim_from``) leaving the rim vertices at positions
        ``pos`` of ``rim_idx``, vertex by vertex."""
        lo, hi = self.rim_ptr[pos], self.rim_ptr[pos + 1]
        counts = hi - lo
        run_start = np.cumsum(counts) - counts
        return self.rim_order[np.repeat(lo - run_start, counts) + np.arange(int(counts.sum()))]

    # --- one loop ------------------------------------------------------------------------------

    def delaunay_patch(self, ids, pts2, poly2, island_polys, cand_pos, q2):
        """Triangles of the Delaunay triangulation of the loop (and island) vertices ``ids`` at
        ``pts2`` plus candidates, inside the loop and outside the islands; None if qhull fails."""
        ids, first = np.unique(ids, return_index=True)  # a vertex shared with an island once
        pts = np.concatenate([pts2[first], q2])
        try:
            simplices = Delaunay(pts).simplices
        except (QhullError, ValueError):
            return None
        cen = pts[simplices].mean(axis=1)
        keep = points_in_polygon(cen, poly2)
        for isl in island_polys:
            keep &= ~points_in_polygon(cen, isl)
        s = simplices[keep]
        a, b, c = pts[s[:, 0]], pts[s[:, 1]], pts[s[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        s = np.where((cross < 0)[:, None], s[:, [0, 2, 1]], s)  # CCW in the plane = facing the normal
        return np.concatenate([ids, self.free_idx[cand_pos]])[s]

    def fill(self, loop, nref, rim_normals):
        """Patch one loop: (triangles (t, 3), candidate positions used, island cycle ids closed
        with it), or the reason why it stays open."""
        self.in_loop[loop] = True
        try:
            return self._fill(loop, nref, rim_normals)
        finally:
            self.in_loop[loop] = False

    def _fill(self, loop, nref, rim_normals):
        """:meth:`fill` while ``in_loop`` marks the loop's vertices."""
        p = self.points[loop]
        nref_len = np.linalg.norm(nref)
        if nref_len == 0:
            return "no loop normal"
        nref = nref / nref_len
        # any patch's total area vector is the loop's Newell vector: it must face nref too
        rp = p[::-1]
        if row_cross(rp, np.concatenate((rp[1:], rp[:1]))).sum(axis=0) @ nref <= 0:
            return "loop runs against its faces (outer rim or fold)"
        centre = p.mean(axis=0)
        radius = float(np.linalg.norm(p - centre, axis=1).max())
        tol = 1e-12 * radius * radius
        simple, n, basis, poly2 = self._projection(p, centre, nref, tol)
        islands = self.islands(loop, centre, radius, n, basis, poly2, tol)
        if islands is None or (islands and not simple):
            return "other surface inside the loop"
        problem = "projected loop not simple"
        if simple:
            result = self._delaunay_fill(loop, centre, radius, (n, basis, poly2), nref, rim_normals, islands)
            if not isinstance(result, str):
                return result
            problem = result
        if islands:
            return f"Delaunay: {problem}; the fallback cannot keep the surface inside the loop"
        return self._min_area_fill(loop, p, nref, rim_normals, problem)

    def _projection(self, p, centre, nref, tol):
        """The plane to project the loop ``p`` (k, 3) on: (whether the loop projects there as a
        simple clockwise polygon, the plane normal, its basis (2, 3), the polygon (k, 2))."""
        d = p - centre
        _, vec = np.linalg.eigh(d.T @ d)  # the scatter matrix: same eigenvectors as the covariance
        n_pca = vec[:, 0] if vec[:, 0] @ nref >= 0 else -vec[:, 0]
        for n in [n_pca] if abs(n_pca @ nref) > 0.999 else [n_pca, nref]:
            basis = plane_basis(n)
            poly2 = (p - centre) @ basis.T
            # the loop must run clockwise (hole on its right) and not overlap itself
            if area2(poly2) < 0 and polygon_is_simple(poly2, tol):
                return True, n, basis, poly2
        basis = plane_basis(nref)  # no simple projection: the island test still needs one
        return False, nref, basis, (p - centre) @ basis.T

    def _candidate_sets(self, loop, centre, radius, plane, island_polys):
        """The sets of free points to try in a Delaunay patch, first all those inside the loop:
        a list of (candidate positions (c,), their 2-D positions (c, 2))."""
        n, basis, poly2 = plane
        cand_pos, q2 = self.candidates(loop, centre, radius, n, basis, poly2)
        for q in island_polys:  # points covered by an island are not in the hole
            outside = ~points_in_polygon(q2, q)
            cand_pos, q2 = cand_pos[outside], q2[outside]
        attempts = [(cand_pos, q2)]
        if len(cand_pos):
            # points inside an edge's diametral circle can keep Delaunay from using that edge
            a, b = poly2[None, :, :], np.concatenate((poly2[1:], poly2[:1]))[None, :, :]
            enc = (((a - q2[:, None, :]) * (b - q2[:, None, :])).sum(axis=2) < 0).any(axis=1)
            if enc.any() and not enc.all():
                attempts.append((cand_pos[~enc], q2[~enc]))
            attempts.append((cand_pos[:0], q2[:0]))
        return attempts

    def _delaunay_fill(self, loop, centre, radius, plane, nref, rim_normals, islands):
        """The Delaunay patch of the loop projected on ``plane`` (normal, basis, polygon), with
        its islands and the free points inside: as :meth:`fill`, or the last problem found."""
        poly2 = plane[2]
        e_from = np.concatenate([loop] + [v for _, v, _ in islands])
        e_to = np.concatenate([loop[1:], loop[:1]] + [np.concatenate((v[1:], v[:1])) for _, v, _ in islands])
        rims = np.concatenate([rim_normals] + [unit_rows(self._rim_area(c)) for c, _, _ in islands])
        island_polys = [q for _, _, q in islands]
        pts2 = np.concatenate([poly2] + island_polys)
        problem = "no candidate set"
        for cp, q in self._candidate_sets(loop, centre, radius, plane, island_polys):
            tris = self.delaunay_patch(e_from, pts2, poly2, island_polys, cp, q)
            if tris is None:
                problem = "Delaunay failed"
            else:
                problem = self.patch_problem(tris, e_from, e_to, nref, rims, len(islands))
            if problem is None:
                self.scratch[tris.ravel()] = True
                used = self.scratch[self.free_idx[cp]]
                self.scratch[tris.ravel()] = False
                return tris, cp[used], [c for c, _, _ in islands]
        return problem

    def _min_area_fill(self, loop, p, nref, rim_normals, problem):
        """The minimum-area triangulation of the loop's own vertices (after Delaunay failed
        with ``problem``): as :meth:`fill`."""
        k = len(loop)
        if k > MAX_DP_EDGES:
            return f"Delaunay: {problem}; too long for the minimum-area triangulation"
        ii, jj = np.triu_indices(k, 2)
        keep = ~((ii == 0) & (jj == k - 1))
        ii, jj = ii[keep], jj[keep]
        forbidden = np.zeros((k, k), dtype=np.bool_)
        forbidden[ii, jj] = self.edges_exist(loop[ii], loop[jj])
        local = dp_triangulation(
            np.ascontiguousarray(p), nref, np.ascontiguousarray(rim_normals), forbidden,
            self.min_quality, RIM_MIN_COS, SHAPE_WEIGHT,
        )
        if len(local) == 0:
            return f"Delaunay: {problem}; no minimum-area triangulation within the constraints"
        tris = loop[local]
        dp_problem = self.patch_problem(tris, loop, np.concatenate((loop[1:], loop[:1])), nref, rim_normals)
        if dp_problem is not None:
            return f"Delaunay: {problem}; minimum-area triangulation: {dp_problem}"
        return tris, np.zeros(0, np.int64), []

    def _rim_area(self, c: int) -> np.ndarray:
        return self.b.b_area[self.b.cycle_edges[self.b.cycle_starts[c] : self.b.cycle_starts[c + 1]]]
