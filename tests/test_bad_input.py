"""Bad input catalogue: what the command does with each kind of broken or awkward input.

Every case runs the command in-process (click's CliRunner) on the in-core path and, where
the input reaches it, on the streamed path (``--slices 3``). A refused input must give
exactly one line ``Error: FILE: problem`` on stderr, the documented exit code, no
traceback, and leave the output folder empty. Awkward but usable input (NaN, duplicates,
large offsets) must be meshed as well as the clean equivalent.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher.cli import main
from hybrid_mesher.io import ply_writer
from hybrid_mesher.topology import mesh_report

HEAD = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
BIN_HEAD = (b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n")

PATHS = pytest.mark.parametrize("streamed", [False, True], ids=["in-core", "streamed"])


def _ascii_points(rows: list[str]) -> bytes:
    return HEAD.replace(b"vertex 3", b"vertex %d" % len(rows)) + "".join(r + "\n" for r in rows).encode()


def run(src, out, streamed: bool, *extra):
    args = [str(src), "-o", str(out), *map(str, extra)] + (["--slices", "3"] if streamed else [])
    return CliRunner().invoke(main, args)


def assert_refused(result, code: int, message: str, out_dir: Path):
    """Exit code, the message as the one error line, no traceback, nothing left in ``out_dir``."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exc_info
    assert "Traceback" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert errors == [f"Error: {message}"]
    assert result.stderr.endswith(f"Error: {message}\n")
    assert sorted(os.listdir(out_dir)) == []


@pytest.fixture
def out_dir(tmp_path) -> Path:
    d = tmp_path / "out"
    d.mkdir()
    return d


def read_mesh(path):
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64) if ply["face"].count else \
        np.zeros((0, 3), np.int64)
    return v, faces


def mesh_ok(tmp_path, src, out, streamed, *extra):
    js = tmp_path / "run.json"
    result = run(src, out, streamed, "--stats-json", js, *extra)
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    v, faces = read_mesh(out)
    report = mesh_report(faces, len(v))
    assert report.is_clean, report
    return result, json.loads(js.read_text()), v, faces, report


# -- files that are not usable PLY point clouds ------------------------------------
# (id, content, message on the in-core path, message on the streamed path)

SAME = None  # the streamed path says the same

FILES = [
    ("empty", b"", "file is empty", SAME),
    ("not a PLY", b"hello\n", "not a PLY file", SAME),
    ("STL, not PLY", b"solid cube\nfacet normal 0 0 1\n", "not a PLY file", SAME),
    ("no vertex element", b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
     b"end_header\n", "no vertex element", SAME),
    ("missing z", HEAD.replace(b"property float z\n", b"") + b"0 0\n1 0\n0 1\n",
     "vertex element has no 'z' property", SAME),
    ("list-typed x", HEAD.replace(b"property float x", b"property list uchar float x") + b"1 0 0 0\n" * 3,
     "vertex property 'x' is a list, expected a scalar", SAME),
    ("malformed header", HEAD.replace(b"vertex 3", b"vertex three"),
     "malformed header: line 3: expected integer count", SAME),
    ("counts exceed data: ascii rows", HEAD + b"0 0 0\n",
     "truncated data: element 'vertex': row 1: early end-of-file", SAME),
    ("counts exceed data: ascii cut in a row", HEAD + b"0 0 0\n1 0 0\n0 1",
     "truncated data: element 'vertex': row 2: property 'z': early end-of-line", SAME),
    ("counts exceed data: binary", BIN_HEAD + bytes(20),
     "truncated data: element 'vertex': row 1: early end-of-file",
     "truncated data: element 'vertex': row 1: early end-of-file (88 bytes missing)"),
    ("garbage after header: ascii", HEAD + b"\x80\xfe\x01 garbage\n" * 3,
     "malformed data: non-ASCII bytes in ASCII data", SAME),
    ("garbage after header: ascii text", HEAD + b"0 0 0\nnot numbers here\n0 1 0\n",
     "malformed data: element 'vertex': row 1: property 'x': malformed input",
     "malformed data: element 'vertex': row 1: property 'x': malformed input 'not'"),
    ("garbage after header: binary, too short", BIN_HEAD + b"\xff" * 7,
     "truncated data: element 'vertex': row 0: early end-of-file",
     "truncated data: element 'vertex': row 0: early end-of-file (101 bytes missing)"),
    ("zero points", HEAD.replace(b"vertex 3", b"vertex 0"), "too few usable points: 0 (at least 3 are needed)",
     "no vertex with finite x, y, z (0 vertices)"),
    ("one point", _ascii_points(["0 0 0"]), "too few usable points: 1 (at least 3 are needed)", SAME),
    ("two points", _ascii_points(["0 0 0", "1 0 0"]), "too few usable points: 2 (at least 3 are needed)", SAME),
    ("all points identical", _ascii_points(["1 2 3"] * 5), "too few usable points: 1 (at least 3 are needed)", SAME),
    ("collinear points", _ascii_points([f"{i} {2 * i} 0" for i in range(6)]), "all points are collinear", SAME),
    ("only NaN and Inf", _ascii_points(["nan 0 0", "0 inf 0", "0 0 -inf"]),
     "too few usable points: 0 (at least 3 are needed)", "no vertex with finite x, y, z (3 vertices)"),
    ("two finite points and NaN", _ascii_points(["nan 0 0", "1 0 0", "0 1 0"]),
     "too few usable points: 2 (at least 3 are needed)", SAME),
]


@pytest.mark.parametrize("content, in_core, streamed_message", [f[1:] for f in FILES], ids=[f[0] for f in FILES])
@PATHS
def test_unusable_file_is_refused_in_one_line(tmp_path, out_dir, content, in_core, streamed_message, streamed):
    src = tmp_path / "scan.ply"
    src.write_bytes(content)
    message = streamed_message if streamed and streamed_message is not SAME else in_core
    assert_refused(run(src, out_dir / "mesh.ply", streamed), 1, f"{src}: {message}", out_dir)


@PATHS
def test_missing_input(tmp_path, out_dir, streamed):
    src = tmp_path / "scan.ply"
    assert_refused(run(src, out_dir / "mesh.ply", streamed), 1, f"{src}: no such file", out_dir)


@PATHS
def test_input_is_a_directory(tmp_path, out_dir, streamed):
    assert_refused(run(tmp_path, out_dir / "mesh.ply", streamed), 1, f"{tmp_path}: is a directory", out_dir)


def test_garbage_binary_data_is_read_as_numbers(tmp_path, out_dir):
    """Full-length random bytes after a valid header: every row is a number; the unusable ones are dropped."""
    rng = np.random.default_rng(7)
    head = BIN_HEAD.replace(b"vertex 9", b"vertex 60")
    data = rng.integers(0, 256, 60 * 12, dtype=np.uint8).tobytes()
    src = tmp_path / "scan.ply"
    src.write_bytes(head + data)
    xyz = np.frombuffer(data, "<f4").reshape(-1, 3).astype(np.float64)
    unusable = int((~np.isfinite(xyz) | (np.abs(xyz) > 1e30)).any(axis=1).sum())
    for streamed in (False, True):
        js = tmp_path / "run.json"
        result = run(src, out_dir / "mesh.ply", streamed, "--stats-json", js)
        assert "Traceback" not in result.output
        if result.exit_code == 0:
            assert json.loads(js.read_text())["points_dropped"] == unusable
            v, faces = read_mesh(out_dir / "mesh.ply")
            assert len(v) == 60 - unusable and mesh_report(faces, len(v)).faces_bad_index == 0
            for p in out_dir.iterdir():
                p.unlink()
            js.unlink()
        else:
            assert result.exit_code == 1
            assert result.stderr.splitlines()[-1].startswith(f"Error: {src}: ")
            assert sorted(os.listdir(out_dir)) == []


@pytest.mark.parametrize("text", [True, False], ids=["ascii", "binary"])
@PATHS
def test_bytes_after_the_declared_data_are_ignored(tmp_path, text, streamed):
    # found by fuzzing: the in-core ASCII reader refused a file the streamed one meshed,
    # because its decoder read ahead into the trailing bytes
    points, _ = sphere_cloud(200)
    clean = write_ply_file(tmp_path / "clean.ply", vertex_array(points), text=text)
    trailing = tmp_path / "trailing.ply"
    trailing.write_bytes(clean.read_bytes() + b"\x00garbage\xff\xfe" * 20)
    _, _, _, faces, _ = mesh_ok(tmp_path, trailing, tmp_path / "a.ply", streamed)
    _, _, _, ref_faces, _ = mesh_ok(tmp_path, clean, tmp_path / "b.ply", streamed)
    np.testing.assert_array_equal(faces, ref_faces)


# -- the output -------------------------------------------------------------------

@pytest.fixture
def cloud(tmp_path) -> Path:
    points, _ = sphere_cloud(200)
    return write_ply_file(tmp_path / "scan.ply", vertex_array(points))


@PATHS
def test_normals_input_without_normals_in_the_file(cloud, out_dir, streamed):
    message = f"{cloud}: --normals input was given but the input has no normals (nx, ny, nz)"
    assert_refused(run(cloud, out_dir / "mesh.ply", streamed, "--normals", "input"), 1, message, out_dir)


@PATHS
def test_output_path_equal_to_input(tmp_path, cloud, streamed):
    before = cloud.read_bytes()
    result = run(cloud, cloud, streamed)
    assert result.exit_code == 1
    assert result.stderr == f"Error: {cloud}: output path is the input file\n"
    assert cloud.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["scan.ply"]


@PATHS
def test_output_path_equal_to_input_by_another_name(tmp_path, cloud, streamed):
    other = tmp_path / "sub" / ".." / "scan.ply"
    (tmp_path / "sub").mkdir()
    result = run(cloud, other, streamed)
    assert result.exit_code == 1
    assert result.stderr == f"Error: {other}: output path is the input file\n"


@PATHS
def test_output_folder_missing(tmp_path, cloud, streamed):
    out = tmp_path / "no" / "mesh.ply"
    result = run(cloud, out, streamed)
    assert result.exit_code == 1
    assert result.stderr == f"Error: {out}: output folder does not exist\n"
    assert sorted(os.listdir(tmp_path)) == ["scan.ply"]


@PATHS
def test_output_folder_not_writable(cloud, out_dir, streamed, monkeypatch):
    # as root a chmod would not stop anyone, so the check itself is told "no"
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if mode == os.W_OK else real_access(p, mode, **kw))
    out = out_dir / "mesh.ply"
    assert_refused(run(cloud, out, streamed), 1, f"{out}: cannot write: permission denied", out_dir)


@PATHS
def test_output_file_cannot_be_created(cloud, out_dir, streamed, monkeypatch):
    # the folder looks writable but creating a file in it fails (read-only mount, ACLs)
    def refuse(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(ply_writer.tempfile, "mkstemp", refuse)
    out = out_dir / "mesh.ply"
    assert_refused(run(cloud, out, streamed), 1, f"{out}: cannot write: permission denied", out_dir)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes to read-only folders")
@PATHS
def test_output_folder_read_only(cloud, out_dir, streamed):
    out_dir.chmod(0o555)
    try:
        out = out_dir / "mesh.ply"
        assert_refused(run(cloud, out, streamed), 1, f"{out}: cannot write: permission denied", out_dir)
    finally:
        out_dir.chmod(0o755)


class _FullDisk:
    """A binary file whose disk fills up after ``room`` bytes."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, data):
        n = memoryview(data).nbytes
        if n > self._room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= n
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


@pytest.mark.parametrize("room", [0, 2000], ids=["in-header", "in-data"])
@PATHS
def test_full_disk(cloud, out_dir, streamed, room, monkeypatch):
    real_fdopen = os.fdopen

    def fdopen(fd, mode="r", *args, **kwargs):
        f = real_fdopen(fd, mode, *args, **kwargs)
        return _FullDisk(f, room) if "w" in mode and "b" in mode else f

    monkeypatch.setattr(ply_writer.os, "fdopen", fdopen)
    monkeypatch.setattr(ply_writer, "_BUFFER_BYTES", 0)  # unbuffered: the error comes at the write
    out = out_dir / "mesh.ply"
    assert_refused(run(cloud, out, streamed), 1, f"{out}: cannot write: no space left on device", out_dir)


# -- awkward but usable input: meshed ----------------------------------------------

@PATHS
def test_nan_and_inf_points_are_dropped_and_counted(tmp_path, streamed):
    points, _ = sphere_cloud(500)
    points[[3, 100, 250, 499], [0, 1, 2, 0]] = [np.nan, np.inf, -np.inf, np.nan]
    src = write_ply_file(tmp_path / "scan.ply", vertex_array(points))
    result, d, v, faces, report = mesh_ok(tmp_path, src, tmp_path / "mesh.ply", streamed)
    assert d["points"] == 500 and d["points_dropped"] == 4
    assert len(v) == 496 and np.isfinite(np.column_stack([v["x"], v["y"], v["z"]])).all()
    assert report.faces >= 2 * 496 - 4 - 40  # the rest is meshed: a closed sphere has 2n - 4
    warning = (f"warning: {src}: 4 points with non-finite coordinates are not meshed and not written" if not streamed
               else f"warning: {src}: skipping 4 vertices with non-finite coordinates")
    assert warning in result.stderr.splitlines()


@PATHS
def test_out_of_range_coordinates_are_dropped_like_nan(tmp_path, streamed):
    # found by fuzzing: corrupt doubles such as 1e300 overflowed the neighbour search
    points, _ = sphere_cloud(300)
    points[[10, 20]] = [[1e300, 0, 0], [0, -3e35, 1]]
    src = write_ply_file(tmp_path / "scan.ply", vertex_array(points, coord_dtype="f8"))
    result, d, v, faces, report = mesh_ok(tmp_path, src, tmp_path / "mesh.ply", streamed)
    assert d["points_dropped"] == 2 and len(v) == 298
    assert f"warning: {src}: 2 points with a coordinate beyond +-1e+30 are treated as non-finite" in result.stderr
    assert report.faces >= 2 * 298 - 4 - 30


@PATHS
def test_signalling_nan_gives_no_floating_point_warnings(tmp_path, streamed):
    # found by fuzzing: flipped bits make signalling NaNs, whose casts printed RuntimeWarnings
    points, normals = sphere_cloud(300)
    vertex = vertex_array(points, normals)
    vertex["x"].view(np.uint32)[5] = 0x7FA00000
    vertex["nx"].view(np.uint32)[9] = 0x7FA00001
    src = write_ply_file(tmp_path / "scan.ply", vertex)
    result, d, v, faces, report = mesh_ok(tmp_path, src, tmp_path / "mesh.ply", streamed)
    assert d["points_dropped"] == 1
    assert "RuntimeWarning" not in result.stderr
    assert all(line.startswith("warning: ") for line in result.stderr.splitlines()[:-13])


@PATHS
def test_exact_duplicates_are_meshed_once(tmp_path, streamed):
    points, _ = sphere_cloud(500)
    dup_of = np.arange(0, 500, 7)
    doubled = np.concatenate([points, points[dup_of]])  # the copies come after the originals
    src = write_ply_file(tmp_path / "dup.ply", vertex_array(doubled))
    ref = write_ply_file(tmp_path / "ref.ply", vertex_array(points))
    _, d, v, faces, report = mesh_ok(tmp_path, src, tmp_path / "dup_mesh.ply", streamed)
    _, _, _, ref_faces, ref_report = mesh_ok(tmp_path, ref, tmp_path / "ref_mesh.ply", streamed)
    assert len(v) == len(doubled)  # every input vertex is written ...
    assert faces.max() < 500  # ... but no face uses a copy
    assert report.faces_duplicate == 0
    if not streamed:
        np.testing.assert_array_equal(faces, ref_faces)  # exactly the mesh of the cloud without copies
    else:
        assert abs(report.faces - ref_report.faces) <= 0.01 * ref_report.faces
        assert report.edges_boundary <= ref_report.edges_boundary + 10
    assert d["points"] == 500 + len(dup_of) and d["points_used"] <= 500


@PATHS
def test_projected_coordinates_with_large_offsets(tmp_path, streamed):
    """UTM-like coordinates (x ~ 5e5 m, y ~ 4.9e6 m) with millimetre detail mesh like the same cloud at 0."""
    points, _ = sphere_cloud(1500, radius=0.05, jitter=0.01, seed=3)  # ~4.5 mm spacing, 0.5 mm noise
    offset = np.array([512_345.678, 4_901_234.567, 231.5])
    near = write_ply_file(tmp_path / "near.ply", vertex_array(points, coord_dtype="f8"))
    far = write_ply_file(tmp_path / "far.ply", vertex_array(points + offset, coord_dtype="f8"))
    _, d_near, _, _, near_report = mesh_ok(tmp_path, near, tmp_path / "near_mesh.ply", streamed)
    _, d_far, v, _, far_report = mesh_ok(tmp_path, far, tmp_path / "far_mesh.ply", streamed)
    np.testing.assert_allclose(v["x"] - offset[0], points[:, 0], atol=1e-9)  # written back exactly
    assert abs(far_report.faces - near_report.faces) <= 0.005 * near_report.faces
    assert far_report.edges_boundary <= near_report.edges_boundary + 6
    assert far_report.faces >= 2 * 1500 - 4 - 60
    assert d_far["diameters"] == pytest.approx(d_near["diameters"], rel=1e-6)


# -- signals: a clean exit, no output, no temporary files --------------------------

@pytest.fixture(scope="module")
def big_cloud(tmp_path_factory) -> Path:
    points, _ = sphere_cloud(300_000)
    return write_ply_file(tmp_path_factory.mktemp("big") / "big.ply", vertex_array(points))


@pytest.mark.parametrize("sig, code, said", [(signal.SIGINT, 130, "interrupted (SIGINT)"),
                                             (signal.SIGTERM, 143, "terminated (SIGTERM)")],
                         ids=["SIGINT", "SIGTERM"])
@PATHS
def test_signal_during_a_run(big_cloud, out_dir, streamed, sig, code, said):
    out = out_dir / "mesh.ply"
    cmd = [sys.executable, "-m", "hybrid_mesher", str(big_cloud), "-o", str(out), "-v"]
    # wait until the run is inside the work: after reading (in core), after the first slice
    # has been written to the temporary output (streamed)
    cmd += ["--slices", "3"] if streamed else []
    marker = "slice 1/3:" if streamed else "read 300000 points"
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        seen = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            seen.append(line)
            if marker in line:
                break
        assert any(marker in s for s in seen), "".join(seen)
        if streamed:
            assert any(p.name.startswith(".") for p in out_dir.iterdir())  # temporary files exist now
        proc.send_signal(sig)
        rest = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = "".join(seen) + rest
    assert proc.returncode == code, stderr
    assert stderr.endswith(f"Error: {big_cloud}: {said}\n")
    assert "Traceback" not in stderr
    assert sorted(os.listdir(out_dir)) == []  # the slice workspace lives here too: gone
