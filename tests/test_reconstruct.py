"""reconstruct(): the whole in-core method on synthetic clouds, with and without normals."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from helpers import plane_grid_cloud, sphere_cloud, torus_cloud
from numpy.lib.recfunctions import structured_to_unstructured
from scipy.spatial import cKDTree

from hybrid_mesher import InputError, Settings, reconstruct
from hybrid_mesher.topology import boundary_edges, mesh_report


def _spacing(points: np.ndarray) -> float:
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


def density_sphere(n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """A sphere whose sampling density varies smoothly by a factor 4 from pole to pole."""
    k = np.arange(n) + 0.5
    z = -1.0 + 2.0 * np.log1p(3.0 * k / n) / np.log(4.0)
    r = np.sqrt(1.0 - z * z)
    phi = 2.0 * np.pi * k / ((1.0 + 5.0**0.5) / 2.0)
    normals = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return normals.copy(), normals


def _noisy(cloud: tuple[np.ndarray, np.ndarray], fraction: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    points, normals = cloud
    rng = np.random.default_rng(7)
    return points + rng.normal(0.0, fraction * _spacing(points), points.shape), normals


CLOSED = {
    "sphere": lambda: sphere_cloud(3000),
    "torus": lambda: torus_cloud(96, 32),
    "sphere-4x-density": lambda: density_sphere(),
    "sphere-noise": lambda: _noisy(sphere_cloud(3000)),
    "torus-noise": lambda: _noisy(torus_cloud(96, 32)),
}


@pytest.mark.parametrize("given_normals", [True, False], ids=["true-normals", "no-normals"])
@pytest.mark.parametrize("name", sorted(CLOSED))
def test_closed_surfaces_come_out_watertight(name, given_normals):
    points, normals = CLOSED[name]()
    result = reconstruct(points, normals if given_normals else None)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean, report
    assert report.edges_boundary == 0, report
    if name.endswith("-noise"):
        # a point pushed below the surface by the noise may be rolled over by the ball
        # (the surface closes above it, within the noise): one in a thousand at most
        assert report.vertices_used >= 0.999 * len(points)
    else:
        assert report.vertices_used == len(points)
    # every face is counter-clockwise seen from outside (all test surfaces enclose their axis)
    a, b, c = (points[result.faces[:, i]] for i in range(3))
    outward = (a + b + c) / 3
    if name.startswith("torus"):
        ring = outward.copy()
        ring[:, 2] = 0
        ring /= np.linalg.norm(ring, axis=1, keepdims=True)
        outward = outward - ring
    assert ((np.cross(b - a, c - a) * outward).sum(axis=1) > 0).all()


def test_regular_planar_grid_keeps_only_its_rim():
    points, normals = plane_grid_cloud(30, 30)
    for given in (normals, None):
        result = reconstruct(points, given)
        report = mesh_report(result.faces, len(points))
        assert report.is_clean
        assert report.vertices_used == len(points)
        rim = (points[:, 0] == 0) | (points[:, 0] == 29) | (points[:, 1] == 0) | (points[:, 1] == 29)
        be = boundary_edges(result.faces, len(points))
        assert len(be) == 4 * 29
        assert rim[be].all()


def test_same_input_same_faces():
    points, _ = _noisy(torus_cloud(60, 20))
    a = reconstruct(points).faces
    b = reconstruct(points).faces
    np.testing.assert_array_equal(a, b)


def test_diameter_chosen_from_spacing_is_logged(caplog):
    points, normals = sphere_cloud(1000)
    with caplog.at_level(logging.INFO, logger="hybrid_mesher"):
        result = reconstruct(points, normals)
    assert result.stats.diameter == pytest.approx(2 * _spacing(points), rel=0.05)
    assert "chosen from the point spacing" in caplog.text
    assert [p.diameter for p in result.stats.passes] == pytest.approx(
        [result.stats.diameter * f for f in (1.0, 1.5, 2.25)]
    )


def test_explicit_diameter_and_growth_schedule():
    points, normals = sphere_cloud(1000)
    s = _spacing(points)
    result = reconstruct(points, normals, diameter=2 * s, settings=Settings(max_diameter=8 * s))
    diameters = [p.diameter for p in result.stats.passes]
    assert diameters[0] == pytest.approx(2 * s)
    assert diameters[-1] == pytest.approx(8 * s)
    assert all(b <= 1.5 * a * (1 + 1e-9) for a, b in zip(diameters, diameters[1:]))


def test_non_finite_points_are_left_out():
    points, normals = sphere_cloud(1500)
    points = points.copy()
    points[[5, 77, 900]] = [np.nan, 0, 0], [np.inf, 1, 1], [0, -np.inf, 0]
    result = reconstruct(points, normals)
    used = np.unique(result.faces)
    assert not np.isin([5, 77, 900], used).any()
    assert len(used) == len(points) - 3


def test_exact_duplicates_are_meshed_once():
    points, normals = sphere_cloud(1500)
    doubled = np.vstack([points, points[:100]])
    result = reconstruct(doubled, np.vstack([normals, normals[:100]]))
    report = mesh_report(result.faces, len(doubled))
    assert report.is_clean and report.edges_boundary == 0
    assert not np.isin(np.arange(1500, 1600), result.faces).any()


def test_large_coordinate_offsets_mesh_like_the_origin():
    points, normals = sphere_cloud(2000, radius=5.0)
    offset = np.array([515368.0, 4918340.0, 2322.0])
    near = reconstruct(points, normals).faces
    far = reconstruct(points + offset, normals).faces
    np.testing.assert_array_equal(near, far)


def _as_layout(a: np.ndarray, layout: str) -> np.ndarray:
    """``a`` (n, 3) float32 values as the array kind named by ``layout``."""
    if layout == "float64":
        return a.astype(np.float64)
    if layout == "float32":
        return a.astype(np.float32)
    if layout == "fortran":
        return np.asfortranarray(a, dtype=np.float64)
    # "vertex-view": a read-only strided view into a PLY-like vertex record, as read_cloud gives
    rec = np.zeros(len(a), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("quality", "f4")])
    for k, name in enumerate("xyz"):
        rec[name] = a[:, k]
    view = structured_to_unstructured(rec[["x", "y", "z"]], copy=False)
    assert np.shares_memory(view, rec) and not view.flags.c_contiguous
    view.flags.writeable = False
    return view


@pytest.mark.parametrize("layout", ["float64", "float32", "fortran", "vertex-view"])
@pytest.mark.parametrize("dirty", [False, True], ids=["clean", "non-finite-duplicates-offset"])
def test_callers_arrays_are_left_exactly_as_given(layout, dirty):
    # the reconstruction sorts, centres and normalises its own copies; the caller's
    # arrays keep every byte, whatever their type and layout, and only their values count
    points, normals = sphere_cloud(3000, jitter=0.002)
    normals = 2.5 * normals  # not unit: normalised by the reconstruction
    if dirty:
        points = points + [1.0e4, -2.0e4, 3.0e3]  # centred by the reconstruction
        points[[3, 700]] = [np.nan, 0, 0], [0, np.inf, 0]
        points = np.vstack([points, points[10:40]])  # repeated points: meshed once
        normals = np.vstack([normals, normals[10:40]])
    points, normals = points.astype(np.float32), normals.astype(np.float32)
    settings = Settings(region_points=1000)  # several regions: the pivot's in-place sort too
    reference = reconstruct(points.astype(np.float64), normals.astype(np.float64), settings=settings)

    p, n = _as_layout(points, layout), _as_layout(normals, layout)
    p_before, n_before = p.tobytes(order="A"), n.tobytes(order="A")
    unchanged = []

    def progress(stage, done, total):  # also during the pivot: not even changed for a while
        unchanged.append(p.tobytes(order="A") == p_before and n.tobytes(order="A") == n_before)

    result = reconstruct(p, n, settings=settings, progress=progress)

    assert len(unchanged) > 3 and all(unchanged)
    assert p.tobytes(order="A") == p_before and n.tobytes(order="A") == n_before
    np.testing.assert_array_equal(result.faces, reference.faces)
    np.testing.assert_array_equal(result.normals, reference.normals)
    assert not np.shares_memory(result.normals, n)
    report = mesh_report(result.faces, len(p))
    assert report.is_clean and report.edges_boundary == 0


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((2, 3)), "too few usable points: 1 (at least 3 are needed)"),
        (np.array([[0.0, 0, 0], [1, 0, 0]]), "too few usable points: 2 (at least 3 are needed)"),
        (np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), "too few usable points: 2 (at least 3 are needed)"),
        (np.column_stack([np.arange(10.0), 2 * np.arange(10.0), np.zeros(10)]), "all points are collinear"),
    ],
)
def test_unusable_clouds_raise_input_error(points, message):
    with pytest.raises(InputError) as info:
        reconstruct(points)
    assert str(info.value) == message


# ----------------------------------------------------------------------------------------------
# pivoting and hole filling together
# ----------------------------------------------------------------------------------------------


def _sphere_with_caps_removed(cap_radius_in_diameters: float, centres: list[int]):
    points, normals = sphere_cloud(6000)
    d0 = 2.0 * _spacing(points)
    keep = np.ones(len(points), bool)
    for c in centres:
        keep &= np.linalg.norm(points - points[c], axis=1) > cap_radius_in_diameters * d0
    return points[keep], normals[keep], d0


def _assert_outward(points, faces):
    a, b, c = (points[faces[:, i]] for i in range(3))
    assert ((np.cross(b - a, c - a) * (a + b + c)).sum(axis=1) > 0).all()


def test_an_opening_wider_than_the_largest_ball_stays_open():
    """A point-free cap 3 diameters across (wider than the largest ball, 2.25 diameters) is
    an opening of the object, as a scan's base is: it stays open, with everything else closed."""
    points, normals, d0 = _sphere_with_caps_removed(1.5, [1500])
    report = mesh_report(reconstruct(points, normals).faces, len(points))
    assert report.is_clean, report
    assert report.boundary_loops == 1, report


def test_small_holes_in_a_sphere_close_onto_it():
    points, normals, d0 = _sphere_with_caps_removed(1.0, [10, 1500, 3000, 4500])  # 2 diameters across
    pivot_only = mesh_report(reconstruct(points, normals, settings=Settings(max_hole=0)).faces, len(points))
    assert pivot_only.edges_boundary > 0  # the balls alone leave some of the holes open
    result = reconstruct(points, normals)
    report = mesh_report(result.faces, len(points))
    assert report.is_clean, report
    assert report.edges_boundary == 0
    assert report.vertices_used == len(points)
    assert result.stats.holes_filled >= 1
    _assert_outward(points, result.faces)
    centroids = points[result.faces].mean(axis=1)
    assert np.abs(np.linalg.norm(centroids, axis=1) - 1.0).max() < 0.5 * d0


def test_a_large_cut_stays_open_by_default_and_closes_with_a_large_limit():
    points, normals, d0 = _sphere_with_caps_removed(5.0, [2000])  # ten diameters across
    default = reconstruct(points, normals)
    report = mesh_report(default.faces, len(points))
    assert report.is_clean and report.boundary_loops == 1
    assert report.edges_boundary > Settings().max_hole
    closed = reconstruct(points, normals, settings=Settings(max_hole=10 * report.edges_boundary))
    report = mesh_report(closed.faces, len(points))
    assert report.is_clean and report.edges_boundary == 0
    assert report.vertices_used == len(points)
    _assert_outward(points, closed.faces)


def test_progress_reports_every_pass():
    points, normals = sphere_cloud(1000)
    calls = []
    reconstruct(points, normals, progress=lambda stage, done, total: calls.append((stage, done, total)))
    n = len(Settings().diameters(2.0 * _spacing(points)))
    assert calls[0] == ("normals", 1, 1)
    assert [c for c in calls if c[0] == "pivot"] == [("pivot", k, n) for k in range(1, n + 1)]
    assert calls[-1] == ("holes", 1, 1)


def test_regions_and_threads_leave_the_output_unchanged():
    # several regions in the first pass; any number of threads gives the same faces
    points, normals = sphere_cloud(8000, jitter=0.005)
    settings = Settings(region_points=2000)
    one = reconstruct(points, normals, settings=settings, workers=1)
    two = reconstruct(points, normals, settings=settings, workers=2)
    np.testing.assert_array_equal(one.faces, two.faces)
    report = mesh_report(two.faces, len(points))
    assert report.is_clean and report.edges_boundary == 0 and report.vertices_used == len(points)
    assert two.stats.holes_found == 0 and two.stats.passes == one.stats.passes


def test_negative_region_points_is_a_config_error():
    from hybrid_mesher.errors import ConfigError

    with pytest.raises(ConfigError, match="region_points must be 0 or more, got -1"):
        Settings(region_points=-1)
