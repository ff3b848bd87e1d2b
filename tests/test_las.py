"""LAS/LAZ input: attributes and precision, chunked reading, class and return filters, errors."""

from __future__ import annotations

import builtins
import json
import os
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner

from hybrid_mesher.cli import main
from hybrid_mesher.errors import ConfigError, InputError
from hybrid_mesher.io.filters import FilteredSource, PointFilter, parse_classes
from hybrid_mesher.io.las import STANDARD_TYPES, LasVertexSource, read_las
from hybrid_mesher.io.ply_writer import PlyMeshWriter
from hybrid_mesher.stats import RunStats
from hybrid_mesher.topology import mesh_report

laspy = pytest.importorskip("laspy")

#: a projected (UTM-like) origin: float32 would keep only about 0.03 m of it
OFFSET = (512_000.0, 5_403_000.0, 300.0)


def terrain(nx: int = 90, ny: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A jittered grid on a gentle surface, 0.5 m spacing, near ``OFFSET``; class 2 (ground)
    on the left part, 6 (building) on a raised block, 5 (vegetation) on the right."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(nx) * 0.5, np.arange(ny) * 0.5, indexing="ij")
    x = x.ravel() + rng.uniform(-0.1, 0.1, x.size)
    y = y.ravel() + rng.uniform(-0.1, 0.1, y.size)
    z = 0.2 * np.sin(x / 3.0) + 0.1 * np.cos(y / 2.0)
    cls = np.where(x < 0.6 * x.max(), 2, 5).astype(np.uint8)
    block = (x > 3) & (x < 5) & (y > 3) & (y < 5)
    cls[block] = 6
    pts = np.column_stack([x + OFFSET[0], y + OFFSET[1], z + OFFSET[2]])
    return pts, cls


def write_las(path: Path, points: np.ndarray, classification: np.ndarray | None = None, *, point_format: int = 3,
              version: str = "1.2", returns: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """A LAS (or, for a ``.laz`` name, LAZ) file with mm scale and ``OFFSET``."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array(OFFSET)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    n = len(points)
    las.intensity = (np.arange(n) * 37 % 65535).astype(np.uint16)
    if classification is not None:
        las.classification = classification
    if returns is not None:
        las.return_number, las.number_of_returns = returns
    else:
        las.return_number = np.ones(n, np.uint8)
        las.number_of_returns = np.ones(n, np.uint8)
    las.gps_time = np.linspace(1000.0, 1001.0, n)
    if "red" in las.point_format.dimension_names:
        las.red = np.arange(n, dtype=np.uint16)
    las.write(str(path))
    return path


def read_ply(path: Path) -> plyfile.PlyData:
    return plyfile.PlyData.read(str(path))


def faces_of(path: Path) -> np.ndarray:
    return np.vstack(read_ply(path)["face"].data["vertex_indices"]).astype(np.int64)


def as_ply(vertex: np.ndarray, path: Path) -> Path:
    """The same rows as a binary PLY point cloud (float64 coordinates)."""
    with PlyMeshWriter(path, vertex.dtype, len(vertex)) as w:
        w.write_vertices(vertex)
        w.write_faces(np.zeros((0, 3), np.int64))
    return path


def run(args: list[str]):
    return CliRunner().invoke(main, [str(a) for a in args])


# --------------------------------------------------------------------------- reading


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_read_las_keeps_precision_and_attributes(tmp_path, suffix):
    pts, cls = terrain()
    path = write_las(tmp_path / f"t{suffix}", pts, cls)
    cloud = read_las(path)
    assert cloud.format == suffix[1:]
    v = cloud.vertex
    assert v.dtype.names[:3] == ("x", "y", "z") and all(v.dtype[a] == np.float64 for a in "xyz")
    # exactly the header's X * scale + offset: nothing lost at 5 million metres
    raw = laspy.read(str(path))
    for a, big in zip("xyz", "XYZ"):
        np.testing.assert_array_equal(v[a], raw.points[big] * 0.001 + OFFSET["xyz".index(a)])
    np.testing.assert_allclose(cloud.points, pts, rtol=0, atol=0.0005 + 1e-9)
    assert not np.allclose(cloud.points.astype(np.float32).astype(np.float64), pts, rtol=0, atol=0.0005)
    np.testing.assert_array_equal(v["classification"], cls)
    np.testing.assert_array_equal(v["intensity"], (np.arange(len(pts)) * 37 % 65535))
    np.testing.assert_array_equal(v["gps_time"], np.linspace(1000.0, 1001.0, len(pts)))
    for name in ("intensity", "return_number", "number_of_returns", "classification", "gps_time", "red",
                 "scan_angle_rank", "point_source_id"):
        assert v.dtype[name] == np.dtype(STANDARD_TYPES[name]), name


def test_point_format_6_and_extra_bytes(tmp_path):
    pts, cls = terrain(8, 8)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets, header.scales = np.array(OFFSET), np.array([0.01] * 3)
    header.add_extra_dim(laspy.ExtraBytesParams(name="Range m", type=np.float32))
    header.add_extra_dim(laspy.ExtraBytesParams(name="echo", type="3u1"))
    header.add_extra_dim(laspy.ExtraBytesParams(name="big", type=np.uint64))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts.T
    las.classification = cls
    las["Range m"] = np.arange(len(pts), dtype=np.float32)
    las["echo"] = np.tile(np.array([1, 2, 3], np.uint8), (len(pts), 1))
    las["big"] = np.arange(len(pts), dtype=np.uint64)
    las.write(str(tmp_path / "f6.laz"))
    v = read_las(tmp_path / "f6.laz").vertex
    assert v.dtype["scan_angle"] == np.int16 and "scan_angle_rank" not in v.dtype.names
    assert v.dtype["Range_m"] == np.float32 and v.dtype["big"] == np.float64
    np.testing.assert_array_equal(v["Range_m"], np.arange(len(pts)))
    np.testing.assert_array_equal(v["echo_2"], 3)
    np.testing.assert_array_equal(v["classification"], cls)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_chunks_are_the_rows_read_whole(tmp_path, suffix):
    pts, cls = terrain()
    path = write_las(tmp_path / f"t{suffix}", pts, cls)
    whole = read_las(path).vertex
    source = LasVertexSource(path)
    assert source.n_vertices == len(whole) and source.vertex_dtype == whole.dtype and not source.has_normals
    chunks = list(source.iter_chunks(101))
    assert [s for s, _ in chunks] == list(range(0, len(whole), 101))
    assert np.concatenate([c for _, c in chunks]).tobytes() == whole.tobytes()


@pytest.mark.parametrize("point_format", range(11))
def test_rows_are_laspys_values_in_every_point_format(tmp_path, point_format):
    """Random bytes in every field (bit fields, waveform fields, extra bytes scaled, in
    arrays, 64-bit): each property of the rows read whole and in chunks, LAS and LAZ,
    is laspy's own value for it, byte for byte."""
    from hybrid_mesher.io.las import _columns

    rng = np.random.default_rng(point_format)
    version = "1.4" if point_format >= 6 else ("1.3" if point_format >= 4 else "1.2")
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.offsets, header.scales = np.array(OFFSET), np.array([0.001, 0.002, 0.0005])
    header.add_extra_dim(laspy.ExtraBytesParams(name="gain", type=np.int16, scales=np.array([0.5]),
                                                offsets=np.array([3.0])))
    header.add_extra_dim(laspy.ExtraBytesParams(name="echo", type="3u1"))
    header.add_extra_dim(laspy.ExtraBytesParams(name="big", type=np.int64))
    las = laspy.LasData(header)
    n = 5_000
    las.points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    raw = las.points.array
    raw.view(np.uint8)[:] = rng.integers(0, 256, raw.nbytes, dtype=np.uint8)
    for axis in "XYZ":
        raw[axis] = rng.integers(-(2**31), 2**31, n, dtype=np.int64)
    for suffix in (".las", ".laz"):
        path = tmp_path / f"f{point_format}{suffix}"
        las.write(str(path))
        record = laspy.read(str(path)).points
        columns = _columns(record.point_format)
        expected = np.empty(n, dtype=[(c.name, c.dtype) for c in columns])
        with np.errstate(invalid="ignore", over="ignore"):
            for c in columns:
                expected[c.name] = np.asarray(c.get(record))
        whole = read_las(path).vertex
        assert whole.dtype == expected.dtype
        assert whole.tobytes() == expected.tobytes(), suffix
        chunks = [c for _, c in LasVertexSource(path).iter_chunks(1_234)]
        assert np.concatenate(chunks).tobytes() == expected.tobytes(), suffix


def test_coordinates_beyond_the_limit_under_an_absurd_scale(tmp_path, caplog):
    """A scale that takes 32-bit coordinates beyond +-1e30: those rows read as NaN
    (and are counted in the warning), whole and in chunks; the others keep their value."""
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.offsets, header.scales = np.zeros(3), np.array([1e25, 1.0, 1.0])
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(6, header=header)
    las.points.array["X"] = [0, 1, 10**6, -(10**6), 7, 10**9]
    las.points.array["Y"] = np.arange(6)
    path = tmp_path / "absurd.las"
    las.write(str(path))
    expected = np.array([0.0, 1e25, np.nan, np.nan, 7 * 1e25, np.nan])
    with caplog.at_level("WARNING"):
        whole = read_las(path).vertex
    np.testing.assert_array_equal(whole["x"], expected)
    np.testing.assert_array_equal(whole["y"], np.arange(6))
    assert "3 points with a coordinate beyond +-1e+30 are treated as non-finite" in caplog.text
    chunks = np.concatenate([c for _, c in LasVertexSource(path).iter_chunks(4)])
    assert chunks.tobytes() == whole.tobytes()


# --------------------------------------------------------------------------- filters


def test_parse_classes_numbers_names_and_errors():
    assert parse_classes("2,9") == (2, 9)
    assert parse_classes("ground, Water,2") == (2, 9)
    assert parse_classes("low-vegetation,vegetation") == (3, 4, 5)
    assert parse_classes("noise") == (7, 18)
    with pytest.raises(ConfigError, match=r"^classes: unknown class 'grund'") as e:
        parse_classes("grund")
    assert e.value.said_with(lambda name: "--" + name).startswith("--classes: unknown class 'grund'")
    with pytest.raises(ConfigError, match=r"^classes: class 256 is out of range \(0-255\)$"):
        parse_classes("256")
    with pytest.raises(ConfigError, match=r"^classes: no class given"):
        parse_classes(" , ")
    assert PointFilter.from_options(None, "all") is None


def test_return_filters():
    v = np.zeros(5, dtype=[("return_number", "u1"), ("number_of_returns", "u1"), ("classification", "u1")])
    v["return_number"] = [1, 2, 1, 3, 0]
    v["number_of_returns"] = [1, 2, 3, 3, 0]
    assert PointFilter(returns="first").mask(v).tolist() == [True, False, True, False, True]
    assert PointFilter(returns="last").mask(v).tolist() == [True, True, False, True, True]
    with pytest.raises(InputError, match=r"^c\.ply: no point is left after classes 9 \(5 points read\)$") as e:
        PointFilter(classes=(9,)).apply(v, "c.ply")
    assert e.value.path == "c.ply"
    assert e.value.said_with(lambda name: "--" + name) == "c.ply: no point is left after --classes 9 (5 points read)"
    with pytest.raises(InputError, match="needs the vertex property classification"):
        PointFilter(classes=(2,)).apply(v[["return_number"]], "c.ply")


def test_filtered_source_numbers_kept_rows(tmp_path):
    pts, cls = terrain()
    path = write_las(tmp_path / "t.laz", pts, cls)
    f = PointFilter(classes=(2,))
    source = FilteredSource(LasVertexSource(path), f)
    chunks = list(source.iter_chunks(50))
    rows = np.concatenate([c for _, c in chunks])
    assert [s for s, _ in chunks] == list(np.cumsum([0] + [len(c) for _, c in chunks[:-1]]))
    assert rows.tobytes() == f.apply(read_las(path).vertex, "t").tobytes()
    assert source.n_vertices == np.count_nonzero(cls == 2) and source.n_filtered == np.count_nonzero(cls != 2)


def test_report_row_shows_filtered_points():
    row = RunStats(points=10, points_used=6, points_filtered=3).format_report().splitlines()[0]
    assert row == "points        10 read, 3 filtered out, 6 used, 0 dropped"


# --------------------------------------------------------------------------- the command


@pytest.mark.parametrize("streamed", [False, True])
def test_laz_meshes_like_the_same_points_in_ply(tmp_path, streamed):
    pts, cls = terrain()
    laz = write_las(tmp_path / "t.laz", pts, cls)
    ply = as_ply(read_las(laz).vertex, tmp_path / "t_f64.ply")
    extra = ["--slices", "2", "--workers", "1"] if streamed else []
    r1 = run([laz, "-o", tmp_path / "a.ply", "--stats-json", tmp_path / "a.json"] + extra)
    assert r1.exit_code == 0, r1.output
    r2 = run([ply, "-o", tmp_path / "b.ply"] + extra)
    assert r2.exit_code == 0, r2.output
    a, b = faces_of(tmp_path / "a.ply"), faces_of(tmp_path / "b.ply")
    assert len(a) > len(pts) and a.tobytes() == b.tobytes()
    out = read_ply(tmp_path / "a.ply")["vertex"].data
    assert out.dtype["x"] == np.dtype("<f8") and "intensity" in out.dtype.names
    np.testing.assert_array_equal(out["classification"], cls)
    report = mesh_report(a, len(out))
    assert report.edges_nonmanifold == 0 and report.edges_orientation_conflict == 0
    d = json.loads((tmp_path / "a.json").read_text())
    assert d["points"] == len(pts) and d["points_filtered"] == 0 and d["slices"] == (2 if streamed else 1)


@pytest.mark.parametrize("streamed", [False, True])
def test_classes_keep_only_ground(tmp_path, streamed):
    pts, cls = terrain()
    laz = write_las(tmp_path / "t.laz", pts, cls)
    extra = ["--slices", "2", "--workers", "1"] if streamed else []
    r = run([laz, "-o", tmp_path / "g.ply", "--classes", "ground", "--stats-json", tmp_path / "g.json"] + extra)
    assert r.exit_code == 0, r.output
    n_ground = int(np.count_nonzero(cls == 2))
    assert f"{len(pts):,} read, {len(pts) - n_ground:,} filtered out, " in r.output
    out = read_ply(tmp_path / "g.ply")["vertex"].data
    assert len(out) == n_ground and (out["classification"] == 2).all()
    d = json.loads((tmp_path / "g.json").read_text())
    assert (d["points"], d["points_filtered"]) == (len(pts), len(pts) - n_ground)
    # the same points given as a PLY file, filtered by the same option, mesh the same
    ply = as_ply(read_las(laz).vertex, tmp_path / "t_f64.ply")
    r2 = run([ply, "-o", tmp_path / "p.ply", "--classes", "2"] + extra)
    assert r2.exit_code == 0, r2.output
    assert faces_of(tmp_path / "g.ply").tobytes() == faces_of(tmp_path / "p.ply").tobytes()


def test_returns_last(tmp_path):
    pts, cls = terrain(12, 12)
    n = len(pts)
    nr = np.where(np.arange(n) % 3 == 0, 2, 1).astype(np.uint8)
    rn = np.where((np.arange(n) % 3 == 0) & (np.arange(n) % 2 == 0), 1, nr).astype(np.uint8)
    laz = write_las(tmp_path / "r.laz", pts, cls, returns=(rn, nr))
    r = run([laz, "-o", tmp_path / "o.ply", "--returns", "last"])
    assert r.exit_code == 0, r.output
    out = read_ply(tmp_path / "o.ply")["vertex"].data
    assert len(out) == np.count_nonzero(rn >= nr)
    assert (out["return_number"] == out["number_of_returns"]).all()


def test_filter_errors(tmp_path):
    pts, cls = terrain(8, 8)
    ply = as_ply(np.rec.fromarrays(pts.T, names="x,y,z"), tmp_path / "plain.ply")
    r = run([ply, "-o", tmp_path / "o.ply", "--classes", "2"])
    assert r.exit_code == 1
    assert r.output.strip() == (f"Error: {ply}: --classes 2 needs the vertex property classification, "
                                "which the input does not have")
    laz = write_las(tmp_path / "t.laz", pts, cls)
    r = run([laz, "-o", tmp_path / "o.ply", "--classes", "water"])
    assert r.exit_code == 1 and r.output.strip() == f"Error: {laz}: no point is left after --classes 9 (64 points read)"
    r = run([laz, laz, "-o", tmp_path / "o.ply", "--classes", "2"])
    assert r.exit_code == 2 and "--classes and --returns need a single input cloud" in r.output
    r = run([laz, "-o", tmp_path / "o.ply", "--classes", "grass"])
    assert r.exit_code == 2 and "unknown class 'grass'" in r.output
    assert sorted(os.listdir(tmp_path)) == ["plain.ply", "t.laz"]


# --------------------------------------------------------------------------- bad files


def _las_bytes(tmp_path: Path, suffix: str) -> bytes:
    pts, cls = terrain(10, 10)
    return write_las(tmp_path / f"seed{suffix}", pts, cls).read_bytes()


def _check_error(tmp_path: Path, path: Path, message: str, streamed: bool = False) -> None:
    before = sorted(os.listdir(tmp_path))
    args = [path, "-o", tmp_path / "out.ply"] + (["--slices", "2"] if streamed else [])
    r = run(args)
    assert r.exit_code == 1, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {path}: {message}"), r.output
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("streamed", [False, True])
def test_corrupt_laz(tmp_path, streamed):
    data = bytearray(_las_bytes(tmp_path, ".laz"))
    start = int.from_bytes(data[96:100], "little")  # offset to point data
    rng = np.random.default_rng(3)
    for i in rng.integers(start + 8, len(data) - 64, 40):
        data[i] ^= 0xFF
    path = tmp_path / "bad.laz"
    path.write_bytes(bytes(data[: len(data) - 40]))
    r = run([path, "-o", tmp_path / "out.ply"] + (["--slices", "2"] if streamed else []))
    assert r.exit_code in (0, 1), r.output  # a flipped byte may still decode to (wrong) points
    if r.exit_code == 1:
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"Error: {path}: "), r.output
    (tmp_path / "out.ply").unlink(missing_ok=True)
    # cut inside the compressed points: always an error
    path.write_bytes(_las_bytes(tmp_path, ".laz")[: start + 200])
    _check_error(tmp_path, path, "", streamed)


def test_bad_header_and_truncated_las(tmp_path):
    good = _las_bytes(tmp_path, ".las")
    path = tmp_path / "bad.las"
    path.write_bytes(b"LASF" + b"\0" * 50)
    _check_error(tmp_path, path, "malformed LAS header: ")
    path.write_bytes(b"PK\x03\x04" + good[4:])
    _check_error(tmp_path, path, "not a LAS file (no LASF signature)")
    path.write_bytes(good[: len(good) - 100])
    _check_error(tmp_path, path, "truncated data: the header declares 100 points, the file holds 97")
    _check_error(tmp_path, path, "truncated data: the header declares 100 points", streamed=True)
    path.write_bytes(b"")
    _check_error(tmp_path, path, "file is empty")


def test_unsupported_point_format(tmp_path):
    data = bytearray(_las_bytes(tmp_path, ".las"))
    data[104] = 42  # point data format id
    path = tmp_path / "pf42.las"
    path.write_bytes(bytes(data))
    _check_error(tmp_path, path, "unsupported LAS point format: ")


def test_missing_extra_says_what_to_install(tmp_path, monkeypatch):
    path = tmp_path / "t.laz"
    path.write_bytes(_las_bytes(tmp_path, ".laz"))
    real_import = builtins.__import__

    def no_laspy(name, *args, **kwargs):
        if name == "laspy" or name.startswith("laspy."):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_laspy)
    _check_error(tmp_path, path, "reading LAS/LAZ needs laspy: pip install 'hybrid-mesher[las]'")
    with pytest.raises(InputError, match=r"needs laspy: pip install 'hybrid-mesher\[las\]'$"):
        read_las(path)


def test_terrascan_tile_ground_only(shared_data):
    tiles = sorted((shared_data / "lidar_terrascan_als").glob("*.laz"))
    if not tiles:
        pytest.skip("no LAZ tile in the shared data")
    cloud = read_las(tiles[0])
    v = cloud.vertex
    assert len(v) == 697_721 and {"intensity", "classification", "gps_time", "nir"} <= set(v.dtype.names)
    kept = PointFilter(classes=(2,)).apply(v, str(tiles[0]))
    assert 0 < len(kept) < len(v) and (kept["classification"] == 2).all()
    # the chunked reader gives the same rows
    source = LasVertexSource(tiles[0])
    head = next(iter(source.iter_chunks(1000)))[1]
    assert head.tobytes() == v[:1000].tobytes()


def test_shipped_real_tile(tmp_path):
    tile = Path(__file__).resolve().parent.parent / "examples" / "data" / "autzen_crop.laz"
    cloud = read_las(tile)
    assert len(cloud) == 6083 and np.count_nonzero(cloud.vertex["classification"] == 2) == 1276
    assert cloud.points[:, 0].min() > 636_500  # projected coordinates, as stored
    for extra in ([], ["--slices", "2", "--workers", "1"]):
        out = tmp_path / f"g{len(extra)}.ply"
        r = run([tile, "-o", out, "--classes", "ground"] + extra)
        assert r.exit_code == 0, r.output
        v = read_ply(out)["vertex"].data
        assert len(v) == 1276 and (v["classification"] == 2).all()
        report = mesh_report(faces_of(out), len(v))
        assert report.edges_nonmanifold == 0 and report.edges_orientation_conflict == 0
        assert report.faces > len(v)
