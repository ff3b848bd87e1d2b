"""Open scans: generated open surfaces with random spacing come out facing the sensor side
(up) as one piece, and a viewpoint means the same in projected (large) coordinates.

The clouds are sampled at random (a minimum distance between points, no lattice), so the
spacing varies by about two to one, as in real scans.
"""

from __future__ import annotations

import json

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from helpers import random_sphere_cloud, vertex_array, write_ply_file
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from hybrid_mesher import normals as normals_module
from hybrid_mesher.cli import main
from hybrid_mesher.config import Settings
from hybrid_mesher.core import reconstruct
from hybrid_mesher.errors import ConfigError
from hybrid_mesher.files import mesh_file
from hybrid_mesher.streaming import mesh_file_streaming

#: a projected (UTM-like) offset: coordinates far from the origin
SHIFT = np.array([684000.0, 5017000.0, 0.0])


def random_disc_sample(size: float | tuple[float, float], spacing: float, seed: int) -> np.ndarray:
    """(m, 2) random points in ``[0, size]^2`` (or a ``size`` rectangle) whose median distance to their nearest
    neighbour is about ``spacing`` (from 0.8 to 1.9 times it): random candidates, each
    dropped if an earlier one is nearer than ``0.8 * spacing``."""
    rng = np.random.default_rng(seed)
    r = 0.8 * spacing
    sides = np.broadcast_to(np.asarray(size, np.float64), (2,))
    xy = rng.uniform(0.0, sides, (int(sides.prod() / (r * r)), 2))
    pairs = cKDTree(xy).query_pairs(r, output_type="ndarray")
    keep = np.ones(len(xy), bool)
    keep[pairs.max(axis=1)] = False
    return xy[keep]


def terrain(xy: np.ndarray) -> np.ndarray:
    """Rolling ground: slopes up to about 35 degrees."""
    return 0.35 * np.sin(1.3 * xy[:, 0]) * np.cos(0.9 * xy[:, 1]) + 0.08 * xy[:, 0]


def height_field_with_gaps(seed: int = 1, size: tuple[float, float] = (6.0, 6.0)) -> tuple[np.ndarray, float]:
    """Terrain over ``size`` with random spacing, and narrow gaps (strips and discs 2 to 3
    spacings wide) where the sampling misses."""
    spacing = 0.06
    xy = random_disc_sample(size, spacing, seed)
    rng = np.random.default_rng(seed + 100)
    gap = np.zeros(len(xy), bool)
    for _ in range(6):  # discs of 2-3 spacings across
        c = rng.uniform(0.5, np.asarray(size) - 0.5)
        gap |= np.linalg.norm(xy - c, axis=1) < rng.uniform(1.0, 1.5) * spacing
    for _ in range(3):  # strips of 2-3 spacings across, a metre long
        c, a = rng.uniform(1.0, np.asarray(size) - 1.0), rng.uniform(0, np.pi)
        d = np.array([np.cos(a), np.sin(a)])
        rel = xy - c
        along, across = rel @ d, rel @ np.array([-d[1], d[0]])
        gap |= (np.abs(along) < 0.5) & (np.abs(across) < rng.uniform(1.0, 1.5) * spacing)
    xy = xy[~gap]
    return np.column_stack([xy, terrain(xy)]), spacing


def ground_with_wall(seed: int = 2) -> tuple[np.ndarray, float]:
    """Gently sloping ground (x < 3) meeting a wall 1.2 high at its edge (x = 3), the
    highest part of the cloud; the wall overhangs the ground by 5 degrees, so its seen
    side faces -x and slightly down: voting with the normals at the top of the cloud
    (right for a closed object) would turn the whole surface over."""
    spacing = 0.05
    xy = random_disc_sample(3.0, spacing, seed)
    ground = np.column_stack([xy, 0.05 * xy[:, 0] + 0.03 * np.sin(2 * xy[:, 1])])
    uv = random_disc_sample(3.0, spacing, seed + 1)
    uv = uv[uv[:, 0] < 1.2 / np.cos(np.radians(10))]  # distance up the wall, along it
    lean = np.radians(-5)
    base_z = 0.05 * 3.0 + 0.03 * np.sin(2 * uv[:, 1])
    wall = np.column_stack([3.0 + uv[:, 0] * np.sin(lean), uv[:, 1], base_z + uv[:, 0] * np.cos(lean)])
    wall = wall[uv[:, 0] > 0.5 * spacing]  # not right on the ground's edge
    return np.concatenate([ground, wall]), spacing


def plane_with_hole(seed: int = 3) -> tuple[np.ndarray, float]:
    """A tilted plane over 4 x 4 with a round hole 0.8 across (16 spacings): too wide to fill."""
    spacing = 0.05
    xy = random_disc_sample(4.0, spacing, seed)
    xy = xy[np.linalg.norm(xy - 2.0, axis=1) > 0.4]
    return np.column_stack([xy, 0.2 * xy[:, 0] - 0.1 * xy[:, 1]]), spacing


def lumpy_blob(rng: np.random.Generator, centre: np.ndarray, radius: float, spacing: float) -> np.ndarray:
    """Random points about ``spacing`` apart on a lumpy closed blob (a tree crown): a sphere
    swollen by up to a quarter of its radius towards five random directions."""
    d = rng.normal(size=(int(2.5 * 4 * np.pi * radius**2 / spacing**2), 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    lobes = rng.normal(size=(5, 3))
    lobes /= np.linalg.norm(lobes, axis=1)[:, None]
    p = centre + d * (radius * (1 + 0.25 * np.maximum(d @ lobes.T, 0).max(axis=1) ** 3))[:, None]
    pairs = cKDTree(p).query_pairs(0.8 * spacing, output_type="ndarray")
    keep = np.ones(len(p), bool)
    keep[pairs.max(axis=1)] = False
    return p[keep]


def terrain_with_crowns(seed: int = 11, crowns: int = 7, seen_from_above: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Rolling ground over 8 x 8 and ``crowns`` lumpy blobs 0.4-0.6 across floating 1.2-1.8
    above it, apart from each other: an aerial tile with trees. ``seen_from_above`` keeps
    only the part of each crown above its lowest fifth (as an aerial scanner sees it),
    else the whole closed blob. Returns the points and each point's part (0: the ground,
    1...: the crowns)."""
    spacing = 0.06
    rng = np.random.default_rng(seed)
    xy = random_disc_sample(8.0, spacing, seed)
    parts = [np.column_stack([xy, terrain(xy)])]
    centres: list[np.ndarray] = []
    while len(centres) < crowns:
        c = rng.uniform(1.0, 7.0, 2)
        if all(np.linalg.norm(c - o) >= 1.6 for o in centres):
            centres.append(c)
    for c in centres:
        r = rng.uniform(0.4, 0.6)
        z = terrain(c[None])[0] + rng.uniform(1.2, 1.8)
        blob = lumpy_blob(rng, np.array([c[0], c[1], z]), r, spacing)
        parts.append(blob[blob[:, 2] > z - 0.2 * r] if seen_from_above else blob)
    part = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return np.concatenate(parts), part


def face_normals(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (m, 3) and areas (m,) of the faces."""
    f = np.asarray(faces, np.int64)
    cross = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])
    length = np.linalg.norm(cross, axis=1)
    return cross / length[:, None], 0.5 * length


def up_fraction(points: np.ndarray, faces: np.ndarray) -> float:
    """Area fraction of the faces whose normal has z > 0."""
    n, area = face_normals(points, faces)
    return float(area[n[:, 2] > 0].sum() / area.sum())


def components(faces: np.ndarray, n_points: int) -> tuple[int, float]:
    """Edge-connected components of a mesh and the share of faces in the largest."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_points, n_points))
    _, label = connected_components(graph, directed=False)
    counts = np.unique(label[f[:, 0]], return_counts=True)[1]
    return len(counts), float(counts.max() / len(f))


# --------------------------------------------------------------------------- the rule


@pytest.mark.parametrize("make", [height_field_with_gaps, ground_with_wall, plane_with_hole])
def test_open_surfaces_are_told_from_closed_ones(make):
    points, _ = make()
    assert normals_module.choose_orientation(points)[0] == "up"
    sphere, _ = random_sphere_cloud(4000, seed=4)
    rule, balance = normals_module.choose_orientation(sphere)
    assert rule == "outward" and balance < 0.05
    # two far outliers (as LiDAR and merged scans have) do not outweigh the object
    with_outliers = np.vstack([sphere, [[-1e4, -1e4, -1e4], [1e4, 1e4, 1e4]]])
    assert normals_module.choose_orientation(with_outliers)[0] == "outward"


def test_up_rule_turns_the_ground_up_and_spreads_over_the_wall():
    points, _ = ground_with_wall()
    pca = normals_module.pca_normals(points)
    out = normals_module.orient_normals_up(points, -pca * np.sign(pca[:, 2:3] + 1e-9))  # all down
    wall = np.abs(pca[:, 2]) < 0.5  # (and the crease at its foot)
    assert np.all(out[~wall, 2] > 0)
    assert np.all(out[wall, 0] < 0)  # the wall's seen side, over the ground
    # the top vote of the outward rule turns the surface over: the wall's top faces down
    assert np.all(normals_module.orient_normals_mst(points, pca)[~wall, 2] < 0)


def test_the_report_says_which_rule_was_used():
    points, _ = plane_with_hole()
    assert reconstruct(points).stats.orientation == "up"
    sphere, _ = random_sphere_cloud(3000, seed=5)
    assert reconstruct(sphere).stats.orientation == "outward"
    assert reconstruct(points, settings=Settings(orient="outward")).stats.orientation == "outward"
    eye = (2.0, 2.0, 10.0)
    assert reconstruct(points, settings=Settings(viewpoint=eye)).stats.orientation == "viewpoint"


def test_orient_and_viewpoint_must_agree():
    with pytest.raises(ConfigError, match="^orient up contradicts viewpoint") as e:
        Settings(orient="up", viewpoint=(0.0, 0.0, 1.0))
    assert e.value.said_with(lambda name: "--" + name).startswith("--orient up contradicts --viewpoint")
    with pytest.raises(ConfigError, match="needs viewpoint"):
        Settings(orient="viewpoint")
    with pytest.raises(ConfigError, match="^orient must be one of"):
        Settings(orient="down")


# --------------------------------------------------------------------------- generated open surfaces


def test_height_field_with_gaps_faces_up_as_one_piece():
    points, _ = height_field_with_gaps()
    result = reconstruct(points)
    assert result.stats.orientation == "up"
    assert up_fraction(points, result.faces) >= 0.99
    n, _ = face_normals(points, result.faces)
    assert np.mean(n[:, 2] > 0) >= 0.99
    count, largest = components(result.faces, len(points))
    assert count == 1, (count, largest)


def test_ground_with_wall_faces_up_and_the_wall_faces_its_open_side():
    points, _ = ground_with_wall()
    result = reconstruct(points)
    assert result.stats.orientation == "up"
    n, area = face_normals(points, result.faces)
    wall = np.abs(n[:, 2]) < 0.5
    assert area[wall].sum() > 0.1 * area.sum()  # the wall is meshed
    assert up_fraction(points, result.faces[~wall]) >= 0.99
    assert np.all(n[wall, 0] < 0)  # every wall face looks back over the ground
    count, largest = components(result.faces, len(points))
    assert count == 1, (count, largest)


def test_plane_with_hole_faces_up_as_one_piece_with_the_hole_open():
    points, spacing = plane_with_hole()
    result = reconstruct(points)
    n, _ = face_normals(points, result.faces)
    assert np.all(n[:, 2] > 0)
    count, _ = components(result.faces, len(points))
    assert count == 1
    centre = points[np.asarray(result.faces, np.int64)].mean(axis=1)
    assert np.linalg.norm(centre[:, :2] - 2.0, axis=1).min() > 0.4 - 2 * spacing  # not filled


def test_outward_rule_is_still_available_and_differs():
    # what a closed object gets: the top points face up, here the ground's highest part
    points, _ = height_field_with_gaps()
    up = reconstruct(points).normals
    outward = reconstruct(points, settings=Settings(orient="outward")).normals
    assert np.all(up[:, 2] > -0.3)
    assert np.array_equal(np.abs(up), np.abs(outward))


# --------------------------------------------------------------------------- height fields


@pytest.mark.parametrize("seen_from_above", [True, False])
def test_terrain_with_crowns_is_meshed_as_a_height_field_facing_up(seen_from_above):
    points, part = terrain_with_crowns(seen_from_above=seen_from_above)
    result = reconstruct(points)
    assert result.stats.orientation == "up" and result.stats.height_field
    n, _ = face_normals(points, result.faces)
    assert np.all(n[:, 2] > 0)  # the crowns too: sheets, not closed blobs half facing down
    # one piece for the ground and one for each crown, none of them joined
    f = np.asarray(result.faces, np.int64)
    assert np.all(part[f] == part[f[:, :1]])
    count, _ = components(result.faces, len(points))
    assert count == part.max() + 1
    for i in range(part.max() + 1):
        assert components(f[part[f[:, 0]] == i], len(points))[0] == 1, i
    # not as a height field (the rule of a cloud with steep parts), crowns keep their undersides
    blobs = reconstruct(points, settings=Settings(height_field=False))
    assert not blobs.stats.height_field
    if not seen_from_above:
        assert np.mean(face_normals(points, blobs.faces)[0][:, 2] <= 0) > 0.02


def test_which_clouds_are_height_fields():
    flat, _ = height_field_with_gaps()
    assert normals_module.is_height_field(flat)
    # a tall cloud (a range map, an object) is not, even if open and facing up
    assert not normals_module.is_height_field(flat * [0.2, 0.2, 1.0])
    # nor one with many steep normals (a wall, trunks, a room)
    walled, _ = ground_with_wall()
    assert normals_module.height_ratio(walled) <= normals_module.HEIGHT_FIELD_RATIO
    assert normals_module.steep_share(walled) > normals_module.HEIGHT_FIELD_STEEP_SHARE
    assert not normals_module.is_height_field(walled)
    assert not reconstruct(walled).stats.height_field
    # a far outlier above does not make a tile a height field; one to the side does not widen it
    assert not normals_module.is_height_field(np.vstack([flat, [[3.0, 3.0, 100.0]]]))
    assert normals_module.height_ratio(np.vstack([flat, [[1e4, 3.0, 0.0]]])) == pytest.approx(
        normals_module.height_ratio(flat), rel=0.01
    )
    sphere, _ = random_sphere_cloud(3000, seed=5)
    assert not reconstruct(sphere).stats.height_field  # outward: never a height field


def test_streamed_height_field_decides_once_and_faces_up(tmp_path):
    points, _ = terrain_with_crowns(seed=12)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    core_stats = mesh_file(src, tmp_path / "core.ply")
    stream_stats = mesh_file_streaming(src, tmp_path / "stream.ply", Settings(), n_slices=3)
    assert core_stats.height_field and stream_stats.height_field and stream_stats.slices == 3
    for name in ("core", "stream"):
        ply = plyfile.PlyData.read(str(tmp_path / f"{name}.ply"))
        faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
        assert np.all(face_normals(points, faces)[0][:, 2] > 0), name


# --------------------------------------------------------------------------- viewpoint in projected coordinates


def viewpoint_cloud() -> tuple[np.ndarray, np.ndarray]:
    """A height field centred on the origin with coordinates on a 2**-20 grid, so that
    adding :data:`SHIFT` is exact in float64, and a viewpoint 20 above it; long enough
    in x for four slices."""
    points, _ = height_field_with_gaps(seed=7, size=(16.0, 2.5))
    points = points - np.round(points.mean(axis=0), 3)
    points = np.round(points * 2.0**20) / 2.0**20
    assert np.array_equal((points + SHIFT) - SHIFT, points)
    return points, np.array([0.3, -0.2, 20.0])


def facing_fraction(points: np.ndarray, faces: np.ndarray, eye: np.ndarray) -> float:
    n, area = face_normals(points, faces)
    centre = points[np.asarray(faces, np.int64)].mean(axis=1)
    return float(area[np.einsum("ij,ij->i", n, eye - centre) > 0].sum() / area.sum())


def test_viewpoint_means_the_same_in_projected_coordinates_in_core():
    points, eye = viewpoint_cloud()
    local = reconstruct(points, settings=Settings(viewpoint=tuple(eye)))
    shifted = reconstruct(points + SHIFT, settings=Settings(viewpoint=tuple(eye + SHIFT)))
    assert facing_fraction(points, local.faces, eye) >= 0.99
    np.testing.assert_array_equal(shifted.faces, local.faces)
    np.testing.assert_array_equal(shifted.normals, local.normals)


@pytest.mark.parametrize("slices", [None, 4])
def test_viewpoint_means_the_same_in_projected_coordinates_from_files(tmp_path, slices):
    points, eye = viewpoint_cloud()
    faces = {}
    for name, offset in (("local", np.zeros(3)), ("utm", SHIFT)):
        src = write_ply_file(tmp_path / f"{name}.ply", vertex_array(points + offset, coord_dtype="f8"))
        out = tmp_path / f"{name}_mesh.ply"
        settings = Settings(viewpoint=tuple(eye + offset))
        if slices is None:
            stats = mesh_file(src, out, settings)
        else:
            stats = mesh_file_streaming(src, out, settings, n_slices=slices)
            assert stats.slices == slices
        assert stats.orientation == "viewpoint"
        ply = plyfile.PlyData.read(str(out))
        faces[name] = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
    assert facing_fraction(points, faces["local"], eye) >= 0.99
    np.testing.assert_array_equal(faces["utm"], faces["local"])


def test_streamed_run_follows_the_in_core_rule(tmp_path):
    points, _ = height_field_with_gaps(seed=8, size=(16.0, 2.5))
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    core_stats = mesh_file(src, tmp_path / "core.ply")
    stream_stats = mesh_file_streaming(src, tmp_path / "stream.ply", Settings(), n_slices=4)
    assert core_stats.orientation == stream_stats.orientation == "up"
    assert stream_stats.slices == 4
    ply = plyfile.PlyData.read(str(tmp_path / "stream.ply"))
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
    assert up_fraction(points, faces) >= 0.99


# --------------------------------------------------------------------------- command line


def run_cli(*args: object):
    """The command in this process, stderr kept apart."""
    try:  # click < 8.2 mixes stderr into output unless told otherwise
        runner = CliRunner(mix_stderr=False)
    except TypeError:
        runner = CliRunner()
    return runner.invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_command_line_orient_option_and_report(tmp_path):
    points, _ = plane_with_hole()
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    for rule, words in (("auto", "facing up, height field"), ("outward", "facing outwards")):
        js = tmp_path / f"{rule}.json"
        result = run_cli(src, "-o", tmp_path / f"{rule}.ply", "--orient", rule, "--stats-json", js)
        assert result.exit_code == 0, result.output
        assert f"normals       estimated, {words}" in result.stderr
        record = json.loads(js.read_text())
        expected = "outward" if rule == "outward" else "up"
        assert (record["normals_source"], record["orientation"]) == ("estimated", expected)
        assert record["height_field"] is (rule == "auto")
    js = tmp_path / "hf.json"
    result = run_cli(src, "-o", tmp_path / "hf.ply", "--height-field", "off", "--stats-json", js)
    assert result.exit_code == 0 and "normals       estimated, facing up\n" in result.stderr
    assert json.loads(js.read_text())["height_field"] is False
    result = run_cli(src, "-o", tmp_path / "bad.ply", "--orient", "up", "--viewpoint", "0,0,5")
    assert result.exit_code == 2 and not (tmp_path / "bad.ply").exists()
    assert "--orient up contradicts --viewpoint" in result.stderr
    assert len([line for line in result.stderr.splitlines() if line.startswith("Error")]) == 1
