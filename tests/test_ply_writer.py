"""PlyMeshWriter: round trips through independent readers, face-count patching, no half-written output."""

from __future__ import annotations

import errno
import os

import numpy as np
import plyfile
import pytest
from helpers import sphere_cloud, vertex_array

from hybrid_mesher.errors import HybridMesherError, OutputError
from hybrid_mesher.io.ply_reader import read_cloud
from hybrid_mesher.io.ply_writer import FACE_COUNT_WIDTH, PlyMeshWriter, write_mesh

ALL_TYPES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]


def tetrahedron() -> tuple[np.ndarray, np.ndarray]:
    vertex = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("quality", "u1")])
    vertex["x"] = [0, 1, 0, 0]
    vertex["y"] = [0, 0, 1, 0]
    vertex["z"] = [0, 0, 0, 1]
    vertex["quality"] = [10, 20, 30, 40]
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int32)
    return vertex, faces


def leftovers(folder) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".tmp"))


def all_types_vertex(n: int = 30) -> np.ndarray:
    rng = np.random.default_rng(1)
    vertex = np.empty(n, dtype=[("x", "f4"), ("y", "f8"), ("z", "f4")] + [(f"p_{t}", t) for t in ALL_TYPES])
    for name in ("x", "y", "z"):
        vertex[name] = rng.normal(size=n)
    for t in ALL_TYPES:
        info = np.finfo(t) if t[0] == "f" else np.iinfo(t)
        if t[0] == "f":
            vertex[f"p_{t}"] = rng.normal(size=n) * 1e6
            vertex[f"p_{t}"][0] = info.max
            vertex[f"p_{t}"][1] = info.tiny
        else:
            vertex[f"p_{t}"] = rng.integers(info.min, info.max, size=n, endpoint=True)
            vertex[f"p_{t}"][0], vertex[f"p_{t}"][1] = info.min, info.max
    return vertex


@pytest.mark.parametrize("ascii", [False, True])
def test_round_trip_plyfile_all_types(tmp_path, ascii):
    vertex = all_types_vertex()
    faces = np.array([[0, 1, 2], [3, 4, 5], [29, 28, 27]])
    path = tmp_path / "m.ply"
    write_mesh(path, vertex, faces, ascii=ascii, comments=["made by a test"])

    ply = plyfile.PlyData.read(str(path))
    assert ply.text == ascii
    assert ply.byte_order == ("=" if ascii else "<")
    assert ply.comments == ["made by a test"]
    got = ply["vertex"].data
    assert got.dtype.names == vertex.dtype.names
    for name in vertex.dtype.names:
        assert got.dtype[name].newbyteorder("=") == vertex.dtype[name]
        np.testing.assert_array_equal(got[name], vertex[name])
    assert [p.name for p in ply["face"].properties] == ["vertex_indices"]
    np.testing.assert_array_equal(np.vstack(ply["face"].data["vertex_indices"]), faces)


@pytest.mark.parametrize("ascii", [False, True])
def test_round_trip_own_reader(tmp_path, ascii):
    vertex = all_types_vertex()
    write_mesh(tmp_path / "m.ply", vertex, np.zeros((0, 3), int), ascii=ascii)
    cloud = read_cloud(tmp_path / "m.ply")
    assert cloud.vertex.dtype == vertex.dtype
    np.testing.assert_array_equal(cloud.vertex, vertex)


@pytest.mark.parametrize("ascii", [False, True])
def test_trimesh_reads_output(tmp_path, ascii):
    trimesh = pytest.importorskip("trimesh")
    vertex, faces = tetrahedron()
    write_mesh(tmp_path / "m.ply", vertex, faces, ascii=ascii)
    mesh = trimesh.load(str(tmp_path / "m.ply"), process=False)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_array_equal(mesh.vertices, np.column_stack([vertex["x"], vertex["y"], vertex["z"]]))


@pytest.mark.parametrize("ascii", [False, True])
def test_open3d_reads_output(tmp_path, ascii):
    o3d = pytest.importorskip("open3d")
    vertex, faces = tetrahedron()
    write_mesh(tmp_path / "m.ply", vertex, faces, ascii=ascii)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    np.testing.assert_array_equal(np.asarray(mesh.triangles), faces)
    assert len(mesh.vertices) == 4


def test_face_count_patched_after_chunks(tmp_path):
    points, _ = sphere_cloud(100)
    vertex = vertex_array(points)
    rng = np.random.default_rng(0)
    chunks = [rng.integers(0, 100, size=(k, 3)) for k in (0, 7, 1, 250)]
    path = tmp_path / "m.ply"
    with PlyMeshWriter(path, vertex.dtype, len(vertex)) as w:
        w.write_vertices(vertex[:40])
        w.write_vertices(vertex[40:])
        for c in chunks:
            w.write_faces(c)
        assert w.faces_written == 258
        assert w.vertices_written == 100
        assert not path.exists()  # only the temporary file so far
    assert w.closed
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert f"element face {258:>{FACE_COUNT_WIDTH}d}\n" in header
    ply = plyfile.PlyData.read(str(path))
    assert ply["face"].count == 258
    np.testing.assert_array_equal(np.vstack(ply["face"].data["vertex_indices"]), np.vstack(chunks))


def test_header_size_does_not_depend_on_face_count(tmp_path):
    vertex, faces = tetrahedron()
    write_mesh(tmp_path / "a.ply", vertex, faces[:0])
    write_mesh(tmp_path / "b.ply", vertex, faces)
    head_a = (tmp_path / "a.ply").read_bytes().split(b"end_header\n")[0]
    head_b = (tmp_path / "b.ply").read_bytes().split(b"end_header\n")[0]
    assert len(head_a) == len(head_b)
    assert plyfile.PlyData.read(str(tmp_path / "a.ply"))["face"].count == 0


@pytest.mark.parametrize("ascii", [False, True])
def test_same_input_same_bytes(tmp_path, ascii):
    vertex = all_types_vertex()
    faces = np.array([[0, 1, 2], [2, 1, 3]])
    write_mesh(tmp_path / "a.ply", vertex, faces, ascii=ascii)
    with PlyMeshWriter(tmp_path / "b.ply", vertex.dtype, len(vertex), ascii=ascii) as w:
        w.write_vertices(vertex[:3])
        w.write_vertices(vertex[3:])
        w.write_faces(faces[:1])
        w.write_faces(faces[1:])
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


@pytest.mark.parametrize("ascii", [False, True])
def test_block_size_does_not_change_the_bytes(tmp_path, monkeypatch, ascii):
    # large arrays are converted block by block; the file is the same as in one go
    from hybrid_mesher.io import ply_writer

    vertex = all_types_vertex(30)
    wider = np.zeros(30, dtype=vertex.dtype.descr + [("extra", "f8")])  # not the file layout: copied
    for name in vertex.dtype.names:
        wider[name] = vertex[name]
    faces = np.random.default_rng(2).integers(0, 30, (25, 3)).astype(np.int32)
    write_mesh(tmp_path / "a.ply", vertex, faces, ascii=ascii)
    monkeypatch.setattr(ply_writer, "_BLOCK_ROWS", 4)
    write_mesh(tmp_path / "b.ply", vertex, faces, ascii=ascii)
    with PlyMeshWriter(tmp_path / "c.ply", vertex.dtype, len(vertex), ascii=ascii) as w:
        w.write_vertices(wider)
        w.write_faces(faces)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes() == (tmp_path / "c.ply").read_bytes()


def test_fields_matched_by_name_and_converted_to_little_endian(tmp_path):
    vertex, faces = tetrahedron()
    swapped = np.empty(4, dtype=[("quality", "u1"), ("z", ">f8"), ("y", ">f4"), ("x", ">f4"), ("unused", "f4")])
    for name in vertex.dtype.names:
        swapped[name] = vertex[name]
    write_mesh(tmp_path / "a.ply", vertex, faces)
    with PlyMeshWriter(tmp_path / "b.ply", vertex.dtype, 4) as w:
        w.write_vertices(swapped)
        w.write_faces(faces)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_exception_in_block_leaves_no_output(tmp_path, exc):
    vertex, faces = tetrahedron()
    path = tmp_path / "m.ply"
    path.write_bytes(b"previous result")
    with pytest.raises(type(exc)):
        with PlyMeshWriter(path, vertex.dtype, 4) as w:
            w.write_vertices(vertex)
            assert len(leftovers(tmp_path)) == 1
            assert leftovers(tmp_path)[0].startswith(".m.ply.")
            raise exc
    assert path.read_bytes() == b"previous result"
    assert leftovers(tmp_path) == []
    assert w.closed


def test_missing_vertices_discard_output(tmp_path):
    vertex, _ = tetrahedron()
    with pytest.raises(ValueError, match="3 vertices written, header says 4"):
        with PlyMeshWriter(tmp_path / "m.ply", vertex.dtype, 4) as w:
            w.write_vertices(vertex[:3])
    assert not (tmp_path / "m.ply").exists()
    assert leftovers(tmp_path) == []


def test_writing_after_close_raises(tmp_path):
    vertex, faces = tetrahedron()
    w = PlyMeshWriter(tmp_path / "m.ply", vertex.dtype, 4)
    w.write_vertices(vertex)
    w.close()
    w.close()  # twice is fine
    with pytest.raises(ValueError, match="closed"):
        w.write_faces(faces)
    with pytest.raises(ValueError, match="closed"):
        w.write_vertices(vertex)


def test_misuse_raises(tmp_path):
    vertex, faces = tetrahedron()
    with PlyMeshWriter(tmp_path / "m.ply", vertex.dtype, 4) as w:
        with pytest.raises(ValueError, match="before faces"):
            w.write_faces(faces)
        with pytest.raises(ValueError, match="5 vertices written, header says 4"):
            w.write_vertices(np.concatenate([vertex, vertex[:1]]))
        with pytest.raises(ValueError, match="lack properties quality"):
            w.write_vertices(vertex_array(np.zeros((4, 3))))
        w.write_vertices(vertex)
        with pytest.raises(ValueError, match=r"in \[0, 4\), got \[0, 4\]"):
            w.write_faces(np.array([[0, 1, 4]]))
        with pytest.raises(ValueError, match=r"\(k, 3\) integer"):
            w.write_faces(np.array([[0.0, 1.0, 2.0]]))
        w.write_faces(faces)
        with pytest.raises(ValueError, match="before the first face"):
            w.write_vertices(vertex[:0])


def test_unsupported_dtype(tmp_path):
    with pytest.raises(TypeError, match="int64"):
        PlyMeshWriter(tmp_path / "m.ply", np.dtype([("x", "f4"), ("y", "f4"), ("z", "i8")]), 1)
    assert leftovers(tmp_path) == []


def test_missing_folder(tmp_path):
    path = tmp_path / "no" / "m.ply"
    with pytest.raises(OutputError) as info:
        PlyMeshWriter(path, tetrahedron()[0].dtype, 4)
    assert str(info.value) == f"{path}: output folder does not exist"
    assert isinstance(info.value, HybridMesherError) and isinstance(info.value, OSError)


def test_output_is_a_directory(tmp_path):
    with pytest.raises(OutputError) as info:
        PlyMeshWriter(tmp_path, tetrahedron()[0].dtype, 4)
    assert str(info.value) == f"{tmp_path}: is a directory"


class _FullDisk:
    """Stands in for the open file: every write fails as on a full disk."""

    def __init__(self, real):
        self.real = real

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def close(self):
        self.real.close()


def test_disk_full_becomes_output_error(tmp_path):
    vertex, _ = tetrahedron()
    path = tmp_path / "m.ply"
    w = PlyMeshWriter(path, vertex.dtype, 4)
    w._file = _FullDisk(w._file)
    with pytest.raises(OutputError) as info:
        w.write_vertices(vertex)
    assert str(info.value) == f"{path}: cannot write: no space left on device"
    assert w.closed and not path.exists() and leftovers(tmp_path) == []


def test_output_permissions_follow_umask(tmp_path):
    vertex, faces = tetrahedron()
    old = os.umask(0o022)
    try:
        write_mesh(tmp_path / "m.ply", vertex, faces)
    finally:
        os.umask(old)
    assert (tmp_path / "m.ply").stat().st_mode & 0o777 == 0o644


def test_dropped_writer_removes_temporary_file(tmp_path):
    vertex, _ = tetrahedron()
    w = PlyMeshWriter(tmp_path / "m.ply", vertex.dtype, 4)
    assert len(leftovers(tmp_path)) == 1
    del w
    assert leftovers(tmp_path) == []
    assert not (tmp_path / "m.ply").exists()
