"""Normal estimation: PCA accuracy, outward MST orientation, viewpoint orientation, degenerate input."""

from __future__ import annotations

import numpy as np
import plyfile
import pytest
from helpers import SHARED_DATA

from hybrid_mesher.errors import ConfigError, InputError
from hybrid_mesher.normals import (
    continue_orientation,
    estimate_normals,
    orient_normals_mst,
    orient_normals_towards,
    pca_normals,
)
from hybrid_mesher.normals.neighbours import Neighbours, pca_core
from hybrid_mesher.normals.signs import kruskal_signs

# --------------------------------------------------------------------------- clouds


def fibonacci_sphere(n: int, radius: float = 1.0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Nearly uniform sphere samples and their outward normals."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5**0.5) * i
    s = np.sqrt(1.0 - z * z)
    normal = np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)
    return radius * normal + np.asarray(centre), normal


def sphere_spacing(n: int, radius: float = 1.0) -> float:
    return float(np.sqrt(4.0 * np.pi * radius**2 / n))


def torus(n: int, big: float = 1.0, small: float = 0.35, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform torus samples (rejection on the tube angle) and outward normals."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 2 * np.pi, 3 * n)
    v = rng.uniform(0, 2 * np.pi, 3 * n)
    accept = rng.uniform(0, big + small, 3 * n) < big + small * np.cos(v)
    u, v = u[accept][:n], v[accept][:n]
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    ring = np.stack([big * np.cos(u), big * np.sin(u), np.zeros_like(u)], axis=1)
    return ring + small * normal, normal


def plane_grid(m: int = 30, spacing: float = 0.1) -> np.ndarray:
    g = np.arange(m) * spacing
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(m * m)], axis=1)


def varying_density_sphere(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere whose sampling density grows 4x from the south to the north pole."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    keep = rng.uniform(size=4 * n) < 0.25 + 0.75 * (d[:, 2] + 1.0) / 2.0
    d = d[keep][:n]
    return d, d


def unsigned_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.abs(np.einsum("ij,ij->i", a, b)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def outward_fraction(normals: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0))


def random_flips(normals: np.ndarray, seed: int = 1) -> np.ndarray:
    return normals * np.random.default_rng(seed).choice([-1.0, 1.0], size=(len(normals), 1))


@pytest.fixture(scope="module")
def sphere():
    return fibonacci_sphere(3000)


@pytest.fixture(scope="module")
def noisy_sphere():
    p, t = fibonacci_sphere(3000)
    noise = np.random.default_rng(7).normal(scale=0.1 * sphere_spacing(3000), size=p.shape)
    return p + noise, t


@pytest.fixture(scope="module")
def ring():
    return torus(5000)


# --------------------------------------------------------------------------- PCA


def test_pca_normals_are_unit_and_match_the_sphere(sphere):
    p, truth = sphere
    n = pca_normals(p, k=16)
    assert n.shape == p.shape and n.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert unsigned_angle_deg(n, truth).max() < 2.0


def test_pca_normals_match_the_torus(ring):
    p, truth = ring
    err = unsigned_angle_deg(pca_normals(p), truth)
    # random (clumpy) sampling on a tube of radius 7 spacings: a few degrees at worst
    assert np.median(err) < 2.5 and np.percentile(err, 99) < 8.0


def test_pca_normals_tolerate_noise(noisy_sphere):
    p, truth = noisy_sphere
    err = unsigned_angle_deg(pca_normals(p), truth)
    assert np.median(err) < 3.0 and np.percentile(err, 99) < 8.0


def test_pca_normals_tolerate_density_variation():
    p, truth = varying_density_sphere(4000)
    err = unsigned_angle_deg(pca_normals(p), truth)
    assert np.median(err) < 2.0 and np.percentile(err, 99) < 6.0


def test_pca_normal_of_a_plane_is_exact_with_a_deterministic_sign():
    n = pca_normals(plane_grid())
    # the sign rule makes the largest-magnitude component positive: +z here
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (len(n), 1)), atol=1e-12)


def test_pca_sign_rule_largest_component_positive(ring):
    n = pca_normals(ring[0])
    big = np.abs(n).argmax(axis=1)
    assert np.all(n[np.arange(len(n)), big] > 0)


def test_pca_kernel_agrees_with_lapack():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(500, 3)) * [1.0, 0.6, 0.2]  # anisotropic: well separated eigenvalues
    nb = Neighbours(p, 12, 1)
    ours = pca_core(nb, 1)
    x = nb.points[nb.index]
    x -= x.mean(axis=1, keepdims=True)
    w, v = np.linalg.eigh(np.matmul(x.transpose(0, 2, 1), x))
    separated = (w[:, 1] - w[:, 0]) > 1e-6 * w[:, 2]
    assert separated.mean() > 0.9
    cos = np.abs(np.einsum("ij,ij->i", ours, v[:, :, 0]))
    assert np.all(cos[separated] > 1 - 1e-9)


def test_pca_is_independent_of_point_offset(sphere):
    p, _ = sphere
    a = pca_normals(p)
    b = pca_normals(p + [1e5, -2e5, 3e5])  # scanner coordinates far from the origin
    assert unsigned_angle_deg(a, b).max() < 0.01


# --------------------------------------------------------------------------- MST orientation


@pytest.mark.parametrize("name", ["sphere", "noisy_sphere", "ring"])
def test_estimate_normals_point_outwards(name, request):
    p, truth = request.getfixturevalue(name)
    n = estimate_normals(p, k=16)
    assert outward_fraction(n, truth) >= 0.995


def test_estimate_normals_point_outwards_with_density_variation():
    p, truth = varying_density_sphere(4000)
    assert outward_fraction(estimate_normals(p), truth) >= 0.995


@pytest.mark.parametrize("heaviest, expected", [(6, [1, 1, -1, -1]), (2, [1, 1, 1, 1])])
def test_spanning_tree_drops_the_heaviest_edge_of_an_inconsistent_cycle(heaviest, expected):
    # cycle 0-1-2-3-0 (flat edge ids 0, 2, 4, 6); signs say 1 and 2 disagree, so the
    # cycle cannot be satisfied and the heaviest edge's constraint is the one given up
    index = np.array([[1, 3], [2, 0], [3, 1], [0, 2], [4, 4]], dtype=np.int32)  # node 4: alone
    agree = np.array([[1, 1], [-1, 1], [1, -1], [1, 1], [1, 1]], dtype=np.int8)
    order = np.array([e for e in (0, 2, 4, 6) if e != heaviest] + [heaviest], dtype=np.int64)
    root, sign = kruskal_signs(order, index, agree, np.zeros(5, np.int8))
    assert len(set(root[:4])) == 1 and root[4] == 4
    np.testing.assert_array_equal(sign[:4] * sign[0], expected)


def test_prescribed_signs_are_kept_and_spread_over_their_piece():
    # path 0-1-2-3 whose normals all agree; node 4 alone. Fixing 0 at -1 turns the path.
    index = np.array([[1, 1], [0, 2], [1, 3], [2, 2], [4, 4]], dtype=np.int32)
    agree = np.ones((5, 2), np.int8)
    order = np.array([0, 2, 4, 6], dtype=np.int64)
    fixed = np.array([-1, 0, 0, 0, 0], np.int8)
    root, sign = kruskal_signs(order, index, agree, fixed)
    assert len(set(root[:4])) == 1 and root[4] == 4
    np.testing.assert_array_equal(sign[:4] * sign[0] * -1, [-1, -1, -1, -1])


def test_orient_mst_continues_a_reference_orientation(sphere):
    p, truth = sphere
    inward = -truth
    # a reference that says "inwards" at a few points turns their whole piece inwards
    rows = np.arange(0, len(p), 97)
    out = orient_normals_mst(p, truth, reference=(rows, inward[rows]))
    assert outward_fraction(out, inward) >= 0.995
    # without it the same sphere faces outwards
    assert outward_fraction(orient_normals_mst(p, inward), truth) >= 0.995
    # a reference that gives no side (at right angles, or zero) leaves the points free
    out = orient_normals_mst(p, inward, reference=(rows, np.zeros((len(rows), 3))))
    assert outward_fraction(out, truth) >= 0.995


def _wall(x0: float, x1: float, y: float = 0.0, h: float = 0.05) -> np.ndarray:
    """A vertical lattice strip in the plane ``y``, ``x0 <= x < x1``, ``0 <= z < 1``."""
    x, z = np.meshgrid(np.arange(x0, x1, h), np.arange(0.0, 1.0, h), indexing="ij")
    return np.column_stack([x.ravel(), np.full(x.size, y), z.ravel()])


def test_continued_orientation_spreads_from_the_kept_rows_over_their_piece():
    # a wall facing -y, except a band at one end that another part of the cloud decided
    # faces +y; and a second wall far away that nothing decides
    a, b = _wall(0.0, 4.0), _wall(0.0, 4.0, y=50.0)
    p = np.concatenate([a, b])
    given = np.tile([0.0, -1.0, 0.0], (len(p), 1)) * np.linspace(0.5, 2.0, len(p))[:, None]
    kept = np.zeros(len(p), bool)
    kept[:len(a)] = a[:, 0] < 0.5
    given[kept] *= -1.0
    out = continue_orientation(p, given, kept, k=8)
    np.testing.assert_array_equal(np.abs(out), np.abs(given))  # only signs change
    # the whole first wall takes the side of its kept band, the second keeps its own
    assert np.all(out[:len(a), 1] > 0) and np.all(out[len(a):, 1] < 0)
    # nothing kept: nothing changes
    np.testing.assert_array_equal(continue_orientation(p, given, np.zeros(len(p), bool), k=8), given)


def test_continued_orientation_under_the_up_rule_keeps_what_the_rule_prescribes():
    # a floor facing down (as a piece the driver turned over would) and a wall apart from
    # it: under "up" the floor's normals keep the sign they have (they are not prescribed
    # up again, against the driver), and the wall continues its kept band
    floor = plane_grid(20, 0.05) + np.array([5.0, 5.0, 0.0])
    wall = _wall(0.0, 2.0)
    p = np.concatenate([floor, wall])
    given = np.concatenate([np.tile([0.0, 0.0, -1.0], (len(floor), 1)), np.tile([0.0, -1.0, 0.0], (len(wall), 1))])
    kept = np.zeros(len(p), bool)
    kept[len(floor):] = wall[:, 0] < 0.3
    given[kept] *= -1.0
    out = continue_orientation(p, given, kept, k=8, rule="up")
    assert np.all(out[:len(floor), 2] == -1.0)
    assert np.all(out[len(floor):, 1] == 1.0)


def test_orient_mst_repairs_random_signs_and_keeps_lengths(ring):
    p, truth = ring
    given = random_flips(truth * np.linspace(0.5, 2.0, len(truth))[:, None])
    out = orient_normals_mst(p, given)
    # only signs change
    np.testing.assert_array_equal(np.abs(out), np.abs(given))
    assert outward_fraction(out, truth) >= 0.995


def test_orient_mst_inside_out_sphere_is_turned_outwards(sphere):
    p, truth = sphere
    assert outward_fraction(orient_normals_mst(p, -truth), truth) == 1.0


def test_orient_mst_handles_several_components_and_tiny_ones():
    a, ta = fibonacci_sphere(1500, radius=1.0)
    b, tb = fibonacci_sphere(800, radius=0.5, centre=(10.0, 0.0, 0.0))
    pair = np.array([[-20.0, 0.0, 0.0], [-20.0, 0.0, 0.01]])
    single = np.array([[0.0, 30.0, 0.0]])
    p = np.concatenate([a, b, pair, single])
    given = np.concatenate([random_flips(ta, 2), -tb, [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], [[0.0, 0.0, -1.0]]])
    out = orient_normals_mst(p, given, k=8)
    assert np.isfinite(out).all()
    assert outward_fraction(out[:1500], ta) == 1.0
    assert outward_fraction(out[1500:2300], tb) == 1.0
    np.testing.assert_array_equal(np.abs(out), np.abs(given))


@pytest.mark.parametrize("stray_normal", [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
def test_a_stray_point_does_not_outvote_the_surface(stray_normal):
    # a stray point far out in the plane, with a normal unrelated to the plane's, must
    # not decide which way the plane faces
    p = np.concatenate([plane_grid(), [[100.0, 1.5, 0.0]]])
    given = np.concatenate([np.tile([0.0, 0.0, -1.0], (len(p) - 1, 1)), [stray_normal]])
    assert np.all(orient_normals_mst(p, random_flips(given))[:-1, 2] == 1.0)


def test_open_plane_is_oriented_up():
    p = plane_grid()
    down = np.tile([0.0, 0.0, -1.0], (len(p), 1))
    np.testing.assert_array_equal(orient_normals_mst(p, random_flips(down)), -down)
    assert np.all(estimate_normals(p)[:, 2] > 0.999)


def test_open_height_field_is_oriented_up():
    p = plane_grid(40, 0.05)
    p[:, 2] = 0.2 * np.sin(3 * p[:, 0]) * np.cos(2 * p[:, 1])
    assert np.all(estimate_normals(p)[:, 2] > 0)


@pytest.mark.parametrize(
    "name, least",
    [
        ("bunny/bun_zipper_res2.ply", 0.995),
        # robe folds: sheets a spacing or two apart, the case the gap penalty is for
        ("happy_buddha/happy_vrip_res3.ply", 0.97),
    ],
)
def test_scans_agree_with_their_mesh_normals(name, least):
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"]
    p = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    truth = np.zeros_like(p)
    for c in range(3):
        np.add.at(truth, faces[:, c], fn)  # area-weighted vertex normals of the reference mesh
    used = np.linalg.norm(truth, axis=1) > 0
    n = estimate_normals(p)
    assert outward_fraction(n[used], truth[used]) >= least


# --------------------------------------------------------------------------- viewpoint


def test_orient_towards_viewpoint():
    p = plane_grid()
    n = pca_normals(p)
    up = orient_normals_towards(p, -n, np.array([0.5, 0.5, 10.0]))
    down = orient_normals_towards(p, n, np.array([0.5, 0.5, -10.0]))
    assert np.all(up[:, 2] == 1.0) and np.all(down[:, 2] == -1.0)


def test_estimate_normals_towards_viewpoint_inside_sphere(sphere):
    p, truth = sphere
    n = estimate_normals(p, viewpoint=np.zeros(3))
    assert np.all(np.einsum("ij,ij->i", n, truth) < 0)
    np.testing.assert_array_equal(n, orient_normals_towards(p, pca_normals(p), np.zeros(3)))


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize("n", [1, 2, 3, 5, 16])
def test_fewer_points_than_neighbours(n):
    p = np.random.default_rng(n).normal(size=(n, 3))
    for out in (pca_normals(p, k=16), estimate_normals(p, k=16)):
        assert out.shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)


def test_empty_cloud():
    assert estimate_normals(np.zeros((0, 3))).shape == (0, 3)
    assert pca_normals(np.zeros((0, 3))).shape == (0, 3)
    assert orient_normals_mst(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)


def test_identical_points_give_unit_normals():
    p = np.tile([1.0, 2.0, 3.0], (40, 1))
    out = estimate_normals(p)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)


def test_collinear_points_give_orthogonal_unit_normals():
    t = np.linspace(0.0, 1.0, 50)
    direction = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    p = t[:, None] * direction
    out = estimate_normals(p)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    assert np.abs(out @ direction).max() < 1e-9


def test_duplicated_sphere_keeps_accuracy_and_orientation(sphere):
    p, truth = sphere
    p3 = np.repeat(p, 3, axis=0)
    t3 = np.repeat(truth, 3, axis=0)
    out = estimate_normals(p3, k=16)
    assert np.isfinite(out).all()
    assert unsigned_angle_deg(out, t3).max() < 3.0
    assert outward_fraction(out, t3) >= 0.995


def test_zero_normals_are_left_zero(sphere):
    p, truth = sphere
    given = truth.copy()
    given[::10] = 0.0
    out = orient_normals_mst(p, given)
    assert np.isfinite(out).all() and np.all(out[::10] == 0.0)


# --------------------------------------------------------------------------- determinism


def test_results_are_reproducible(ring):
    p, _ = ring
    a = estimate_normals(p)
    b = estimate_normals(p)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, estimate_normals(p, workers=1))
    np.testing.assert_array_equal(pca_normals(p), pca_normals(p, workers=1))


def test_threaded_blocks_match_one_thread():
    p, _ = fibonacci_sphere(30_000)  # large enough to be split across threads
    np.testing.assert_array_equal(estimate_normals(p, workers=2), estimate_normals(p, workers=1))


# --------------------------------------------------------------------------- bad arguments


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((4, 2)), "points must be an (n, 3) array, got shape (4, 2)"),
        (np.array([[0.0, 0.0, np.nan], [1.0, 0.0, 0.0]]), "points contain 1 rows with NaN or inf coordinates"),
    ],
)
def test_bad_points(points, message):
    with pytest.raises(InputError) as err:
        estimate_normals(points)
    assert str(err.value) == message


def test_bad_arguments():
    p = plane_grid(5)
    with pytest.raises(ConfigError, match=r"^the number of neighbours k must be a positive integer, got 0$"):
        pca_normals(p, k=0)
    with pytest.raises(ConfigError, match=r"^viewpoint must be three finite numbers X,Y,Z"):
        estimate_normals(p, viewpoint=np.array([0.0, 1.0]))
    with pytest.raises(InputError) as err:
        orient_normals_mst(p, np.zeros((3, 3)))
    assert str(err.value) == "normals must be an (25, 3) array matching the points, got shape (3, 3)"
