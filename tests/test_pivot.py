"""Ball pivoting kernel: topology invariants on synthetic clouds, continuation, rotated ball."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import plane_grid_cloud, sphere_cloud, torus_cloud
from scipy.spatial import cKDTree

from hybrid_mesher.pivot import ball_pivot
from hybrid_mesher.topology import mesh_report


def _spacing(points: np.ndarray) -> float:
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


def _diameters(points: np.ndarray) -> list[float]:
    s = _spacing(points)
    return [2.0 * s, 3.0 * s, 4.5 * s]


def _outward_fraction(points: np.ndarray, faces: np.ndarray, centre=(0.0, 0.0, 0.0)) -> float:
    a, b, c = (points[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    return float(((normal * ((a + b + c) / 3 - centre)).sum(axis=1) > 0).mean())


@pytest.mark.parametrize("kind", ["sphere", "torus"])
def test_closed_surface_is_watertight(kind):
    points, normals = sphere_cloud(2000) if kind == "sphere" else torus_cloud(72, 24)
    result = ball_pivot(points, normals, _diameters(points))
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    assert report.edges_boundary == 0
    assert report.vertices_used == len(points)
    # a closed oriented surface of genus g has Euler characteristic 2 - 2g
    edges = report.faces * 3 // 2
    assert len(points) - edges + report.faces == (2 if kind == "sphere" else 0)


def test_faces_counter_clockwise_seen_from_the_normals():
    points, normals = sphere_cloud(1500)
    result = ball_pivot(points, normals, _diameters(points))
    assert _outward_fraction(points, result.faces) == 1.0


def test_regular_grid_of_cocircular_points_is_manifold_with_rim_boundary():
    points, normals = plane_grid_cloud(25, 25, spacing=1.0)
    result = ball_pivot(points, normals, [2.0, 3.0])
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    assert report.vertices_used == len(points)
    assert report.boundary_loops == 1
    from hybrid_mesher.topology import boundary_edges

    rim = (points[:, 0] == 0) | (points[:, 0] == 24) | (points[:, 1] == 0) | (points[:, 1] == 24)
    assert rim[boundary_edges(result.faces, len(points))].all()
    # every grid square is split into exactly two triangles
    assert report.faces == 2 * 24 * 24


@pytest.mark.parametrize("flipped_fraction", [0.1, 0.2])
def test_rotated_ball_covers_flipped_normals(flipped_fraction):
    """Isolated flipped normals: the rotated ball bridges them (two of a triangle's three vertex
    normals must agree with it), hole filling closes what is left, and the sphere comes out
    watertight and outward, with far more points used than without the rotation."""
    from hybrid_mesher import Settings, reconstruct

    points, normals = sphere_cloud(2000)
    rng = np.random.default_rng(3)
    bad = normals.copy()
    bad[rng.random(len(points)) < flipped_fraction] *= -1
    result = reconstruct(points, bad, settings=Settings(rotate_ball=True))
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    assert report.edges_boundary == 0
    assert report.vertices_used >= 0.99 * len(points)
    assert _outward_fraction(points, result.faces) == 1.0
    unrotated = reconstruct(points, bad, settings=Settings(rotate_ball=False))
    assert mesh_report(unrotated.faces, len(points)).vertices_used < report.vertices_used - 0.05 * len(points)


def test_rotated_ball_does_not_creep_inside_out_along_a_thin_slab():
    """Two parallel sheets closer than the ball (a thin part), normals outward (down for the
    bottom sheet, up for the top one): no triangle may face against its vertex normals."""
    grid, _ = plane_grid_cloud(30, 30, spacing=1.0, jitter=0.2)
    bottom = grid.copy()
    top = grid + [0.5, 0.5, 1.2]  # 1.2 apart: less than the ball diameters below
    points = np.vstack([bottom, top])
    normals = np.vstack([np.tile([0.0, 0.0, -1.0], (len(grid), 1)), np.tile([0.0, 0.0, 1.0], (len(grid), 1))])
    result = ball_pivot(points, normals, [2.0, 3.0, 4.5], rotate_ball=True)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    a, b, c = (points[result.faces[:, i]] for i in range(3))
    face_normal = np.cross(b - a, c - a)
    agree = sum((face_normal * normals[result.faces[:, i]]).sum(axis=1) > 0 for i in range(3))
    assert (agree >= 2).all(), f"{int((agree < 2).sum())} of {len(agree)} faces face against their normals"
    assert report.vertices_used >= 0.95 * len(points)


def test_without_rotation_flipped_normals_leave_gaps():
    """The rotated ball is what closes the surface: without it the same cloud has holes or unused points."""
    points, normals = sphere_cloud(2000)
    rng = np.random.default_rng(3)
    bad = normals.copy()
    bad[rng.random(len(points)) < 0.3] *= -1
    result = ball_pivot(points, bad, _diameters(points), rotate_ball=False)
    report = mesh_report(result.faces, len(points))
    assert report.edges_boundary > 0 or report.vertices_used < len(points)


def test_pivoting_continues_from_initial_faces():
    points, normals = sphere_cloud(2000)
    full = ball_pivot(points, normals, _diameters(points)).faces
    upper = full[(points[full][:, :, 2] > 0.2).all(axis=1)]
    result = ball_pivot(points, normals, _diameters(points), initial_faces=upper)
    np.testing.assert_array_equal(result.faces[: len(upper)], upper)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean and report.edges_boundary == 0


def test_growing_ball_closes_sparse_region():
    # the lower half is sampled at half the density of the upper half
    points, normals = sphere_cloud(6000)
    keep = (points[:, 2] > 0) | (np.arange(len(points)) % 2 == 0)
    points, normals = points[keep], normals[keep]
    s = _spacing(points)
    small = mesh_report(ball_pivot(points, normals, [2.0 * s]).faces, len(points))
    grown = mesh_report(ball_pivot(points, normals, [2.0 * s, 3.0 * s, 4.5 * s]).faces, len(points))
    assert small.edges_boundary > 0
    assert grown.is_clean
    assert grown.edges_boundary < small.edges_boundary


def test_later_balls_go_only_where_the_ball_before_fell_through(monkeypatch):
    """A larger ball is tried at a front edge only where the smaller one touched no point:
    where it touched one but could make no face (clutter, a disagreeing normal), the
    sampling is not what stopped it. The clutter's edges are flagged and never queued again,
    while the sparse half of the plane still gets the larger balls."""
    import hybrid_mesher.pivot.fronts as fronts

    rng = np.random.default_rng(5)
    points, normals = plane_grid_cloud(40, 40, jitter=0.2, seed=5)
    sparse = (points[:, 0] > 20) & (np.arange(len(points)) % 2 == 0)
    points, normals = points[~sparse], normals[~sparse]
    clutter = rng.uniform([2.0, 2.0, 5.0], [14.0, 14.0, 11.0], (3000, 3))  # (out of the plane balls' reach)
    clutter_normals = rng.normal(size=(3000, 3))
    clutter_normals[:, 2] += 1.5  # (facing up on the whole, as a canopy's: seeds start there)
    clutter_normals /= np.linalg.norm(clutter_normals, axis=1, keepdims=True)
    points = np.concatenate([points, clutter])
    normals = np.concatenate([normals, clutter_normals])
    queued = []
    queue_front = fronts.queue_front

    def recorded(front, only_deferred=False):
        queue_front(front, only_deferred)
        ne = int(front.counters[1])
        live = front.enf[:ne] == 1
        queued.append((int(np.count_nonzero(live & (front.touched[:ne] == 1))),
                       int(np.count_nonzero(front.inq[:ne] & (front.touched[:ne] == 1)))))

    monkeypatch.setattr(fronts, "queue_front", recorded)
    result = ball_pivot(points, normals, [2.0, 3.0, 4.5], region_points=0)
    assert len(queued) == 3
    # the clutter leaves flagged front edges, and none of them is queued for a larger ball
    assert queued[1][0] > 0 and queued[2][0] >= queued[1][0]
    assert all(in_queue == 0 for _, in_queue in queued)
    # the larger balls still close the sparse half, whose edges the first ball fell through
    assert result.passes[1].triangles_added > 0
    plane = mesh_report(result.faces[(result.faces < 40 * 40 - int(sparse.sum())).all(axis=1)], len(points))
    assert plane.vertices_used == 40 * 40 - int(sparse.sum())


def test_deterministic():
    points, normals = torus_cloud(60, 20, jitter=0.05)
    a = ball_pivot(points, normals, _diameters(points)).faces
    b = ball_pivot(points, normals, _diameters(points)).faces
    np.testing.assert_array_equal(a, b)


def test_duplicate_faces_counted_beyond_two_million_vertices():
    from hybrid_mesher.topology import mesh_report

    big = 3_000_000
    faces = np.array([[0, 1, 2], [2, 1, 0], [big, big + 1, big + 2], [big + 2, big, big + 1], [1, 2, 3]])
    assert mesh_report(faces, big + 10).faces_duplicate == 2


# --- parallel first pass over regions ------------------------------------------------------


@pytest.mark.parametrize("kind", ["sphere", "torus"])
def test_regions_give_a_clean_closed_surface(kind):
    # 4 regions of 3000 points: the seams between them must close like the rest
    points, normals = sphere_cloud(12000, jitter=0.005) if kind == "sphere" else torus_cloud(200, 60)
    result = ball_pivot(points, normals, _diameters(points), region_points=len(points) // 4, workers=2)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    assert report.faces_duplicate == 0 and report.edges_orientation_conflict == 0
    assert report.edges_boundary == 0 == result.boundary_edges
    assert report.vertices_used == len(points)
    assert len(points) - report.faces * 3 // 2 + report.faces == (2 if kind == "sphere" else 0)
    if kind == "sphere":
        assert _outward_fraction(points, result.faces) == 1.0


def test_regions_output_does_not_depend_on_threads():
    points, normals = sphere_cloud(9000, jitter=0.005)
    runs = [ball_pivot(points, normals, _diameters(points), region_points=2000, workers=w) for w in (1, 2, 3)]
    for other in runs[1:]:
        np.testing.assert_array_equal(runs[0].faces, other.faces)
        assert runs[0].passes == other.passes
    # the first pass's statistics count the regions' triangles and seeds too
    assert runs[0].passes[0].seeds >= 4
    assert sum(p.triangles_added for p in runs[0].passes) == len(runs[0].faces)


def test_later_passes_in_regions_do_not_depend_on_threads(monkeypatch):
    # a sphere sampled at a third of the density below z = 0.3: the larger balls of the
    # later passes have front edges to pivot across the whole lower part, in every region
    import hybrid_mesher.pivot.driver as driver

    points, normals = sphere_cloud(16000, jitter=0.005)
    keep = (points[:, 2] > 0.3) | (np.arange(len(points)) % 3 == 0)
    points, normals = points[keep], normals[keep]
    splits = []
    split_front = driver.split_front

    def recorded(front, cuts, n_regions):
        fronts, aside, owner = split_front(front, cuts, n_regions)
        splits.append([int(np.count_nonzero(f.enf[: f.counters[1]] == 1)) for f in fronts])
        return fronts, aside, owner

    monkeypatch.setattr(driver, "split_front", recorded)
    runs = [ball_pivot(points, normals, _diameters(points), region_points=len(points) // 4, workers=w) for w in (1, 2, 3)]
    # both later passes of each run were split, with front edges in several regions
    assert len(splits) == 6 and all(len(counts) == 4 and np.count_nonzero(counts) >= 3 for counts in splits)
    for other in runs[1:]:
        np.testing.assert_array_equal(runs[0].faces, other.faces)
        assert runs[0].passes == other.passes
    assert all(p.triangles_added > 0 for p in runs[0].passes)
    assert sum(p.triangles_added for p in runs[0].passes) == len(runs[0].faces)
    report = mesh_report(runs[0].faces, len(points))
    assert report.is_clean and report.faces_duplicate == 0 and report.edges_orientation_conflict == 0
    assert runs[0].boundary_edges == report.edges_boundary
    # the seams of the later passes are closed over all points: about as few holes as the
    # cloud pivoted whole
    whole = mesh_report(ball_pivot(points, normals, _diameters(points), region_points=0).faces, len(points))
    assert report.edges_boundary <= whole.edges_boundary + 30
    assert report.vertices_used >= whole.vertices_used
    assert _outward_fraction(points, runs[0].faces) == 1.0


def test_region_count_ignores_workers_and_small_clouds_stay_whole():
    # below two regions' worth of points the cloud is pivoted at once, as without regions
    points, normals = torus_cloud(60, 20, jitter=0.05)
    whole = ball_pivot(points, normals, _diameters(points), region_points=0)
    default = ball_pivot(points, normals, _diameters(points), workers=2)
    np.testing.assert_array_equal(whole.faces, default.faces)
    assert default.passes[0].seeds == whole.passes[0].seeds


def test_boundary_edges_counted_on_open_surface():
    points, normals = plane_grid_cloud(30, 30, jitter=0.2)
    result = ball_pivot(points, normals, [2.0, 3.0], region_points=300)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean
    assert result.boundary_edges == report.edges_boundary > 0


@pytest.mark.parametrize("case", ["whole", "regions", "initial faces"])
def test_fronts_grown_from_tiny_capacities_give_the_same_faces(monkeypatch, case):
    # a pass that runs out of room stops before its next step and resumes after the arrays
    # grow: the faces must be those of a run that never ran out
    from hybrid_mesher.pivot.fronts import Front

    points, normals = sphere_cloud(6000, jitter=0.005)
    kwargs = {"region_points": 1500 if case == "regions" else 0}
    if case == "initial faces":
        kwargs["initial_faces"] = ball_pivot(points[:3000], normals[:3000], _diameters(points)[:1]).faces
    expected = ball_pivot(points, normals, _diameters(points), **kwargs)
    front_init, front_grow = Front.__init__, Front.grow
    made, grew = [], set()

    def tiny(self, vhead, seed_blocked, faces, edge_cap):
        front_init(self, vhead, seed_blocked, faces[:4], 4)
        made.append(self)

    def grow(self, *args):
        grew.add(id(self))
        front_grow(self, *args)

    monkeypatch.setattr(Front, "__init__", tiny)
    monkeypatch.setattr(Front, "grow", grow)
    result = ball_pivot(points, normals, _diameters(points), **kwargs)
    # every front had to grow (but the merged one: made at the size of the regions' edges)
    assert len(made) >= (5 if case == "regions" else 1)
    assert sum(id(f) not in grew for f in made) <= (1 if case == "regions" else 0)
    np.testing.assert_array_equal(result.faces, expected.faces)
    assert mesh_report(result.faces, len(points)).is_clean


def test_edges_between_closed_vertices_are_released(monkeypatch):
    # once no front edge is left at both ends of an edge no test looks at it again: its slot
    # is reused, so a closed surface keeps a small fraction of its edges at any time
    from hybrid_mesher.pivot.fronts import Front

    points, normals = sphere_cloud(20000, jitter=0.005)
    fronts = []
    front_init = Front.__init__

    def recorded(self, *args):
        front_init(self, *args)
        fronts.append(self)

    monkeypatch.setattr(Front, "__init__", recorded)
    result = ball_pivot(points, normals, _diameters(points), region_points=0)
    assert mesh_report(result.faces, len(points)).edges_boundary == 0
    (front,) = fronts
    slots_used = int(front.counters[1])
    assert slots_used < 0.25 * 1.5 * len(result.faces)
    assert int(np.count_nonzero(front.enf[:slots_used])) == 0  # all released in the end


def test_in_place_restores_the_arrays_and_gives_the_same_faces():
    points, normals = sphere_cloud(6000, jitter=0.005)
    expected = ball_pivot(points, normals, _diameters(points), region_points=1500)
    p, n = points.copy(), normals.astype(np.float32)  # (the kernels' normals type)
    result = ball_pivot(p, n, _diameters(points), region_points=1500, in_place=True)
    np.testing.assert_array_equal(result.faces, expected.faces)
    np.testing.assert_array_equal(p, points)
    np.testing.assert_array_equal(n, normals.astype(np.float32))
    with pytest.raises(ValueError, match="in_place"):
        ball_pivot(points.astype(np.float32), n, _diameters(points), in_place=True)
    with pytest.raises(ValueError, match="float32 normals"):
        ball_pivot(p, normals, _diameters(points), in_place=True)


def test_compacting_a_grown_front_before_one_in_the_buffer_keeps_both():
    # the first front outgrew its room (its faces have their own array, longer than the
    # room): moving them first would overwrite the second front's faces, still in the buffer
    from hybrid_mesher.pivot.driver import _compact

    buffer = np.zeros((12, 3), np.int32)
    buffer[4:7] = [[7, 8, 9], [10, 11, 12], [13, 14, 15]]
    grown = np.arange(18, dtype=np.int32).reshape(6, 3) + 100
    parts = [grown, buffer[4:7]]
    expected = np.concatenate([grown, buffer[4:7].copy()])
    np.testing.assert_array_equal(_compact(buffer, parts), expected)
    # parts that fit their room move back in place
    buffer2 = np.zeros((12, 3), np.int32)
    buffer2[5:7] = [[1, 2, 3], [4, 5, 6]]
    out = _compact(buffer2, [buffer2[0:2], buffer2[5:7]])
    assert out.base is buffer2 and out.tolist()[2:] == [[1, 2, 3], [4, 5, 6]]
