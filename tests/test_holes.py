"""Delaunay hole filling on synthetic meshes with known holes."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import SHARED_DATA
from scipy.spatial import ConvexHull, Delaunay

from hybrid_mesher.errors import ConfigError, InputError
from hybrid_mesher.holes import boundary_cycles, fill_holes
from hybrid_mesher.holes.planar import dp_triangulation
from hybrid_mesher.topology import directed_edges, mesh_report

SHARED_BUNNY = SHARED_DATA / "bunny" / "bun_zipper_res3.ply"


# ----------------------------------------------------------------------------------------------
# synthetic meshes
# ----------------------------------------------------------------------------------------------


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]


def outward(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip hull faces so their normals point away from the origin."""
    faces = faces.astype(np.int64)
    n = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    flip = (n * points[faces].mean(axis=1)).sum(axis=1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


@pytest.fixture(scope="module")
def sphere():
    p = fibonacci_sphere(600)
    return p, outward(p, ConvexHull(p).simplices)


def cut_caps(points, faces, centres, radii):
    """Delete the faces whose centroid lies within ``radius`` of each centre."""
    cen = points[faces].mean(axis=1)
    keep = np.ones(len(faces), bool)
    for c, r in zip(centres, radii):
        keep &= np.linalg.norm(cen - np.asarray(c, float), axis=1) > r
    cut = faces[keep]
    orphans = ~np.isin(np.arange(len(points)), cut)
    return cut, orphans


def grid_mesh(n: int, height=None):
    """Delaunay triangulation of an n x n grid on [-1, 1]^2, counter-clockwise seen from +z."""
    x = np.linspace(-1.0, 1.0, n)
    xy = np.stack(np.meshgrid(x, x, indexing="ij"), axis=-1).reshape(-1, 2)
    z = np.zeros(len(xy)) if height is None else height(xy[:, 0], xy[:, 1])
    points = np.c_[xy, z]
    faces = Delaunay(xy).simplices.astype(np.int64)
    a, b, c = xy[faces[:, 0]], xy[faces[:, 1]], xy[faces[:, 2]]
    cw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
    faces[cw] = faces[cw][:, [0, 2, 1]]
    return points, faces


def vertex_normals(points, faces):
    fn = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    vn = np.zeros_like(points)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def assert_clean(faces, n, boundary=0):
    rep = mesh_report(faces, n)
    assert rep.faces_bad_index == 0
    assert rep.faces_degenerate == 0
    assert rep.faces_duplicate == 0
    assert rep.edges_nonmanifold == 0
    assert rep.edges_orientation_conflict == 0
    assert rep.edges_boundary == boundary
    return rep


def max_fans_per_vertex(faces, n):
    """Largest number of edge-connected face fans around one vertex (1 on a manifold)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    corner_vertex = faces.T.ravel()  # corner k * m + f sits at faces[f, k]
    links = []
    for k in range(3):  # the edge (k, k+1) of face f links the corners at both its ends to the twin face
        links.append(np.c_[faces[:, k], faces[:, (k + 1) % 3], np.arange(m), np.full(m, k)])
    e = np.concatenate(links)
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    a, b = e[order][:-1][same], e[order][1:][same]
    rows, cols = [], []
    for end in (0, 1):
        v = a[:, end]
        ka = np.argmax(faces[a[:, 2]] == v[:, None], axis=1)
        kb = np.argmax(faces[b[:, 2]] == v[:, None], axis=1)
        rows.append(ka * m + a[:, 2])
        cols.append(kb * m + b[:, 2])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    _, label = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * m, 3 * m)))
    fans = np.bincount(np.unique(corner_vertex * (3 * m) + label) // (3 * m), minlength=n)
    return int(fans.max())


def ordered_fan(faces, v):
    """Faces around vertex v of a closed oriented mesh, in order, rotated to start at v."""
    around = [f for f in faces.tolist() if v in f]
    around = [f[f.index(v) :] + f[: f.index(v)] for f in around]
    fan = [around.pop(0)]
    while around:
        nxt = [f for f in around if f[1] == fan[-1][2]][0]
        around.remove(nxt)
        fan.append(nxt)
    return fan


# ----------------------------------------------------------------------------------------------
# boundary loops
# ----------------------------------------------------------------------------------------------


def test_closed_mesh_has_no_holes(sphere):
    p, f = sphere
    assert boundary_cycles(p, f) == []
    res = fill_holes(p, p, f, max_hole_edges=64, unreached=None)
    assert res.holes_found == res.holes_filled == res.faces_added == res.points_added == 0
    assert np.array_equal(res.faces, f) and res.faces.dtype == np.int64


def test_cycles_run_with_the_hole_on_their_right(sphere):
    p, f = sphere
    cut, _ = cut_caps(p, f, [p[0]], [0.3])
    (loop,) = boundary_cycles(p, cut)
    directed = {tuple(e) for e in directed_edges(cut).tolist()}
    assert len(set(loop.tolist())) == len(loop)
    for a, b in zip(loop, np.roll(loop, -1)):
        assert (a, b) in directed and (b, a) not in directed


def test_loops_touching_at_one_vertex_are_split_and_both_filled(sphere):
    p, f = sphere
    degrees = np.bincount(f.ravel())
    v = int(np.flatnonzero(degrees >= 6)[len(p) // 2])
    fan = ordered_fan(f, v)
    drop = {tuple(fan[i]) for i in (0, 1, 3, 4)}
    rotated = [tuple(t[t.index(v) :] + t[: t.index(v)]) if v in t else None for t in f.tolist()]
    cut = f[[r not in drop for r in rotated]]
    loops = boundary_cycles(p, cut)
    assert sorted(len(c) for c in loops) == [4, 4]
    assert all(v in c for c in loops)
    assert max_fans_per_vertex(cut, len(p)) == 2
    res = fill_holes(p, p, cut, max_hole_edges=8, unreached=None)
    assert res.holes_found == 2 and res.holes_filled == 2
    assert_clean(res.faces, len(p))
    assert max_fans_per_vertex(res.faces, len(p)) == 1


# ----------------------------------------------------------------------------------------------
# filling
# ----------------------------------------------------------------------------------------------


def test_small_holes_with_orphaned_points_close_onto_the_sphere(sphere):
    p, f = sphere
    cut, orphans = cut_caps(p, f, [p[17], p[301], p[555]], [0.25, 0.3, 0.2])
    assert orphans.sum() > 5 and mesh_report(cut, len(p)).boundary_loops == 3
    res = fill_holes(p, p, cut, max_hole_edges=64, unreached=orphans)
    assert np.array_equal(res.faces[: len(cut)], cut)
    assert (res.holes_found, res.holes_filled, res.points_added) == (3, 3, int(orphans.sum()))
    assert res.faces_added == len(res.faces) - len(cut) == len(res.patch_labels)
    assert np.array_equal(np.unique(res.patch_labels), [0, 1, 2])
    assert (np.diff(res.patch_labels) >= 0).all()
    rep = assert_clean(res.faces, len(p))
    assert rep.vertices_used == len(p)
    assert max_fans_per_vertex(res.faces, len(p)) == 1
    new = res.faces[len(cut) :]
    assert np.abs(np.linalg.norm(p[new].mean(axis=1), axis=1) - 1).max() < 0.02
    # consistently outward like the rest of the sphere
    n = np.cross(p[new[:, 1]] - p[new[:, 0]], p[new[:, 2]] - p[new[:, 0]])
    assert ((n * p[new].mean(axis=1)).sum(axis=1) > 0).all()


def test_small_holes_close_without_unreached_points(sphere):
    p, f = sphere
    cut, orphans = cut_caps(p, f, [p[17], p[301]], [0.25, 0.3])
    res = fill_holes(p, p, cut, max_hole_edges=64, unreached=None)
    assert (res.holes_filled, res.points_added) == (2, 0)
    assert_clean(res.faces, len(p))
    new = res.faces[len(cut) :]
    r = np.linalg.norm(p[new].mean(axis=1), axis=1)
    assert (r <= 1).all() and (r > 1 - 0.06).all()  # flat caps: at most the sagitta below the sphere
    assert mesh_report(res.faces, len(p)).vertices_used == len(p) - orphans.sum()


def test_three_edge_holes(sphere):
    p, f = sphere
    cut = np.delete(f, [5, 400, 900], axis=0)
    res = fill_holes(p, p, cut, max_hole_edges=3, unreached=None)
    assert (res.holes_found, res.holes_filled, res.faces_added) == (3, 3, 3)
    assert_clean(res.faces, len(p))
    assert {tuple(sorted(t)) for t in res.faces[len(cut) :].tolist()} == {
        tuple(sorted(f[i])) for i in (5, 400, 900)
    }


def test_big_hole_stays_open_until_the_limit_allows_it(sphere):
    p, f = sphere
    cut, orphans = cut_caps(p, f, [p[100], p[450]], [0.7, 0.2])
    sizes = sorted(len(c) for c in boundary_cycles(p, cut))
    small, big = sizes
    res = fill_holes(p, p, cut, max_hole_edges=small, unreached=orphans)
    assert (res.holes_found, res.holes_filled, res.holes_too_large) == (2, 1, 1)
    assert_clean(res.faces, len(p), boundary=big)
    res = fill_holes(p, p, cut, max_hole_edges=big, unreached=orphans)
    assert res.holes_filled == 2
    assert_clean(res.faces, len(p))
    new = res.faces[len(cut) :]
    assert np.abs(np.linalg.norm(p[new].mean(axis=1), axis=1) - 1).max() < 0.03


def test_zero_limit_disables_filling(sphere):
    p, f = sphere
    cut, orphans = cut_caps(p, f, [p[17]], [0.25])
    res = fill_holes(p, p, cut, max_hole_edges=0, unreached=orphans)
    assert np.array_equal(res.faces, cut)
    assert (res.holes_found, res.holes_filled, res.faces_added, res.holes_too_large) == (1, 0, 0, 1)


def test_planar_grid_keeps_its_rim_and_fills_an_inner_hole():
    p, f = grid_mesh(13)
    rim = mesh_report(f, len(p)).edges_boundary
    inside = (np.abs(p[f][:, :, :2]) < 0.25).all(axis=(1, 2))  # the cells around the centre
    cut = f[~inside]
    orphans = ~np.isin(np.arange(len(p)), cut)
    assert orphans.sum() > 0
    for limit in (rim - 1, 10 * rim):
        res = fill_holes(p, np.tile([0.0, 0.0, 1.0], (len(p), 1)), cut, max_hole_edges=limit, unreached=orphans)
        assert res.holes_found == 2 and res.holes_filled == 1
        assert res.points_added == orphans.sum()
        assert_clean(res.faces, len(p), boundary=rim)
        new = res.faces[len(cut) :]
        n = np.cross(p[new[:, 1]] - p[new[:, 0]], p[new[:, 2]] - p[new[:, 0]])
        assert (n[:, 2] > 0).all()


def test_far_side_and_outside_points_are_not_inserted():
    p, f = grid_mesh(13)
    inside = (np.abs(p[f][:, :, :2]) < 0.25).all(axis=(1, 2))
    cut = f[~inside]
    h = 1 / 6  # grid spacing: the hole is the square [-h, h]^2 around the origin
    extra = np.array([
        [0.0, 0.0, -0.05],  # under the hole, facing down (the far side of a thin part)
        [3.0, 0.0, 0.0],  # off the grid
        [-0.5 * h, -h + 1e-7, 0.0],  # on a rim edge: would leave a sliver
    ])
    points = np.r_[p, extra]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (len(p), 1)), [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]]
    unreached = ~np.isin(np.arange(len(points)), cut)
    res = fill_holes(points, normals, cut, max_hole_edges=20, unreached=unreached)
    assert res.holes_filled == 1
    assert_clean(res.faces, len(points), boundary=mesh_report(f, len(p)).edges_boundary)
    used = np.unique(res.faces)
    assert not np.isin(len(p) + np.arange(3), used).any()
    assert res.points_added == int(unreached[: len(p)].sum())


@pytest.mark.parametrize("touching", [False, True])
def test_fragment_inside_a_hole_is_joined_not_covered(touching):
    p, f = grid_mesh(13)
    rim = mesh_report(f, len(p)).edges_boundary
    h = 1 / 6
    cut = f[~(np.abs(p[f][:, :, :2]) < 0.25).all(axis=(1, 2))]  # the square hole [-h, h]^2
    orphans = ~np.isin(np.arange(len(p)), cut)
    # a one-triangle fragment in the hole, floating or hanging on the loop vertex (-h, 0)
    if touching:
        v = int(np.flatnonzero(np.isclose(p[:, 0], -h) & np.isclose(p[:, 1], 0))[0])
        extra = np.array([[0.0, -0.05, 0.0], [0.0, 0.05, 0.0]])
        fragment = [[v, len(p), len(p) + 1]]
    else:
        extra = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.05, 0.0]])
        fragment = [[len(p), len(p) + 1, len(p) + 2]]
    points = np.r_[p, extra]
    faces = np.r_[cut, fragment]
    unreached = np.r_[orphans, np.zeros(len(extra), bool)]
    res = fill_holes(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), faces, max_hole_edges=20, unreached=unreached)
    assert (res.holes_found, res.holes_filled) == (3, 2)  # the hole and the fragment's rim
    assert res.points_added == 0  # the orphan at the centre lies under the fragment
    assert_clean(res.faces, len(points), boundary=rim)
    assert max_fans_per_vertex(res.faces, len(points)) == 1
    new = res.faces[len(faces) :]
    n = np.cross(points[new[:, 1]] - points[new[:, 0]], points[new[:, 2]] - points[new[:, 0]])
    assert (n[:, 2] > 0).all()
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    frag = points[fragment[0]]
    assert area == pytest.approx((2 * h) ** 2 - 0.5 * np.cross(frag[1] - frag[0], frag[2] - frag[0])[2])


def test_fragment_across_the_loop_keeps_the_hole_open():
    p, f = grid_mesh(13)
    cut = f[~(np.abs(p[f][:, :, :2]) < 0.25).all(axis=(1, 2))]
    extra = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.03, 0.0]])  # reaches out over the rim
    points = np.r_[p, extra]
    faces = np.r_[cut, [[len(p), len(p) + 1, len(p) + 2]]]
    res = fill_holes(points, None, faces, max_hole_edges=20, unreached=None)
    assert res.holes_filled == 0


@pytest.mark.parametrize("amplitude", [1.0, 4.0])
def test_saddle_hole_gets_a_manifold_patch(amplitude):
    p, f = grid_mesh(15, lambda x, y: amplitude * (x * x - y * y))
    rim = mesh_report(f, len(p)).edges_boundary
    cen = p[f].mean(axis=1)
    cut = f[np.hypot(cen[:, 0], cen[:, 1]) > 0.45]
    orphans = ~np.isin(np.arange(len(p)), cut)
    res = fill_holes(p, vertex_normals(p, f), cut, max_hole_edges=40, unreached=orphans)
    assert res.holes_filled == 1
    assert_clean(res.faces, len(p), boundary=rim)


def test_existing_diagonal_is_never_duplicated():
    p, f = grid_mesh(6)
    # the two triangles of the central cell, and the diagonal they share
    lo, hi = -0.2, 0.2
    cell = (p[f][:, :, :2] >= lo - 1e-9).all(axis=(1, 2)) & (p[f][:, :, :2] <= hi + 1e-9).all(axis=(1, 2))
    assert cell.sum() == 2
    a, b = [v for v in f[cell][0] if v in f[cell][1]]
    others = sorted(set(f[cell].ravel().tolist()) - {a, b})
    # push the other two corners apart so that a-b is the cell's Delaunay diagonal again
    p = p.copy()
    p[others] += 0.1 * (p[others] - p[others].mean(axis=0))
    # a fin under the grid re-creates the diagonal a-b outside the cell
    mid = (p[a] + p[b]) / 2
    perp = np.cross(p[b] - p[a], [0.0, 0.0, 1.0])
    g, h = mid + 0.3 * perp - [0, 0, 1], mid - 0.3 * perp - [0, 0, 1]
    points = np.r_[p, [g, h]]
    ng, nh = len(p), len(p) + 1
    faces = np.r_[f[~cell], [[a, b, ng], [b, a, nh]]]
    rim = mesh_report(f, len(p)).edges_boundary
    res = fill_holes(points, None, faces, max_hole_edges=8, unreached=None)
    assert res.holes_filled == 1 and res.faces_added == 2
    assert_clean(res.faces, len(points), boundary=rim + 4)  # the fin's own loop stays open
    new = res.faces[len(faces) :]
    shared = set(new[0].tolist()) & set(new[1].tolist())
    assert sorted(shared) == others


def annulus(inner: np.ndarray, scale: float = 2.5):
    """Planar ring of triangles between a star-shaped polygon (CCW, (k, 2)) and its scaled copy."""
    k = len(inner)
    points = np.c_[np.r_[inner, scale * inner], np.zeros(2 * k)]
    faces = []
    for i in range(k):
        j = (i + 1) % k
        h0, h1, o0, o1 = i, j, k + i, k + j
        pair = [(h0, o0, o1), (h0, o1, h1)]
        area = [np.cross(points[t[1]] - points[t[0]], points[t[2]] - points[t[0]])[2] for t in pair]
        if min(area) <= 0:
            pair = [(h0, o0, h1), (h1, o0, o1)]
        faces += pair
    return points, np.array(faces, dtype=np.int64)


def test_loop_whose_edge_delaunay_misses_gets_the_fallback_patch():
    # star-shaped polygon whose edge 2-3 is not an edge of its vertices' Delaunay triangulation
    inner = np.array([[0.416, 0.124], [0.45, 0.505], [0.38, 0.484], [0.549, 0.8], [0.526, 0.812],
                      [0.39, 0.764], [-0.127, 0.76], [-0.89, -0.058], [-0.195, -0.937], [0.302, -0.094]])
    edges = {tuple(sorted(e)) for e in directed_edges(Delaunay(inner).simplices).tolist()}
    assert (2, 3) not in edges
    p, f = annulus(inner)
    assert_clean(f, len(p), boundary=2 * len(inner))
    res = fill_holes(p, None, f, max_hole_edges=12, unreached=None)
    assert res.holes_filled == 1 and res.faces_added == len(inner) - 2
    assert_clean(res.faces, len(p), boundary=len(inner))
    new = res.faces[len(f) :]
    n = np.cross(p[new[:, 1]] - p[new[:, 0]], p[new[:, 2]] - p[new[:, 0]])
    assert (n[:, 2] > 0).all()


def test_minimum_area_triangulation_of_a_crown():
    k = 10
    t = 2 * np.pi * np.arange(k) / k
    loop = np.c_[np.cos(-t), np.sin(-t), 0.4 * (-1.0) ** np.arange(k)]  # clockwise seen from +z, zigzag
    rim = np.tile([0.0, 0.0, 1.0], (k, 1))
    tris = dp_triangulation(loop, np.array([0.0, 0.0, 1.0]), rim, np.zeros((k, k), bool), 1e-10, -0.9, 0.01)
    assert tris.shape == (k - 2, 3)
    d = directed_edges(tris)
    keys = {tuple(e) for e in d.tolist()}
    assert len(keys) == len(d)  # oriented: no half-edge twice
    border = {e for e in keys if e[::-1] not in keys}
    assert border == {((i + 1) % k, i) for i in range(k)}
    forbidden = np.zeros((k, k), bool)
    forbidden[0, :] = True  # no diagonal from vertex 0
    tris = dp_triangulation(loop, np.array([0.0, 0.0, 1.0]), rim, forbidden, 1e-10, -0.9, 0.01)
    assert tris.shape == (k - 2, 3)
    assert not any(0 in t and ((1 not in t) and (k - 1 not in t)) for t in tris.tolist())


def test_deterministic(sphere):
    p, f = sphere
    cut, orphans = cut_caps(p, f, [p[17], p[301], p[555]], [0.25, 0.3, 0.2])
    a = fill_holes(p, p, cut, max_hole_edges=64, unreached=orphans)
    b = fill_holes(p.copy(), p.copy(), cut.astype(np.int32), max_hole_edges=64, unreached=orphans.copy())
    assert np.array_equal(a.faces, b.faces)
    assert (a.holes_found, a.holes_filled, a.points_added) == (b.holes_found, b.holes_filled, b.points_added)


def test_bad_arguments(sphere):
    p, f = sphere
    with pytest.raises(ConfigError, match=r"^max_hole_edges must be 0 or more, got -1$"):
        fill_holes(p, p, f, max_hole_edges=-1)
    with pytest.raises(InputError, match=r"^normals must have shape \(600, 3\), got \(5, 3\)$"):
        fill_holes(p, p[:5], f, max_hole_edges=8)
    with pytest.raises(InputError, match=r"^face indices must lie in \[0, 600\), got \[0, 600\]$"):
        fill_holes(p, p, np.r_[f, [[0, 1, 600]]], max_hole_edges=8)
    with pytest.raises(InputError, match=r"^unreached must have shape \(600,\), got \(3,\)$"):
        fill_holes(p, p, f, max_hole_edges=8, unreached=np.zeros(3, bool))


def test_empty_mesh():
    p = fibonacci_sphere(10)
    res = fill_holes(p, p, np.zeros((0, 3), np.int64), max_hole_edges=8)
    assert res.faces.shape == (0, 3) and res.holes_found == 0


@pytest.mark.skipif(not SHARED_BUNNY.exists(), reason="shared data not available")
def test_bunny_punctured_holes_close_without_new_defects():
    """A decimated scan mesh with its own defects (duplicate faces, non-manifold edges): the
    small loops close and no defect count grows."""
    from plyfile import PlyData

    ply = PlyData.read(str(SHARED_BUNNY))
    v = ply["vertex"]
    p = np.c_[v["x"], v["y"], v["z"]].astype(np.float64)
    f = np.vstack(ply["face"]["vertex_indices"]).astype(np.int64)
    cut = f[~np.isin(f, [100, 700, 1300]).any(axis=1)]  # punch out three one-rings
    limit = 10
    small = [len(c) for c in boundary_cycles(p, cut) if len(c) <= limit]
    assert len(small) >= 3
    before = mesh_report(cut, len(p))
    res = fill_holes(p, vertex_normals(p, f), cut, max_hole_edges=limit, unreached=None)
    after = mesh_report(res.faces, len(p))
    assert res.holes_filled == len(small)
    assert after.edges_boundary == before.edges_boundary - sum(small)
    for name in ("faces_duplicate", "edges_nonmanifold", "edges_orientation_conflict", "faces_degenerate"):
        assert getattr(after, name) == getattr(before, name)


def test_flap_folded_over_a_hole_is_replaced_by_the_patch():
    """A face hanging into a hole by a vertex of its own, folded back over the neighbouring
    faces: the loop cannot be patched as it is; without the flap it can, and the flap goes."""
    p, f = grid_mesh(9)
    centre = np.flatnonzero((np.abs(p[:, 0]) < 1e-9) & (np.abs(p[:, 1]) < 1e-9))[0]
    cut = f[~(f == centre).any(axis=1)]  # a hole: the one-ring of the centre
    loop = boundary_cycles(p, cut)
    hole = [c for c in loop if len(c) < 20][0]
    a, c = int(hole[0]), int(hole[1])  # hole edge a -> c, hole on its right
    # the flap: glued to the rim edge a -> c from the hole's side, its tip reaching across
    # the hole and beyond its far side, slightly above the faces there
    far = p[hole[len(hole) // 2]]
    tip = len(p)
    pts = np.vstack([p, far + 0.5 * (far - (p[a] + p[c]) / 2) + [0.0, 0.0, 0.02]])
    flap = np.array([[c, a, tip]])  # against the rim edge: glued to the hole side
    faces = np.vstack([cut, flap])
    assert mesh_report(faces, len(pts)).is_clean
    normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    no_peel = fill_holes(pts, normals, faces, max_hole_edges=20, removable=np.arange(len(faces)) < len(cut))
    assert no_peel.holes_filled == 0 and len(no_peel.faces_removed) == 0
    res = fill_holes(pts, normals, faces, max_hole_edges=20)
    assert res.holes_filled == 1
    assert res.faces_removed.tolist() == [len(cut)]
    assert res.removed_patch.tolist() == [0]
    assert np.array_equal(res.faces[: len(cut)], cut)  # the other faces stay, in order
    rep = assert_clean(res.faces, len(pts), boundary=mesh_report(cut, len(pts)).edges_boundary - len(hole))
    assert rep.vertices_used >= len(p) - 1
    new = res.faces[len(cut) :]
    n = np.cross(pts[new[:, 1]] - pts[new[:, 0]], pts[new[:, 2]] - pts[new[:, 0]])
    assert (n[:, 2] > 0).all()


def test_open_half_edges_match_a_count_of_the_edge_keys():
    from hybrid_mesher.topology import open_half_edges

    rng = np.random.default_rng(3)
    n = 40
    faces = np.argsort(rng.random((300, n)), axis=1)[:, :3]  # three distinct vertices each
    opened = open_half_edges(faces, n)
    d = directed_edges(faces)  # half-edge k * m + j, as the kernel numbers them
    keys = np.minimum(d[:, 0], d[:, 1]) * n + np.maximum(d[:, 0], d[:, 1])
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    assert 0 < opened.sum() < len(opened)
    np.testing.assert_array_equal(opened, counts[inverse] == 1)


@pytest.mark.parametrize("insert_later", [True, False])
def test_a_loop_pinched_beside_a_patch_is_opened_through_that_patch(insert_later, monkeypatch):
    """Noise of 0.1 spacings along the normal: the ring around one stubborn loop of this
    random sphere holds faces of the patch just made for the loop beside it. The ring takes
    them, the two patches merge into one, and the sphere comes out closed; every patch still
    replaces input rows of its own (dropping it and restoring them gives a clean mesh back)."""
    from helpers import random_sphere_cloud

    import hybrid_mesher.holes.rings as rings
    from hybrid_mesher.pivot import ball_pivot
    from hybrid_mesher.spacing import estimate_spacing_profile

    merges = []
    merge_patches = rings._merge_patches

    def counted(*args):
        merges.append(1)
        return merge_patches(*args)

    monkeypatch.setattr(rings, "_merge_patches", counted)
    points, normals = random_sphere_cloud(10000, noise=0.1, seed=5)
    d = estimate_spacing_profile(points).diameter
    faces = ball_pivot(points, normals, [d, 1.5 * d, 2.25 * d]).faces
    n = len(points)
    unreached = np.ones(n, bool)
    unreached[faces.ravel()] = False
    res = fill_holes(points, normals, faces, max_hole_edges=24, unreached=unreached, insert_later=insert_later,
                     max_width=1.125 * d)
    report = mesh_report(res.faces, n)
    assert report.is_clean and report.edges_boundary == 0, report
    assert merges  # (the case this sphere is here for)
    stays = np.ones(len(faces), bool)
    stays[res.faces_removed] = False
    kept = int(stays.sum())
    np.testing.assert_array_equal(res.faces[:kept], faces[stays])
    patches = res.faces[kept:]
    assert len(patches) == len(res.patch_labels) == res.faces_added
    assert np.isin(res.removed_patch, res.patch_labels).all()
    for label in np.unique(res.removed_patch):
        restored = np.concatenate([res.faces[:kept], patches[res.patch_labels != label],
                                   faces[res.faces_removed[res.removed_patch == label]]])
        assert mesh_report(restored, n).is_clean, label
