"""read_cloud: every PLY encoding, extra properties, normals, and a table of malformed files."""

from __future__ import annotations

import numpy as np
import plyfile
import pytest
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher.errors import HybridMesherError, InputError
from hybrid_mesher.io.ply_reader import PointCloud, read_cloud


@pytest.mark.parametrize(
    "text, byte_order, fmt",
    [(True, "=", "ascii"), (False, "<", "binary_little_endian"), (False, ">", "binary_big_endian")],
)
@pytest.mark.parametrize("coord_dtype", ["f4", "f8"])
def test_reads_every_encoding(tmp_path, text, byte_order, fmt, coord_dtype):
    points, _ = sphere_cloud(50)
    path = write_ply_file(tmp_path / "c.ply", vertex_array(points, coord_dtype=coord_dtype), text=text, byte_order=byte_order)

    cloud = read_cloud(path)

    assert isinstance(cloud, PointCloud)
    assert cloud.format == fmt
    assert cloud.path == str(path)
    assert cloud.points.dtype == np.dtype(coord_dtype) and cloud.points.shape == (50, 3)
    assert np.shares_memory(cloud.points, cloud.vertex) and not cloud.points.flags.writeable
    expected = points.astype(coord_dtype).astype(np.float64)
    np.testing.assert_array_equal(cloud.points, expected)
    assert cloud.normals is None
    assert cloud.vertex.dtype.names == ("x", "y", "z")
    assert cloud.vertex.dtype["x"] == np.dtype(coord_dtype)
    assert cloud.vertex.dtype["x"].isnative
    assert len(cloud) == 50


@pytest.mark.parametrize("text, byte_order", [(True, "="), (False, "<"), (False, ">")])
def test_extra_properties_and_normals_are_kept(tmp_path, text, byte_order):
    points, normals = sphere_cloud(20)
    extra = {
        "red": np.arange(20, dtype="u1"),
        "label": -np.arange(20, dtype="i4"),
        "quality": np.linspace(0, 1, 20).astype("f8"),
        "flags": np.arange(20, dtype="u2") * 1000,
    }
    vertex = vertex_array(points, normals, extra=extra)
    path = write_ply_file(tmp_path / "c.ply", vertex, text=text, byte_order=byte_order)

    cloud = read_cloud(path)

    assert cloud.vertex.dtype.names == ("x", "y", "z", "nx", "ny", "nz", "red", "label", "quality", "flags")
    for name, values in extra.items():
        assert cloud.vertex.dtype[name] == values.dtype
        np.testing.assert_array_equal(cloud.vertex[name], values)
    np.testing.assert_array_equal(cloud.normals, normals.astype("f4").astype(np.float64))


def _fields(spec: str) -> list[tuple[str, str]]:
    return [tuple(f.split(":")) for f in spec.split()]


@pytest.mark.parametrize(
    "spec, points_dtype, normals_dtype, view",
    [
        ("x:f4 y:f4 z:f4 nx:f4 ny:f4 nz:f4", "f4", "f4", True),
        ("x:f8 y:f8 z:f8 nx:f4 ny:f4 nz:f4", "f8", "f4", True),
        ("red:u1 x:f4 y:f4 z:f4 nx:f8 ny:f8 nz:f8", "f4", "f8", True),
        ("x:f4 nx:f4 y:f4 ny:f4 z:f4 nz:f4", "f4", "f4", True),  # evenly spaced: still a view
        # unevenly spaced, mixed float types, integers: copies
        ("x:f4 y:f4 nx:f4 ny:f4 z:f4 nz:f4", "f4", "f4", False),
        ("x:f4 y:f8 z:f4 nx:i2 ny:i2 nz:i2", "f8", "f8", False),
    ],
)
def test_points_and_normals_are_read_only_and_typed_as_stored(tmp_path, spec, points_dtype, normals_dtype, view):
    n = 7
    vertex = np.zeros(n, dtype=_fields(spec))
    for k, name in enumerate(vertex.dtype.names):
        vertex[name] = np.arange(n) * (k + 1) - 3
    cloud = read_cloud(write_ply_file(tmp_path / "c.ply", vertex))

    checks = [(cloud.points, ("x", "y", "z"), points_dtype), (cloud.normals, ("nx", "ny", "nz"), normals_dtype)]
    for got, names, dtype in checks:
        assert got.shape == (n, 3) and got.dtype == np.dtype(dtype)
        assert not got.flags.writeable
        assert np.shares_memory(got, cloud.vertex) == view
        np.testing.assert_array_equal(got, np.column_stack([vertex[c] for c in names]))
        with pytest.raises(ValueError, match="read-only"):
            got[0, 0] = 1.0  # it would change the vertex element, and so the output


def test_partial_normals_are_ignored(tmp_path, caplog):
    points, normals = sphere_cloud(10)
    vertex = vertex_array(points, extra={"nx": normals[:, 0].astype("f4"), "ny": normals[:, 1].astype("f4")})
    cloud = read_cloud(write_ply_file(tmp_path / "c.ply", vertex))
    assert cloud.normals is None
    assert "normals ignored" in caplog.text


def test_integer_coordinates(tmp_path):
    vertex = np.zeros(3, dtype=[("x", "i2"), ("y", "i4"), ("z", "u1")])
    vertex["x"] = [-3, 0, 7]
    vertex["z"] = [1, 2, 255]
    cloud = read_cloud(write_ply_file(tmp_path / "c.ply", vertex, text=True))
    np.testing.assert_array_equal(cloud.points, [[-3, 0, 1], [0, 0, 2], [7, 0, 255]])


@pytest.mark.parametrize("text", [True, False])
def test_faces_are_ignored(tmp_path, text):
    points, _ = sphere_cloud(10)
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    path = write_ply_file(tmp_path / "c.ply", vertex_array(points), text=text, faces=faces)
    cloud = read_cloud(path)
    assert cloud.points.shape == (10, 3)


@pytest.mark.parametrize("text", [True, False])
def test_element_before_vertex_is_skipped(tmp_path, text):
    points, _ = sphere_cloud(6)
    other = np.empty(2, dtype=[("a", "f4"), ("ids", "O")])
    other["a"] = [1, 2]
    other["ids"] = [np.array([1, 2], "i4"), np.array([3], "i4")]
    elements = [
        plyfile.PlyElement.describe(other, "material"),
        plyfile.PlyElement.describe(vertex_array(points), "vertex"),
    ]
    path = tmp_path / "c.ply"
    plyfile.PlyData(elements, text=text).write(str(path))
    np.testing.assert_array_equal(read_cloud(path).points, points.astype("f4"))


def test_non_finite_coordinates_are_kept(tmp_path):
    points, _ = sphere_cloud(5)
    points[1, 0] = np.nan
    points[3, 2] = np.inf
    for text in (True, False):
        cloud = read_cloud(write_ply_file(tmp_path / "c.ply", vertex_array(points), text=text))
        assert np.isnan(cloud.points[1, 0]) and np.isinf(cloud.points[3, 2])


def test_crlf_header_and_rows(tmp_path):
    path = tmp_path / "c.ply"
    path.write_bytes(
        b"ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\n"
        b"property float z\r\nend_header\r\n1 2 3\r\n4 5 6\r\n"
    )
    np.testing.assert_array_equal(read_cloud(path).points, [[1, 2, 3], [4, 5, 6]])


def test_zero_vertices(tmp_path):
    vertex = vertex_array(np.zeros((0, 3)))
    for text in (True, False):
        assert read_cloud(write_ply_file(tmp_path / "c.ply", vertex, text=text)).points.shape == (0, 3)


def test_vertex_list_property_is_dropped(tmp_path, caplog):
    vertex = np.empty(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("tags", "O")])
    vertex["x"], vertex["y"], vertex["z"] = [0, 1], [0, 1], [0, 1]
    vertex["tags"] = [np.array([1], "i4"), np.array([2, 3], "i4")]
    path = tmp_path / "c.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(path))
    cloud = read_cloud(path)
    assert cloud.vertex.dtype.names == ("x", "y", "z")
    assert "'tags' is not carried over" in caplog.text


# -- malformed input: exact one-line messages -----------------------------------

HEAD = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
BIN_HEAD = HEAD.replace(b"ascii", b"binary_little_endian")
ROWS = b"0 0 0\n1 0 0\n0 1 0\n"
# (a list property after the coordinates, in ASCII and in binary)
LIST_HEAD = HEAD.replace(b"property float z\n", b"property float z\nproperty list uchar int tags\n")
LIST_BIN_HEAD = LIST_HEAD.replace(b"ascii", b"binary_little_endian")


def _list_rows(tags: list[list[int]]) -> bytes:
    """Binary rows x, 0, 0 and their tags."""
    return b"".join(np.array([x, 0, 0], "<f4").tobytes() + bytes([len(t)]) + np.array(t, "<i4").tobytes()
                    for x, t in enumerate(tags))


MALFORMED = [
    ("empty", b"", "file is empty"),
    ("not ply", b"solid cube\nfacet normal 0 0 1\n", "not a PLY file"),
    ("ply prefix only", b"plywood\n", "not a PLY file"),
    ("no vertex element", b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
     "no vertex element"),
    ("no z", HEAD.replace(b"property float z\n", b"") + b"0 0\n1 0\n0 1\n", "vertex element has no 'z' property"),
    ("list coordinate", HEAD.replace(b"property float x", b"property list uchar float x") + b"1 0 0 0\n" * 3,
     "vertex property 'x' is a list, expected a scalar"),
    ("truncated ascii (whole rows)", HEAD + b"0 0 0\n", "truncated data: element 'vertex': row 1: early end-of-file"),
    ("truncated ascii (inside a row)", HEAD + b"0 0 0\n1 0 0\n0 1",
     "truncated data: element 'vertex': row 2: property 'z': early end-of-line"),
    ("truncated binary", BIN_HEAD + np.zeros(8, "<f4").tobytes(),
     "truncated data: element 'vertex': row 2: early end-of-file"),
    ("bad number", HEAD + b"0 0 0\n1 zero 0\n0 1 0\n",
     "malformed data: element 'vertex': row 1: property 'y': malformed input"),
    ("too many values", HEAD + b"0 0 0 0\n1 0 0\n0 1 0\n", "malformed data: element 'vertex': row 0: expected end-of-line"),
    ("bad count", HEAD.replace(b"vertex 3", b"vertex three"), "malformed header: line 3: expected integer count"),
    ("negative count", HEAD.replace(b"vertex 3", b"vertex -3"), "malformed header: element 'vertex' has negative count -3"),
    ("bad format", HEAD.replace(b"ascii", b"binary"), "malformed header: line 2: don't understand format 'binary'"),
    ("no end_header", HEAD.replace(b"end_header\n", b""), "malformed header: line 7: early end-of-file"),
    ("non-ASCII header", HEAD.replace(b"format ascii 1.0\n", b"format ascii 1.0\ncomment caf\xe9\n"),
     "malformed header: non-ASCII characters"),
    ("duplicate property", HEAD.replace(b"property float y", b"property float x"),
     "malformed header: two properties with same name"),
    ("binary bytes in ascii", HEAD + b"0 0 0\n\xff\xfe 0 0\n0 1 0\n", "malformed data: non-ASCII bytes in ASCII data"),
    # truncated or malformed: told from where the file ends, not from the error
    ("truncated ascii (whole rows, last with newline)", HEAD + b"0 0 0\n1 0 0\n",
     "truncated data: element 'vertex': row 2: early end-of-file"),
    ("malformed last line without newline", HEAD + b"0 0 0\n1 0 0\n0 1 zero",
     "malformed data: element 'vertex': row 2: property 'z': malformed input"),
    ("short and malformed last line without newline", HEAD + b"0 0 0\n1 0 0\n0 zero",
     "malformed data: element 'vertex': row 2: property 'y': malformed input"),
    ("too many values in the last line without newline", HEAD + b"0 0 0\n1 0 0\n0 1 0 0",
     "malformed data: element 'vertex': row 2: expected end-of-line"),
    ("short last line with newline", HEAD + b"0 0 0\n1 0 0\n0 1\n",
     "malformed data: element 'vertex': row 2: property 'z': early end-of-line"),
    ("short line, not the last", HEAD + b"0 0 0\n1 0\n0 1 0\n",
     "malformed data: element 'vertex': row 1: property 'z': early end-of-line"),
    ("bad number, then the file ends", HEAD + b"0 0 0\n1 zero 0\n",
     "malformed data: element 'vertex': row 1: property 'y': malformed input"),
    ("truncated ascii list (inside its values)", LIST_HEAD + b"0 0 0 2 1 2\n1 0 0 1 3\n2 0 0 3 4 5",
     "truncated data: element 'vertex': row 2: property 'tags': early end-of-line"),
    ("truncated ascii list (before its count)", LIST_HEAD + b"0 0 0 2 1 2\n1 0 0 1 3\n2 0 0",
     "truncated data: element 'vertex': row 2: property 'tags': early end-of-line"),
    ("malformed ascii list value in a cut last line", LIST_HEAD + b"0 0 0 2 1 2\n1 0 0 1 3\n2 0 0 3 4 x",
     "malformed data: element 'vertex': row 2: property 'tags': malformed input"),
    ("malformed ascii list count in the last line", LIST_HEAD + b"0 0 0 2 1 2\n1 0 0 1 3\n2 0 0 q 4 5",
     "malformed data: element 'vertex': row 2: property 'tags': malformed input"),
    ("truncated binary list element", LIST_BIN_HEAD + _list_rows([[1, 2], [3], [4, 5, 6]])[:-6],
     "truncated data: element 'vertex': row 2: property 'tags': early end-of-file"),
    ("truncated binary after a list element",
     BIN_HEAD.replace(b"element vertex", b"element face 2\nproperty list uchar int vertex_indices\nelement vertex")
     + (bytes([3]) + np.array([0, 1, 2], "<i4").tobytes()) * 2 + bytes(20),
     "truncated data: element 'vertex': row 1: early end-of-file"),
    ("truncated binary list element, before the vertices",
     BIN_HEAD.replace(b"element vertex", b"element face 2\nproperty list uchar int vertex_indices\nelement vertex")
     + (bytes([3]) + np.array([0, 1, 2], "<i4").tobytes()) + bytes([3]) + bytes(6),
     "truncated data: element 'face': row 1: property 'vertex_indices': early end-of-file"),
]


@pytest.mark.parametrize("content, problem", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_input_messages(tmp_path, content, problem):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InputError) as info:
        read_cloud(path)
    assert str(info.value) == f"{path}: {problem}"
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "x.ply"
    with pytest.raises(InputError, match=r"^.*x\.ply: no such file$") as info:
        read_cloud(path)
    assert str(info.value) == f"{path}: no such file"


def test_directory(tmp_path):
    with pytest.raises(InputError) as info:
        read_cloud(tmp_path)
    assert str(info.value) == f"{tmp_path}: is a directory"


def test_relative_path_is_named_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bunny.ply").write_bytes(b"hello\n")
    with pytest.raises(InputError) as info:
        read_cloud("bunny.ply")
    assert str(info.value) == "bunny.ply: not a PLY file"


def test_errors_share_the_library_root():
    assert issubclass(InputError, HybridMesherError) and issubclass(InputError, ValueError)


def test_shared_bunny_matches_plyfile(shared_data):
    path = shared_data / "bunny" / "bun_zipper_res3.ply"
    if not path.is_file():
        pytest.skip("bun_zipper_res3.ply not in shared data")
    cloud = read_cloud(path)
    ref = plyfile.PlyData.read(str(path))["vertex"].data
    assert cloud.vertex.dtype.names == ref.dtype.names
    for name in ref.dtype.names:
        np.testing.assert_array_equal(cloud.vertex[name], ref[name])


def test_example_cloud(example_cloud):
    cloud = read_cloud(example_cloud)
    assert cloud.points.shape == (1889, 3)
    assert cloud.format == "binary_little_endian"
    assert np.isfinite(cloud.points).all()
