"""Irregular sampling with default options: random samples, 4x density bands, noise.

Evenly spaced lattices flatter ball pivoting; these clouds are independent random samples of
their surfaces (as resampled scans, merged scans and LiDAR are), meshed with the default
options only. A closed surface must come out closed: no boundary edge, every point used, one
component of the right Euler characteristic, an oriented manifold.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import plane_grid_mesh, random_sphere_cloud, random_torus_cloud, sphere_cloud
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from hybrid_mesher import Settings, reconstruct
from hybrid_mesher.spacing import delaunay_radii, estimate_spacing_profile
from hybrid_mesher.topology import directed_edges, mesh_report


def _components_and_euler(faces: np.ndarray, n: int) -> tuple[int, int]:
    """Face components (through shared edges) and Euler characteristic V - E + F."""
    d = directed_edges(faces)
    und = np.sort(d, axis=1)
    keys, inverse = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True)
    face_of = np.tile(np.arange(len(faces)), 3)
    order = np.argsort(inverse, kind="stable")
    same = inverse[order][1:] == inverse[order][:-1]
    a, b = face_of[order][:-1][same], face_of[order][1:][same]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(faces), len(faces)))
    n_components, _ = connected_components(graph, directed=False)
    return int(n_components), int(len(np.unique(faces)) - len(keys) + len(faces))


CLOSED = {
    # (cloud, Euler characteristic)
    "random-sphere": (lambda: random_sphere_cloud(10000), 2),
    "random-torus": (lambda: random_torus_cloud(20000), 0),
    "random-torus-4x-bands": (lambda: random_torus_cloud(20000, bands=4, seed=2), 0),
}


@pytest.mark.parametrize("given_normals", [True, False], ids=["true-normals", "no-normals"])
@pytest.mark.parametrize("name", sorted(CLOSED))
def test_random_closed_surfaces_come_out_watertight_with_default_options(name, given_normals):
    make, euler = CLOSED[name]
    points, normals = make()
    result = reconstruct(points, normals if given_normals else None)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean, report
    assert report.edges_boundary == 0, report
    assert report.vertices_used == len(points), report
    assert _components_and_euler(result.faces, len(points)) == (1, euler)


@pytest.mark.parametrize("seed", [1, 2, 5])
@pytest.mark.parametrize("given_normals", [True, False], ids=["true-normals", "no-normals"])
def test_random_sphere_with_noise_comes_out_watertight_with_every_point_used(given_normals, seed):
    """Gaussian noise of 0.1 spacings along the normal: the ball rolls over the points the
    noise pushed under the surface, and they are inserted into the faces above them, those
    just under a vertex too; the small loops the noise pinches or folds are closed."""
    points, normals = random_sphere_cloud(10000, noise=0.1, seed=seed)
    result = reconstruct(points, normals if given_normals else None)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean, report
    assert report.edges_boundary == 0, report
    assert report.vertices_used == len(points), report
    assert _components_and_euler(result.faces, len(points)) == (1, 2)
    assert result.stats.points_inserted > 0.02 * len(points)


def test_initial_ball_follows_the_spread_of_the_spacing():
    """On a lattice the initial diameter is twice the spacing; on a random sample of the same
    surface the ball must be larger relative to the spacing (there it rests on 97 % of the
    Delaunay triangles, against a circumradius spread of Gamma(2) in lambda pi R^2)."""
    n = 20000
    even = estimate_spacing_profile(sphere_cloud(n)[0])  # a Fibonacci lattice
    assert even.diameter == pytest.approx(2.0 * even.spacing)
    random = estimate_spacing_profile(random_sphere_cloud(n)[0])
    # Poisson theory: the 97 % quantile of the circumradius is 2.8 median spacings
    assert 2.5 < random.diameter / (2.0 * random.spacing) < 3.1


def test_delaunay_radii_of_a_square_grid_are_half_its_diagonal():
    g = np.arange(-3, 4, dtype=np.float64)
    x, y = np.meshgrid(g, g)
    grid = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    neighbours = grid[np.argsort(np.linalg.norm(grid, axis=1))][1:17]  # the centre is (0, 0, 0)
    radii = delaunay_radii(np.zeros((1, 3)), neighbours[None], np.ones((1, 16), bool))
    assert len(radii) > 0
    np.testing.assert_allclose(radii, np.sqrt(0.5))


def test_a_real_opening_stays_open_when_the_sampling_is_random():
    """A random sample of a sphere with a cap cut away: the cap's rim stays one open loop (the
    opening holds no points), everything else closes."""
    points, normals = random_sphere_cloud(20000, seed=3)
    keep = points[:, 2] < 0.8  # a cap of radius 0.6: about 40 ball diameters across
    points, normals = points[keep], normals[keep]
    result = reconstruct(points, normals)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean, report
    assert report.boundary_loops == 1, report
    assert report.vertices_used == len(points)


def test_explicit_diameters_keep_their_meaning():
    points, normals = random_sphere_cloud(5000)
    result = reconstruct(points, normals, settings=Settings(diameter=0.1, max_diameter=0.2))
    assert [p.diameter for p in result.stats.passes] == pytest.approx([0.1, 0.15, 0.2])


# --------------------------------------------------------------------------- work that follows the holes


def _holey_random_sphere():
    """A random sphere with ten small bald patches (holes to fill) and a few points left
    over inside some (points to insert), pivoted without filling."""
    from hybrid_mesher.pivot import ball_pivot

    points, normals = random_sphere_cloud(30000, seed=5)
    rng = np.random.default_rng(5)
    centres = random_sphere_cloud(10, seed=6)[0]
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    bald = d2 < 0.03**2
    keep = ~bald | (rng.random(len(points)) < 0.1)
    points, normals = points[keep], normals[keep]
    diameter = estimate_spacing_profile(points).diameter
    pivoted = ball_pivot(points, normals, [diameter])
    return points, normals, pivoted


def test_the_pivot_reports_the_vertices_of_its_boundary():
    points, _, pivoted = _holey_random_sphere()
    d = directed_edges(pivoted.faces)
    und = np.sort(d, axis=1)
    keys, counts = np.unique(und[:, 0] * len(points) + und[:, 1], return_counts=True)
    once = keys[counts == 1]
    expected = np.unique(np.concatenate([once // len(points), once % len(points)]))
    assert len(expected) > 30  # the patches left holes
    np.testing.assert_array_equal(np.sort(pivoted.boundary_vertices), expected)


def test_filling_with_the_pivot_boundary_gives_the_same_mesh_as_searching_all_edges():
    from hybrid_mesher.holes import fill_holes

    points, normals, pivoted = _holey_random_sphere()
    unreached = np.ones(len(points), bool)
    unreached[pivoted.faces.ravel()] = False
    searched = fill_holes(points, normals, pivoted.faces, max_hole_edges=24, unreached=unreached)
    given = fill_holes(points, normals, pivoted.faces, max_hole_edges=24, unreached=unreached,
                       boundary_vertices=pivoted.boundary_vertices)
    assert searched.holes_filled > 5
    np.testing.assert_array_equal(given.faces, searched.faces)
    # a superset of the boundary (every vertex) may be given too
    everything = fill_holes(points, normals, pivoted.faces, max_hole_edges=24, unreached=unreached,
                            boundary_vertices=np.arange(len(points)))
    np.testing.assert_array_equal(everything.faces, searched.faces)


def test_inserting_into_the_mesh_near_the_points_matches_indexing_the_whole_mesh(monkeypatch):
    from hybrid_mesher import insertion

    points, normals, pivoted = _holey_random_sphere()
    # new samples of the same sphere, which no face uses yet
    extra, extra_normals = random_sphere_cloud(30, seed=7)
    candidates = np.arange(len(points), len(points) + len(extra))
    points, normals = np.concatenate([points, extra]), np.concatenate([normals, extra_normals])
    local = insertion.insert_points(points, normals, pivoted.faces, candidates, max_distance=0.01)
    rows, ring = insertion._rows_around(points, pivoted.faces.astype(np.int64), candidates)
    assert len(rows) < len(pivoted.faces) // 2  # only the part around the points was indexed
    monkeypatch.setattr(insertion, "INDEX_REACH_EDGES", 1e9)  # the whole mesh
    whole = insertion.insert_points(points, normals, pivoted.faces, candidates, max_distance=0.01)
    assert (local.status == insertion.INSERTED).sum() > 0
    np.testing.assert_array_equal(local.status, whole.status)
    np.testing.assert_array_equal(local.faces, whole.faces)
    assert mesh_report(local.faces, len(points)).is_clean


def test_the_indexed_part_is_every_face_at_a_vertex_in_the_cells_around_the_points():
    """:func:`insertion._rows_around` against its definition, computed here without the
    compiled filter of cell keys (whose slots many cells outside the part share: those
    points are settled by the search behind it)."""
    from hybrid_mesher import insertion

    rng = np.random.default_rng(3)
    points, faces = plane_grid_mesh(np.arange(300, dtype=np.float64))
    points[:, 2] = rng.normal(0.0, 0.5, len(points))  # (cells in 3-D: the surface crosses layers)
    targets = rng.choice(len(points), 100, replace=False)
    rows, ring = insertion._rows_around(points, faces, targets)
    # the definition: grid cells of INDEX_REACH_EDGES median edge lengths (of the sampled
    # faces' first edges) from the points' lowest corner, the 27 around each target's
    sample = faces[:: max(1, len(faces) // 4096)]
    typical = float(np.median(np.linalg.norm(points[sample[:, 1]] - points[sample[:, 0]], axis=1)))
    cells = np.floor((points - points.min(axis=0)) / (insertion.INDEX_REACH_EDGES * typical)).astype(np.int64)
    around = {tuple(c + np.array(d) - 1) for c in cells[targets] for d in np.ndindex(3, 3, 3)}
    inside = np.array([tuple(c) in around for c in cells.tolist()])
    assert 0 < len(rows) < len(faces) // 4
    np.testing.assert_array_equal(rows, np.flatnonzero(inside[faces].any(axis=1)))
    at = np.zeros(len(points), bool)
    at[faces[rows].ravel()] = True
    np.testing.assert_array_equal(ring, np.flatnonzero(at[faces].any(axis=1)))


def test_points_far_from_every_face_are_not_inserted():
    from hybrid_mesher import insertion

    points, normals, pivoted = _holey_random_sphere()
    far = np.array([[1e4, 1e4, 1e4], [-1e4, 0.0, 0.0]])
    points = np.concatenate([points, far])
    normals = np.concatenate([normals, [[0.0, 0.0, 1.0]] * 2])
    candidates = np.arange(len(points) - 2, len(points))
    result = insertion.insert_points(points, normals, pivoted.faces, candidates, max_distance=0.01)
    assert (result.status == insertion.OFF_SURFACE).all()
    np.testing.assert_array_equal(result.faces, pivoted.faces)


def _flat_grid(k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A k x k unit grid in the plane z = 0, two triangles per cell facing +z."""
    return plane_grid_mesh(np.arange(k, dtype=np.float64))


def test_a_point_just_below_a_vertex_is_inserted_without_folding_the_surface():
    """Noise along the normal puts a point nearly straight under a vertex: no triangle through
    it faces within 84 degrees of the normal, yet it must be used. It goes in last, with
    steep triangles that still face its side (seen from +z the surface stays a sheet)."""
    from hybrid_mesher import insertion

    points, faces = _flat_grid()
    centre = 3 * 8 + 3  # an inner vertex
    extra = points[[centre, centre, centre]] + [[0.01, 0.004, -0.2], [0.5, 0.3, 0.05], [0.0, 0.0, 0.0]]
    points = np.concatenate([points, extra])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    below, inside, duplicate = len(points) - 3, len(points) - 2, len(points) - 1
    result = insertion.insert_points(points, normals, faces, np.array([below, inside, duplicate]), max_distance=0.5)
    # the duplicate of a vertex cannot be a vertex of any face of non-zero area: it stays out
    assert result.status[:2].tolist() == [insertion.INSERTED, insertion.INSERTED]
    assert result.status[2] in (insertion.NEAR_VERTEX, insertion.FOLD)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean and report.vertices_used == len(points) - 1, report
    assert report.edges_boundary == 4 * 7  # the grid's border, unchanged
    f = result.faces
    up = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])[:, 2]
    assert (up > 0).all()  # every face, the steep ones too, faces +z
    steep = (f == below).any(axis=1)
    cos = up[steep] / np.linalg.norm(
        np.cross(points[f[steep, 1]] - points[f[steep, 0]], points[f[steep, 2]] - points[f[steep, 0]]), axis=1
    )
    assert cos.min() < insertion.INSERT_MIN_COS  # (which the first pass refused)
