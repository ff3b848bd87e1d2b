"""Scan sets: .conf files, scans in the common frame, scanner normals, one layer, point insertion, file to file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import plyfile
import pytest
from helpers import plane_grid_cloud, vertex_array, write_ply_file
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hybrid_mesher.config import Settings
from hybrid_mesher.errors import ConfigError, InputError, OutputError
from hybrid_mesher.io.conf import quaternion_matrix, read_conf
from hybrid_mesher.insertion import INSERTED, insert_points
from hybrid_mesher.scans import (
    facing,
    mesh_scans,
    read_scans,
    reconstruct_scans,
    scanner_normals,
    select_best_views,
)
from hybrid_mesher.topology import mesh_report

# --------------------------------------------------------------------------- synthetic scan sets


def view_rotation(direction: np.ndarray, roll: float = 0.3) -> np.ndarray:
    """R whose third row is ``direction``: the scan frame's +z axis maps to it (``e_z @ R``)."""
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.array([x, y, z])


def sphere_scans(
    n_per_scan: int = 900,
    directions=((1, 0, 0.3), (-1, 0.2, 0), (0, 1, -0.2), (0.2, -1, 0), (0, 0, 1), (0.1, 0, -1)),
    misalign: float = 0.1,
    noise: float = 0.02,
    seed: int = 0,
):
    """Range scans of the unit sphere seen from scanners far away in ``directions``.

    Each scan samples the cap facing its scanner independently (so scans interleave), with
    range noise of ``noise`` spacings along the view direction and a rigid registration
    error of ``misalign`` spacings. Returns a list of (common-frame points, R, t) and the
    spacing of one scan.
    """
    rng = np.random.default_rng(seed)
    spacing = np.sqrt(2 * np.pi / n_per_scan)  # a cap of about half the sphere per scan
    scans = []
    for d in directions:
        d = np.asarray(d, float) / np.linalg.norm(d)
        # stratified sampling of the visible cap: jittered Fibonacci points, kept where seen
        m = 2 * n_per_scan
        k = np.arange(m) + rng.uniform(0.2, 0.8, m)
        zc = 1 - 2 * k / m
        r = np.sqrt(np.maximum(0, 1 - zc * zc))
        phi = 2 * np.pi * k / ((1 + 5**0.5) / 2) + rng.uniform(0, 2 * np.pi)
        p = np.column_stack([r * np.cos(phi), r * np.sin(phi), zc])
        p = p[p @ d > 0.15]
        p = p + np.outer(rng.normal(0, noise * spacing, len(p)), d)
        shift = rng.normal(size=3)
        p = p + misalign * spacing * shift / np.linalg.norm(shift)
        R = view_rotation(d, roll=rng.uniform(0, 2 * np.pi))
        t = rng.uniform(-0.5, 0.5, 3)
        scans.append((p, R, t))
    return scans, spacing


def write_scan_set(folder: Path, scans, *, extra: bool = True) -> Path:
    """Each scan as a PLY file in its own frame, plus bun.conf-style alignment; returns the conf path."""
    lines = ["camera 0 0 0 0 0 0 1"]
    for i, (p, R, t) in enumerate(scans):
        local = (p - t) @ R.T  # inverse of P @ R + t
        props = {"intensity": np.full(len(p), i, np.uint8), "confidence": np.linspace(0, 1, len(p)).astype("f4")}
        if i == 0:
            props["only_in_first"] = np.zeros(len(p), "f4")
        write_ply_file(folder / f"scan{i}.ply", vertex_array(local, coord_dtype="f8", extra=props if extra else None))
        q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
        lines.append(f"bmesh scan{i}.ply " + " ".join(repr(float(v)) for v in (*t, *q)))
    conf = folder / "scans.conf"
    conf.write_text("\n".join(lines) + "\n")
    return conf


def components_fraction(faces: np.ndarray) -> float:
    """Share of the faces in the largest edge-connected component."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, inv = np.unique(e[:, 0] * (f.max() + 1) + e[:, 1], return_inverse=True)
    fid = np.tile(np.arange(len(f)), 3)
    g = coo_matrix((np.ones(len(fid)), (fid, inv)), shape=(len(f), inv.max() + 1))
    _, lab = connected_components(g @ g.T, directed=False)
    return np.bincount(lab).max() / len(f)


def assert_clean(faces: np.ndarray, n: int) -> None:
    report = mesh_report(faces, n)
    assert report.faces_bad_index == 0
    assert report.faces_degenerate == 0
    assert report.faces_duplicate == 0
    assert report.edges_nonmanifold == 0
    assert report.edges_orientation_conflict == 0


# --------------------------------------------------------------------------- .conf files


def test_quaternion_matrix_matches_scipy():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, 4)):
        np.testing.assert_allclose(quaternion_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
    with pytest.raises(ValueError):
        quaternion_matrix([0, 0, 0, 0])


def test_read_conf_resolves_paths_and_skips_camera(tmp_path):
    conf = tmp_path / "a.conf"
    conf.write_text(
        "camera -0.0172 -0.0936 -0.734  -0.0461723 0.970603 -0.235889 0.0124573\n"
        "\n# a comment\n"
        "bmesh s0.ply 0 0 0 0 0 0 1\n"
        "bmesh sub/s1.ply 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"
        f"bmesh {tmp_path / 'abs.ply'} 0 0 0 0 0 0 2\n"
    )
    poses = read_conf(conf)
    expected = [tmp_path / "s0.ply", tmp_path / "sub" / "s1.ply", tmp_path / "abs.ply"]
    assert [p.path for p in poses] == [str(e) for e in expected]
    assert poses[1].source == f"{conf}:5"
    np.testing.assert_array_equal(poses[1].translation, [1, 2, 3])
    np.testing.assert_allclose(poses[2].quaternion, [0, 0, 0, 1])  # normalised
    # 90 degrees about z: (1, 0, 0) as a row vector goes to (1, 0, 0) @ R + t
    np.testing.assert_allclose(poses[1].to_common([[1.0, 0.0, 0.0]]), [[1.0, 1.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(poses[1].rotate([[1.0, 0.0, 0.0]]), [[0.0, -1.0, 0.0]], atol=1e-12)


@pytest.mark.parametrize(
    "text, message",
    [
        ("bmesh a.ply 0 0 0 0 0 1\n", "line 1: expected 'bmesh FILE tx ty tz qx qy qz qw', got 8 fields"),
        (
            "camera 1 2 3\nbmesh a.ply 0 0 0 0 0 0 1 9\n",
            "line 2: expected 'bmesh FILE tx ty tz qx qy qz qw', got 10 fields",
        ),
        ("bmesh a.ply 0 0 zero 0 0 0 1\n", "line 1: 'zero' is not a number"),
        ("bmesh a.ply 0 0 nan 0 0 0 1\n", "line 1: 'nan' is not a finite number"),
        ("\nbmesh a.ply 0 0 0 0 0 0 0\n", "line 2: the rotation quaternion is zero"),
        (
            "bmesh a.ply 0 0 0 0 0 0 1\nmesh b.ply 0 0 0 0 0 0 1\n",
            "line 2: unknown keyword 'mesh' (expected bmesh or camera)",
        ),
        ("camera 0 0 0 0 0 0 1\n# nothing\n", "no 'bmesh' line: the file lists no scans"),
    ],
)
def test_read_conf_malformed(tmp_path, text, message):
    conf = tmp_path / "bad.conf"
    conf.write_text(text)
    with pytest.raises(InputError) as e:
        read_conf(conf)
    assert str(e.value) == f"{conf}: {message}"


def test_read_conf_missing(tmp_path):
    with pytest.raises(InputError, match=r"nope\.conf: no such file$"):
        read_conf(tmp_path / "nope.conf")


# --------------------------------------------------------------------------- reading scan sets


def test_read_scans_places_scans_in_common_frame(tmp_path):
    scans, _ = sphere_scans(n_per_scan=300)
    conf = write_scan_set(tmp_path, scans)
    s = read_scans(conf)
    truth = np.vstack([p for p, _, _ in scans])
    np.testing.assert_allclose(s.points, truth, atol=1e-9)
    assert [len(x) for x in s.scans] == [len(p) for p, _, _ in scans]
    np.testing.assert_array_equal(np.bincount(s.scan_index), [len(p) for p, _, _ in scans])
    # common properties kept in the first scan's order; one present only in scan 0 is not
    assert s.vertex.dtype.names == ("x", "y", "z", "intensity", "confidence")
    np.testing.assert_array_equal(s.vertex["intensity"], s.scan_index)
    # the Stanford convention: scanners far out on each scan frame's +z axis
    for scan, (_, R, t) in zip(s.scans, scans):
        np.testing.assert_allclose(scan.scanner, [*R[2], 0.0], atol=1e-12)
    # "origin": the scan frame's origin, t in the common frame
    s2 = read_scans(conf, scanner="origin")
    np.testing.assert_allclose(s2.scanners, [[*t, 1.0] for _, _, t in scans], atol=1e-12)
    assert np.isnan(read_scans(conf, scanner="none").scanners).all()


def test_read_scans_not_the_other_convention(tmp_path):
    """P @ R + t, not R p + t: a rotated scan lands on the others only with the first."""
    scans, spacing = sphere_scans(n_per_scan=300, misalign=0.0, noise=0.0)
    conf = write_scan_set(tmp_path, scans)
    s = read_scans(conf)
    others = cKDTree(s.points[s.scan_index != 0])
    mine = s.points[s.scan_index == 0]
    right = np.median(others.query(mine)[0])
    assert right < 0.5 * spacing
    p, R, t = scans[0]
    wrong = ((p - t) @ R.T) @ R.T + t  # R p + t with p in the scan frame, as row vectors
    assert np.median(others.query(wrong)[0]) > max(spacing, 3 * right)


def test_read_scans_plain_ply_files_and_mixed(tmp_path):
    scans, _ = sphere_scans(n_per_scan=200)
    conf = write_scan_set(tmp_path / "", scans[:2])
    world = scans[2][0]
    extra = write_ply_file(tmp_path / "world.ply", vertex_array(world, extra={"intensity": np.zeros(len(world), "u1")}))
    s = read_scans([conf, extra])
    assert len(s.scans) == 3
    np.testing.assert_allclose(s.points[s.scan_index == 2], scans[2][0], atol=1e-6)  # float32 file
    assert np.isnan(s.scans[2].scanner).all() and np.isfinite(s.scans[0].scanner).all()
    assert s.vertex.dtype.names == ("x", "y", "z", "intensity")
    assert s.vertex.dtype["x"] == np.float64  # float32 and float64 inputs: the wider type


def test_read_scans_drops_nonfinite_rows(tmp_path):
    p, _ = plane_grid_cloud(5, 5)
    p[3, 1] = np.nan
    path = write_ply_file(tmp_path / "a.ply", vertex_array(p))
    s = read_scans([path, path])
    assert len(s) == 48 and s.points_dropped == 2 and [x.points_dropped for x in s.scans] == [1, 1]


def test_read_scans_errors_name_conf_line(tmp_path):
    conf = tmp_path / "set.conf"
    conf.write_text("bmesh missing.ply 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError) as e:
        read_scans(conf)
    assert str(e.value) == f"{conf}: line 1: {tmp_path / 'missing.ply'}: no such file"
    with pytest.raises(ConfigError, match="scanner must be one of"):
        read_scans(conf, scanner="behind")
    with pytest.raises(InputError, match="no input files"):
        read_scans([])


# --------------------------------------------------------------------------- normals and one layer


def test_scanner_normals_face_out_on_every_scan():
    scans, _ = sphere_scans(n_per_scan=400)
    points = np.vstack([p for p, _, _ in scans])
    index = np.repeat(np.arange(len(scans)), [len(p) for p, _, _ in scans])
    scanners = np.array([[*R[2], 0.0] for _, R, _ in scans])
    n = scanner_normals(points, index, scanners, k=12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    outward = np.einsum("ij,ij->i", n, points / np.linalg.norm(points, axis=1, keepdims=True))
    assert (outward > 0).all() and np.median(outward) > 0.99
    # a scanner position works the same way (one far out along each direction)
    far = np.array([[*(10 * R[2]), 1.0] for _, R, _ in scans])
    np.testing.assert_array_equal(np.sign(facing(points, n, far[0])[index == 0]), 1)
    with pytest.raises(InputError, match="no known scanner"):
        scanner_normals(points, index, np.full((len(scans), 4), np.nan))


def test_select_best_views_one_layer_covering_everything():
    scans, spacing = sphere_scans(n_per_scan=600)
    points = np.vstack([p for p, _, _ in scans])
    index = np.repeat(np.arange(len(scans)), [len(p) for p, _, _ in scans])
    scanners = np.array([[*R[2], 0.0] for _, R, _ in scans])
    n = scanner_normals(points, index, scanners)
    keep = select_best_views(points, n, index, scanners)
    assert 0.3 * len(points) < keep.sum() < 0.7 * len(points)
    # every point lies near a kept one: nothing of the surface is lost
    assert cKDTree(points[keep]).query(points)[0].max() < 1.5 * spacing
    # kept points were seen more squarely than the ones left out
    view = np.abs(np.einsum("ij,ij->i", n, scanners[index, :3]))
    assert np.median(view[keep]) > np.median(view[~keep])
    # with unknown scanners the first listed scan wins: scan 0 keeps every point
    keep0 = select_best_views(points, n, index, np.full_like(scanners, np.nan))
    assert keep0[index == 0].all()


# --------------------------------------------------------------------------- insertion


def grid_mesh(nx=12, ny=12):
    """A triangulated planar grid (counter-clockwise seen from +z)."""
    p, _ = plane_grid_cloud(nx, ny)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    v = (i * ny + j).ravel()
    faces = np.vstack([np.column_stack([v, v + ny, v + ny + 1]), np.column_stack([v, v + ny + 1, v + 1])])
    return p, faces


@pytest.mark.parametrize("seed", range(4))
def test_insert_points_keeps_mesh_manifold_and_oriented(seed):
    p, faces = grid_mesh()
    rng = np.random.default_rng(seed)
    extra = np.column_stack([rng.uniform(0, 11, 300), rng.uniform(0, 11, 300), rng.normal(0, 0.05, 300)])
    # some right on edges and on vertices, some far above, some outside
    extra[:10, 0] = np.round(extra[:10, 0])
    extra[10:15, :2] = np.round(extra[10:15, :2]) + 1e-9
    extra[15:20, 2] = 3.0
    extra[20:25, 0] = 14.0
    points = np.vstack([p, extra])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    cand = np.arange(len(p), len(points))
    res = insert_points(points, normals, faces, cand, max_distance=0.5)
    assert_clean(res.faces, len(points))
    inserted = res.status == INSERTED
    assert inserted.sum() > 250
    assert not inserted[15:25].any()  # too far above, or beyond the boundary
    used = np.zeros(len(points), bool)
    used[res.faces.ravel()] = True
    np.testing.assert_array_equal(used[cand], inserted)
    # two faces per point inside, one per point on a boundary edge
    assert inserted.sum() <= len(res.faces) - len(faces) <= 2 * inserted.sum()
    # every face still faces +z
    f = res.faces
    nz = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])[:, 2]
    assert (nz > 0).all()
    counts = res.counts()
    assert counts["inserted"] == inserted.sum() and sum(counts.values()) == len(cand)


def test_insert_points_is_deterministic_and_skips_used_points():
    p, faces = grid_mesh(6, 6)
    rng = np.random.default_rng(7)
    extra = np.column_stack([rng.uniform(0, 5, 40), rng.uniform(0, 5, 40), np.zeros(40)])
    points = np.vstack([p, extra])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    cand = np.r_[3, np.arange(len(p), len(points))]  # point 3 is already a vertex
    a = insert_points(points, normals, faces, cand, max_distance=1.0)
    b = insert_points(points, normals, faces, cand, max_distance=1.0)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.status[0] == 0
    # normals facing away: nothing goes in
    c = insert_points(points, -normals, faces, cand, max_distance=1.0)
    assert (c.status[1:] != INSERTED).all()


# --------------------------------------------------------------------------- scans to mesh


def test_reconstruct_scans_one_surface_through_all_points():
    scans, spacing = sphere_scans(n_per_scan=700, misalign=0.15)
    points = np.vstack([p for p, _, _ in scans])
    index = np.repeat(np.arange(len(scans)), [len(p) for p, _, _ in scans])
    scanners = np.array([[*R[2], 0.0] for _, R, _ in scans])
    res = reconstruct_scans(points, index, scanners)
    assert_clean(res.faces, len(points))
    st = res.stats
    assert st.normals_source == "scanner" and st.points_one_layer < len(points)
    used = np.unique(res.faces)
    assert len(used) > 0.95 * len(points)
    assert len(res.faces) > 1.85 * len(points)
    assert components_fraction(res.faces) > 0.99
    # outward everywhere: one layer, not two
    f = res.faces
    fn = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])
    assert (np.einsum("ij,ij->i", fn, points[f].mean(axis=1)) > 0).mean() > 0.995


def test_mesh_scans_file_to_file(tmp_path):
    scans, _ = sphere_scans(n_per_scan=500)
    conf = write_scan_set(tmp_path, scans)
    out = tmp_path / "mesh.ply"
    st = mesh_scans(conf, out)
    ply = plyfile.PlyData.read(str(out))
    v = ply["vertex"].data
    assert v.dtype.names == ("x", "y", "z", "intensity", "confidence", "nx", "ny", "nz")
    assert len(v) == sum(len(p) for p, _, _ in scans) == st.vertices_written == st.points
    assert st.points_used == len(np.unique(np.vstack(ply["face"].data["vertex_indices"]))) > 0.95 * len(v)
    xyz = np.column_stack([v["x"], v["y"], v["z"]])
    np.testing.assert_allclose(xyz, np.vstack([p for p, _, _ in scans]), atol=1e-9)
    faces = np.vstack(ply["face"].data["vertex_indices"])
    assert_clean(faces, len(v))
    assert st.triangles == len(faces) and st.scans == len(scans) and st.faces_per_point > 1.8
    assert st.scan_files == [str(tmp_path / f"scan{i}.ply") for i in range(len(scans))]
    assert st.scan_reconstruction["normals_source"] == "scanner"
    assert (st.normals_source, st.orientation) == ("scanner", "scanner")
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    # same inputs, same bytes
    again = tmp_path / "again.ply"
    mesh_scans(conf, again)
    assert out.read_bytes() == again.read_bytes()


def test_mesh_scans_plain_aligned_files(tmp_path):
    scans, _ = sphere_scans(n_per_scan=400)
    paths = [write_ply_file(tmp_path / f"w{i}.ply", vertex_array(p)) for i, (p, _, _) in enumerate(scans)]
    st = mesh_scans(paths, tmp_path / "out.ply", Settings(max_hole=0))
    assert st.scan_reconstruction["normals_source"] == "estimated"
    assert st.orientation == "outward"  # the merged scans make a closed sphere
    faces = np.vstack(plyfile.PlyData.read(str(tmp_path / "out.ply"))["face"].data["vertex_indices"])
    assert_clean(faces, st.vertices_written)
    assert st.faces_per_point > 1.7


def test_an_explicit_orientation_rule_replaces_the_scanners(tmp_path):
    scans, _ = sphere_scans(n_per_scan=400)
    conf = write_scan_set(tmp_path, scans)
    st = mesh_scans(conf, tmp_path / "out.ply", Settings(orient="outward", max_hole=0))
    assert (st.normals_source, st.orientation) == ("estimated", "outward")


def test_mesh_scans_refuses_to_overwrite_a_scan(tmp_path):
    scans, _ = sphere_scans(n_per_scan=100)
    conf = write_scan_set(tmp_path, scans[:2])
    target = tmp_path / "scan1.ply"
    before = target.read_bytes()
    with pytest.raises(OutputError) as e:
        mesh_scans(conf, target)
    assert str(e.value) == f"{target}: output path is the input file"
    assert target.read_bytes() == before
    with pytest.raises(OutputError, match="output path is the input file"):
        mesh_scans([tmp_path / "scan0.ply"], tmp_path / "scan0.ply")


# --------------------------------------------------------------------------- the Stanford bunny scans


def test_bunny_scan_aligns_with_zippered_mesh(shared_data):
    conf = shared_data / "bunny_scans" / "bun.conf"
    truth = shared_data / "bunny" / "bun_zipper.ply"
    if not (conf.is_file() and truth.is_file()):
        pytest.skip("bunny scans not available")
    poses = read_conf(conf)
    assert [Path(p.path).name for p in poses][:2] == ["bun000.ply", "bun045.ply"]
    s = read_scans(conf)
    assert len(s) == 362_272 and len(s.scans) == 10
    zipper = plyfile.PlyData.read(str(truth))["vertex"].data
    zv = np.column_stack([zipper["x"], zipper["y"], zipper["z"]]).astype(float)
    tree = cKDTree(zv)
    zipper_spacing = np.median(tree.query(zv, k=2)[0][:, 1])
    for i in (0, 1, 6):  # bun000 (identity pose), bun045, top3
        d = tree.query(s.points[s.scan_index == i])[0]
        assert np.median(d) < 0.6 * zipper_spacing, (i, np.median(d), zipper_spacing)
    # and the other convention does not align a rotated scan
    p045 = s.points[s.scan_index == 1]
    pose = poses[1]
    local = (p045 - pose.translation) @ pose.rotation.T
    wrong = local @ pose.rotation.T + pose.translation
    assert np.median(tree.query(wrong)[0]) > 10 * zipper_spacing


# --------------------------------------------------------------------------- command line


def test_command_meshes_a_conf_like_the_library(tmp_path):
    from click.testing import CliRunner

    from hybrid_mesher.cli import main

    scans, _ = sphere_scans(n_per_scan=400)
    conf = write_scan_set(tmp_path, scans)
    mesh_scans(conf, tmp_path / "library.ply")
    run = CliRunner().invoke(main, [str(conf), "-o", str(tmp_path / "cli.ply"), "--stats-json", str(tmp_path / "s.json")])
    assert run.exit_code == 0, run.output
    assert (tmp_path / "cli.ply").read_bytes() == (tmp_path / "library.ply").read_bytes()
    record = json.loads((tmp_path / "s.json").read_text())
    assert record["input"] == str(conf) and record["streamed"] is False
    assert record["points"] == sum(len(p) for p, _, _ in scans)


def test_command_meshes_several_aligned_clouds(tmp_path):
    from click.testing import CliRunner

    from hybrid_mesher.cli import main

    scans, _ = sphere_scans(n_per_scan=400)
    paths = [str(write_ply_file(tmp_path / f"w{i}.ply", vertex_array(p))) for i, (p, _, _) in enumerate(scans)]
    run = CliRunner().invoke(main, [*paths, "-o", str(tmp_path / "out.ply"), "-q"])
    assert run.exit_code == 0, run.output
    ply = plyfile.PlyData.read(str(tmp_path / "out.ply"))
    assert len(ply["vertex"].data) == sum(len(p) for p, _, _ in scans)
    assert_clean(np.vstack(ply["face"].data["vertex_indices"]), len(ply["vertex"].data))


def test_command_refuses_slices_for_a_scan_set(tmp_path):
    from click.testing import CliRunner

    from hybrid_mesher.cli import main

    scans, _ = sphere_scans(n_per_scan=200)
    conf = write_scan_set(tmp_path, scans)
    run = CliRunner().invoke(main, [str(conf), "-o", str(tmp_path / "out.ply"), "--slices", "2"])
    assert run.exit_code == 2
    assert "--slices needs a single input cloud; scan sets are meshed in core" in run.output
    assert not (tmp_path / "out.ply").exists()


def test_command_names_the_conf_line_of_a_bad_scan(tmp_path):
    from click.testing import CliRunner

    from hybrid_mesher.cli import main

    conf = tmp_path / "set.conf"
    conf.write_text("camera 0 0 0 0 0 0 1\nbmesh missing.ply 0 0 0 0 0 0 1\n")
    run = CliRunner().invoke(main, [str(conf), "-o", str(tmp_path / "out.ply")])
    assert run.exit_code == 1
    lines = run.output.strip().splitlines()
    assert lines[-1].startswith(f"Error: {conf}: line 2: ")
    assert "Traceback" not in run.output
    assert os.listdir(tmp_path) == ["set.conf"]
