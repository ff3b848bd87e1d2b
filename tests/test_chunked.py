"""Chunked vertex reading equals plyfile's full read; malformed files give one-line InputErrors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import plyfile
import pytest

from hybrid_mesher.errors import InputError
from hybrid_mesher.io.chunked import PlyVertexSource, xyz

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

FORMATS = {"ascii": (True, "="), "binary_little_endian": (False, "<"), "binary_big_endian": (False, ">")}


def make_vertices(n: int, *, with_normals: bool = True, seed: int = 0) -> np.ndarray:
    """Vertex rows with mixed property types, including ones the mesher ignores."""
    rng = np.random.default_rng(seed)
    fields = [("red", "u1"), ("x", "f4"), ("y", "f4"), ("z", "f4")]
    if with_normals:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    fields += [("quality", "f8"), ("label", "i2")]
    v = np.zeros(n, dtype=fields)
    for name in ("x", "y", "z", "nx", "ny", "nz", "quality"):
        if name in v.dtype.names:
            v[name] = rng.normal(size=n) * 10
    v["red"] = rng.integers(0, 256, n)
    v["label"] = rng.integers(-1000, 1000, n)
    return v


def write_ply(path: Path, vertex: np.ndarray, fmt: str, *, faces: int = 0, before: np.ndarray | None = None,
              before_list: bool = False) -> Path:
    text, byte_order = FORMATS[fmt]
    elements = []
    if before is not None:
        elements.append(plyfile.PlyElement.describe(before, "camera"))
    if before_list:
        tri = np.zeros(2, dtype=[("vertex_indices", "i4", (3,))])
        elements.append(plyfile.PlyElement.describe(tri, "face"))
    elements.append(plyfile.PlyElement.describe(vertex, "vertex"))
    if faces:
        rng = np.random.default_rng(1)
        tri = np.zeros(faces, dtype=[("vertex_indices", "i4", (3,))])
        tri["vertex_indices"] = rng.integers(0, len(vertex), (faces, 3))
        elements.append(plyfile.PlyElement.describe(tri, "face"))
    plyfile.PlyData(elements, text=text, byte_order=byte_order if not text else "=").write(str(path))
    return path


def read_chunked(src: PlyVertexSource, chunk_points: int) -> np.ndarray:
    starts, parts = [], []
    for start, chunk in src.iter_chunks(chunk_points):
        assert 1 <= len(chunk) <= chunk_points
        assert chunk.dtype == src.vertex_dtype
        starts.append(start)
        parts.append(chunk)
    assert starts == list(range(0, src.n_vertices, chunk_points))
    return np.concatenate(parts) if parts else np.empty(0, src.vertex_dtype)


def assert_rows_equal(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype.names == b.dtype.names
    assert len(a) == len(b)
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize("fmt", list(FORMATS))
@pytest.mark.parametrize("chunk_points", [1, 7, 64, 1000])
def test_chunks_equal_plyfile_read(tmp_path, fmt, chunk_points):
    v = make_vertices(123)
    path = write_ply(tmp_path / "c.ply", v, fmt, faces=5)
    src = PlyVertexSource(path)
    assert src.n_vertices == 123
    assert src.format == fmt
    assert src.has_normals
    expected = plyfile.PlyData.read(str(path))["vertex"].data
    got = read_chunked(src, chunk_points)
    assert_rows_equal(got, expected)
    assert_rows_equal(got, v)  # and both equal what was written


@pytest.mark.parametrize("fmt, order", [("binary_little_endian", "<"), ("binary_big_endian", ">")])
def test_vertex_dtype_is_on_disk_layout(tmp_path, fmt, order):
    v = make_vertices(3, with_normals=False)
    src = PlyVertexSource(write_ply(tmp_path / "c.ply", v, fmt))
    assert not src.has_normals
    assert src.vertex_dtype.names == ("red", "x", "y", "z", "quality", "label")
    assert src.vertex_dtype.itemsize == 1 + 3 * 4 + 8 + 2  # packed, as in the file
    assert src.vertex_dtype["x"] == np.dtype(order + "f4")


def test_xyz_helper(tmp_path):
    v = make_vertices(10)
    src = PlyVertexSource(write_ply(tmp_path / "c.ply", v, "binary_big_endian"))
    (_, chunk), = src.iter_chunks(100)
    p = xyz(chunk)
    assert p.shape == (10, 3) and p.dtype == np.float64 and p.flags.c_contiguous
    np.testing.assert_array_equal(p, np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64))


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_vertex_after_fixed_size_element(tmp_path, fmt):
    cams = np.zeros(3, dtype=[("a", "f8"), ("b", "u1")])
    cams["a"] = [1.5, 2.5, 3.5]
    v = make_vertices(20)
    src = PlyVertexSource(write_ply(tmp_path / "c.ply", v, fmt, before=cams))
    assert_rows_equal(read_chunked(src, 6), v)


def test_vertex_after_list_element(tmp_path):
    v = make_vertices(20)
    # ASCII: one line per row, so the preceding rows can be skipped
    src = PlyVertexSource(write_ply(tmp_path / "a.ply", v, "ascii", before_list=True))
    assert_rows_equal(read_chunked(src, 6), v)
    # binary: the list element's rows are all of one size (triangles), found by reading it once
    path = write_ply(tmp_path / "b.ply", v, "binary_little_endian", before_list=True)
    assert_rows_equal(read_chunked(PlyVertexSource(path), 6), v)
    # lists of varying length: the offset is unknown without reading the element row by row
    faces = np.empty(2, dtype=[("vertex_indices", object)])
    faces["vertex_indices"][0] = np.arange(3, dtype=np.int32)
    faces["vertex_indices"][1] = np.arange(4, dtype=np.int32)
    path = tmp_path / "c.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(faces, "face", val_types={"vertex_indices": "i4"}),
                     plyfile.PlyElement.describe(v, "vertex")]).write(str(path))
    with pytest.raises(InputError) as e:
        PlyVertexSource(path)
    assert str(e.value) == (
        f"{path}: element 'vertex' follows element 'face' with list property 'vertex_indices' of varying length; "
        "its position in a binary file is unknown without reading that element"
    )


def test_empty_vertex_element(tmp_path):
    src = PlyVertexSource(write_ply(tmp_path / "c.ply", make_vertices(0), "binary_little_endian"))
    assert src.n_vertices == 0
    assert list(src.iter_chunks(10)) == []


def test_several_passes(tmp_path):
    v = make_vertices(50)
    src = PlyVertexSource(write_ply(tmp_path / "c.ply", v, "ascii"))
    assert_rows_equal(read_chunked(src, 16), read_chunked(src, 9))


def test_crlf_ascii(tmp_path):
    v = make_vertices(9)
    path = write_ply(tmp_path / "c.ply", v, "ascii")
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    assert_rows_equal(read_chunked(PlyVertexSource(path), 4), v)


# ---------------------------------------------------------------- malformed input

HEADER = "ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"


def _ascii(tmp_path: Path, body: str, n: int = 3, header: str | None = None) -> Path:
    path = tmp_path / "bad.ply"
    path.write_text((header or HEADER.format(fmt="ascii", n=n)) + body)
    return path


@pytest.mark.parametrize(
    "header, body, message",
    [
        ("", "", "file is empty"),
        ("plx\n", "", "not a PLY file"),
        ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_heade\n", "",
         "malformed header: line 5: expected one of {element, comment, property, end_header}"),
        ("ply\nformat ascii 1.0\nelement vertex two\nend_header\n", "", "malformed header: line 3: expected integer count"),
        ("ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n", "3 0 1 2\n",
         "no vertex element"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n", "1 2\n",
         "vertex element has no 'z' property"),
        ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
         "property float z\nproperty list uchar int ids\nend_header\n", "\0" * 13,
         "truncated data: element 'vertex': row 1: early end-of-file (13 bytes missing)"),
        ("ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n", "\0" * 30,
         "truncated data: element 'vertex': row 2: early end-of-file (18 bytes missing)"),
    ],
)
def test_malformed_headers(tmp_path, header, body, message):
    path = tmp_path / "bad.ply"
    path.write_bytes((header + body).encode("latin-1"))
    with pytest.raises(InputError) as e:
        PlyVertexSource(path)
    assert str(e.value) == f"{path}: {message}"


@pytest.mark.parametrize(
    "body, chunk_points, message",
    [
        ("1 2 3\n4 5 6\n", 10, "truncated data: element 'vertex': row 2: early end-of-file"),
        ("1 2 3\n4 5 6\n", 1, "truncated data: element 'vertex': row 2: early end-of-file"),
        ("1 2 3\n4 5\n7 8 9\n", 10, "malformed data: element 'vertex': row 1: property 'z': early end-of-line"),
        ("1 2 3\n4 5 6 7\n7 8 9\n", 2, "malformed data: element 'vertex': row 1: expected end-of-line"),
        ("1 2 3\n4 5 6\n7 abc 9\n", 2, "malformed data: element 'vertex': row 2: property 'y': malformed input 'abc'"),
        # a blank line holds no row: two rows where three were promised
        ("1 2 3\n\n7 8 9\n", 10, "truncated data: element 'vertex': row 2: early end-of-file"),
    ],
)
def test_malformed_ascii_rows(tmp_path, body, chunk_points, message):
    path = _ascii(tmp_path, body)
    src = PlyVertexSource(path)  # ASCII rows are only checked while reading
    with pytest.raises(InputError) as e:
        list(src.iter_chunks(chunk_points))
    assert str(e.value) == f"{path}: {message}"


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_truncated_binary(tmp_path, fmt):
    v = make_vertices(100)
    path = write_ply(tmp_path / "c.ply", v, fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 10])
    with pytest.raises(InputError) as e:
        PlyVertexSource(path)
    assert str(e.value) == f"{path}: truncated data: element 'vertex': row 99: early end-of-file (10 bytes missing)"


def test_truncated_ascii(tmp_path):
    v = make_vertices(100)
    path = write_ply(tmp_path / "c.ply", v, "ascii")
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-30]))
    src = PlyVertexSource(path)
    with pytest.raises(InputError) as e:
        list(src.iter_chunks(32))
    assert str(e.value) == f"{path}: truncated data: element 'vertex': row 70: early end-of-file"


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputError) as e:
        PlyVertexSource(tmp_path / "nope.ply")
    assert str(e.value) == f"{tmp_path / 'nope.ply'}: no such file"
    with pytest.raises(InputError) as e:
        PlyVertexSource(tmp_path)
    assert str(e.value) == f"{tmp_path}: is a directory"


def test_file_removed_between_passes(tmp_path):
    path = write_ply(tmp_path / "c.ply", make_vertices(5), "binary_little_endian")
    src = PlyVertexSource(path)
    path.unlink()
    with pytest.raises(InputError) as e:
        list(src.iter_chunks(2))
    assert str(e.value).startswith(f"{path}: cannot read: ")


# ---------------------------------------------------------------- real scans

@pytest.mark.parametrize(
    "name, list_len",
    [
        ("bunny/bun_zipper_res4.ply", None),  # ASCII, vertex then face
        ("dragon/dragon_50k_vcglib.ply", 3),  # binary, normals, vertex then face
        ("lucy/lucy_50k_vtk.ply", 3),  # binary, vertex then face
    ],
)
def test_shared_scans(name, list_len):
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    known = {"face": {"vertex_indices": list_len}} if list_len else {}
    expected = plyfile.PlyData.read(str(path), known_list_len=known)["vertex"].data
    src = PlyVertexSource(path)
    assert src.n_vertices == len(expected)
    assert_rows_equal(read_chunked(src, 4999), expected)


def _varying_lists(n: int, seed: int = 1) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Scalar vertex rows and two list properties whose lengths change from row to row
    (the first row's lists the longest)."""
    rng = np.random.default_rng(seed)
    scalars = make_vertices(n, with_normals=False, seed=seed)
    labels = [np.arange(7 if k == 0 else rng.integers(0, 5), dtype=np.int32) + k for k in range(n)]
    tags = [rng.integers(0, 256, 9 if k == 0 else rng.integers(0, 3)).astype(np.uint8) for k in range(n)]
    return scalars, labels, tags


def _write_varying(path: Path, fmt: str, scalars: np.ndarray, labels: list, tags: list, *,
                   len_type: str = "u1") -> Path:
    """Vertex rows: red, labels (list), x, y, z, quality, tags (list), label: lists between
    the scalars and after them. Written here (plyfile writes the scalars of a big-endian
    row with lists in little-endian order)."""
    text, order = FORMATS[fmt]
    names = scalars.dtype.names
    ply_type = {"u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short", "i4": "int", "f4": "float", "f8": "double"}
    props = [f"property {ply_type[scalars.dtype[n].str[1:]]} {n}" for n in names]
    props.insert(1, f"property list {ply_type[len_type]} int labels")
    props.insert(6, "property list ushort uchar tags")
    header = "\n".join(["ply", f"format {fmt} 1.0", f"element vertex {len(scalars)}", *props, "end_header"]) + "\n"
    body = []
    for k, row in enumerate(scalars):
        values = [row[n] for n in names]
        parts = [(values[0], scalars.dtype[names[0]])]
        parts += [(len(labels[k]), np.dtype(len_type))] + [(x, np.dtype("i4")) for x in labels[k]]
        parts += [(values[j], scalars.dtype[names[j]]) for j in range(1, len(names) - 1)]
        parts += [(len(tags[k]), np.dtype("u2"))] + [(x, np.dtype("u1")) for x in tags[k]]
        parts += [(values[-1], scalars.dtype[names[-1]])]
        if text:
            body.append(" ".join(repr(float(v)) if t.kind == "f" else str(int(v)) for v, t in parts) + "\n")
        else:
            body.append(b"".join(np.array(v, dtype=t.newbyteorder(order)).tobytes() for v, t in parts))
    path.write_bytes(header.encode() + ("".join(body).encode() if text else b"".join(body)))
    return path


@pytest.mark.filterwarnings("ignore:loadtxt")  # plyfile reading the expected rows' empty ASCII lists
@pytest.mark.parametrize("fmt", list(FORMATS))
@pytest.mark.parametrize("chunk_points", [1, 7, 1000])
def test_vertex_lists_of_varying_length(tmp_path, fmt, chunk_points, monkeypatch):
    """Lists whose lengths change from row to row (from the second row on, where a
    chunk's rows of the first row's size end): the scalars as plyfile reads them."""
    import hybrid_mesher.io.chunked as chunked

    monkeypatch.setattr(chunked._VaryingRows, "BLOCK_BYTES", 64)  # rows split across reads
    scalars, labels, tags = _varying_lists(300)
    path = _write_varying(tmp_path / "v.ply", fmt, scalars, labels, tags)
    source = PlyVertexSource(path)
    assert source.list_properties == ["labels", "tags"]
    assert source.vertex_dtype.names == scalars.dtype.names
    chunks = list(source.iter_chunks(chunk_points))
    assert [s for s, _ in chunks] == list(range(0, 300, chunk_points))
    got = np.concatenate([c for _, c in chunks])
    expected = plyfile.PlyData.read(str(path))["vertex"].data
    for name in scalars.dtype.names:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
        np.testing.assert_array_equal(got[name], scalars[name], err_msg=name)


def test_vertex_lists_of_varying_length_truncated_and_negative(tmp_path):
    scalars, labels, tags = _varying_lists(50)
    path = _write_varying(tmp_path / "v.ply", "binary_little_endian", scalars, labels, tags)
    data = path.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[:-3])
    with pytest.raises(InputError, match=r"cut.ply: truncated data: element 'vertex': row 49: early end-of-file"):
        list(PlyVertexSource(cut).iter_chunks(20))
    labels[3] = np.zeros(0, np.int32)
    path = _write_varying(tmp_path / "neg.ply", "binary_little_endian", scalars, labels, tags, len_type="i1")
    data = bytearray(path.read_bytes())
    head = data.index(b"end_header\n") + len(b"end_header\n")
    row = scalars.dtype.itemsize + 1 + 2  # scalars and the two list lengths
    # after rows 0-2, row 3's labels length (its "red" first) becomes -1
    at = head + sum(row + 4 * len(labels[k]) + len(tags[k]) for k in range(3)) + 1
    assert data[at] == 0
    data[at] = 0xFF
    neg = tmp_path / "neg.ply"
    neg.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"neg.ply: malformed data: element 'vertex': row 3: negative list length"):
        list(PlyVertexSource(neg).iter_chunks(20))
