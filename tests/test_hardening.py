"""Hostile but plausible uses of the command: far outliers, repeated points, odd files in
place of the input or the output, parents killed mid-run, files changing under the reader.

Each case runs on the in-core path and, where it applies, on the streamed one
(``--slices 4``), and checks the exact outcome: the mesh that should be made, or the one
``Error: FILE: problem`` line, its exit code and an output folder left as it was.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher.cli import main
from hybrid_mesher.topology import mesh_report

PATHS = pytest.mark.parametrize("streamed", [False, True], ids=["in-core", "streamed"])


def run(src, out, streamed: bool, *extra):
    # one worker: the slices are meshed in this process (the output does not depend on it)
    args = [str(src), "-o", str(out), *map(str, extra)] + (["--slices", "4", "--workers", "1"] if streamed else [])
    return CliRunner().invoke(main, args)


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"].data
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64) if ply["face"].count else \
        np.zeros((0, 3), np.int64)
    return v, faces


def face_set(faces: np.ndarray) -> set[tuple[int, int, int]]:
    """Triangles as vertex sets (orientation and rotation aside)."""
    return {tuple(t) for t in np.sort(faces, axis=1).tolist()}


def assert_refused(result, code: int, message: str, out_dir: Path, left: list[str] | None = None):
    """Exit code, the message as the one error line at the end, no traceback, ``out_dir`` as it was."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exc_info
    assert "Traceback" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert errors == [f"Error: {message}"], result.stderr
    assert result.stderr.endswith(f"Error: {message}\n")
    assert sorted(os.listdir(out_dir)) == sorted(left or [])


def capsule() -> tuple[np.ndarray, np.ndarray]:
    """A closed capsule of 4,034 points, long enough for 4 slices: ``(points, normals)``."""
    from test_workers import capsule_cloud

    return capsule_cloud(0.1, 0.5, 12.0)


@pytest.fixture
def out_dir(tmp_path) -> Path:
    d = tmp_path / "out"
    d.mkdir()
    return d


# --------------------------------------------------------------------------- far outliers


@PATHS
def test_a_far_outlier_does_not_cost_surface(tmp_path, out_dir, streamed):
    # cells of 1e-3 over a box 1e4 wide: more cells than int64 counts
    points, normals = sphere_cloud(3000, radius=0.01, center=(1.0, 2.0, 3.0))
    clean = write_ply_file(tmp_path / "clean.ply", vertex_array(points, coord_dtype="f8"))
    far = np.vstack([points, [[-1e4, -1e4, -1e4], [1e4, 1e4, 1e4]]])
    noisy = write_ply_file(tmp_path / "noisy.ply", vertex_array(far, coord_dtype="f8"))
    meshes = []
    for src in (clean, noisy):
        out = out_dir / f"{src.stem}.ply"
        result = run(src, out, streamed)
        assert result.exit_code == 0, result.output
        v, faces = read_mesh(out)
        report = mesh_report(faces, len(v))
        assert report.is_clean and report.edges_boundary == 0, report
        assert report.vertices_used == len(points)
        meshes.append(faces)
    if streamed:
        # the slices follow the bounding box, which the outlier moves: the same surface
        assert len(meshes[1]) == len(meshes[0])
    else:
        assert face_set(meshes[1]) == face_set(meshes[0])


def test_far_outlier_grid_keys_stay_one_to_one():
    from hybrid_mesher.pivot import ball_pivot

    points, normals = sphere_cloud(3000, radius=0.01)
    far_p = np.vstack([points, [[-1e4, -1e4, -1e4], [1e4, -1e4, 1e4]]])
    far_n = np.vstack([normals, [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    near = ball_pivot(points, normals, [4e-3])
    far = ball_pivot(far_p, far_n, [4e-3])
    assert face_set(np.asarray(far.faces)) == face_set(np.asarray(near.faces))
    assert len(near.faces) == 2 * len(points) - 4


# --------------------------------------------------------------------------- what -o may replace


@pytest.fixture
def small_cloud(tmp_path) -> Path:
    points, _ = sphere_cloud(400)
    return write_ply_file(tmp_path / "small.ply", vertex_array(points))


def _special_file(path: Path, kind: str) -> None:
    if kind == "fifo":
        os.mkfifo(path)
    else:
        try:  # the same device as /dev/null
            os.mknod(path, 0o666 | __import__("stat").S_IFCHR, os.makedev(1, 3))
        except (PermissionError, AttributeError):
            pytest.skip("creating a device node needs privileges")


@PATHS
@pytest.mark.parametrize("kind", ["fifo", "device"])
@pytest.mark.parametrize("option", ["-o", "--stats-json"])
def test_output_that_is_not_a_regular_file_is_refused(small_cloud, out_dir, streamed, kind, option):
    special = out_dir / "special"
    _special_file(special, kind)
    mesh = out_dir / "mesh.ply"
    args = ["--stats-json", special] if option == "--stats-json" else []
    result = run(small_cloud, special if option == "-o" else mesh, streamed, *args)
    assert_refused(result, 1, f"{special}: not a regular file (refusing to replace it)", out_dir, ["special"])
    assert special.exists() and not special.is_file()


@PATHS
def test_output_symlink_is_written_through(small_cloud, tmp_path, out_dir, streamed):
    target_dir = tmp_path / "elsewhere"
    target_dir.mkdir()
    target = target_dir / "target.ply"
    target.write_bytes(b"old")
    link = out_dir / "mesh.ply"
    link.symlink_to(target)
    json_target = target_dir / "run.json"
    json_link = out_dir / "run.json"
    json_link.symlink_to(json_target)
    result = run(small_cloud, link, streamed, "--stats-json", json_link)
    assert result.exit_code == 0, result.output
    assert link.is_symlink() and json_link.is_symlink()
    assert sorted(os.listdir(target_dir)) == ["run.json", "target.ply"]
    v, faces = read_mesh(target)
    assert mesh_report(faces, len(v)).is_clean and len(faces) > 0
    assert '"triangles"' in json_target.read_text()


@PATHS
def test_empty_output_path_is_refused_before_any_work(small_cloud, out_dir, streamed):
    result = run(small_cloud, "", streamed)
    assert_refused(result, 1, "'': output path is empty", out_dir)


# --------------------------------------------------------------------------- repeated points


def _run_json(src, out, *extra) -> dict:
    js = Path(out).with_suffix(".json")
    result = CliRunner().invoke(main, [str(src), "-o", str(out), "--stats-json", str(js), *map(str, extra)])
    assert result.exit_code == 0, result.output
    import json

    return json.loads(js.read_text())


@pytest.mark.parametrize("slices", ["1", "4"])
def test_repeated_points_are_meshed_once_when_streamed(tmp_path, out_dir, slices):
    points, _ = capsule()
    src = write_ply_file(tmp_path / "tiled.ply", vertex_array(np.tile(points, (10, 1))))
    core = _run_json(src, out_dir / "core.ply")
    streamed = _run_json(src, out_dir / "streamed.ply", "--slices", slices)
    # the same spacing, measured on another sample of the same distinct points
    assert streamed["diameters"][0] == pytest.approx(core["diameters"][0], rel=0.02)
    v, faces = read_mesh(out_dir / "streamed.ply")
    report = mesh_report(faces, len(v))
    assert report.is_clean and report.edges_boundary == 0, report
    assert len(faces) == core["triangles"] == 2 * len(points) - 4
    assert faces.max() < len(points)  # the first copy of each point is the one meshed


# --------------------------------------------------------------------------- killed runs


def _alive(pids: list[int]) -> list[int]:
    import psutil

    alive = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                alive.append(pid)
        except psutil.NoSuchProcess:
            pass
    return alive


def test_sigkill_of_the_parent_ends_its_workers_and_a_later_run_cleans_up(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    import psutil
    from helpers import torus_cloud

    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    src = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "m.ply"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    p = subprocess.Popen([sys.executable, "-m", "hybrid_mesher", str(src), "-o", str(out), "--slices", "4",
                          "--workers", "2"], stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while p.poll() is None and time.monotonic() < deadline:
        names = os.listdir(out_dir)
        try:
            workers = [c.pid for c in psutil.Process(p.pid).children(recursive=True)
                       if "spawn_main" in " ".join(c.cmdline())]
        except psutil.Error:
            workers = []
        if len(workers) >= 2 and any(n.startswith(".hybrid_mesher-slices-") for n in names):
            break
        time.sleep(0.02)
    if p.poll() is not None:
        pytest.skip("the run ended before it could be killed")
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    deadline = time.monotonic() + 60  # (a loaded machine may be slow to schedule them)
    while _alive(workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _alive(workers) == []
    left = sorted(os.listdir(out_dir))
    assert any(n.startswith(".hybrid_mesher-slices-") for n in left), left
    # as if killed a while ago (a younger work file may be a run just starting)
    old = time.time() - 60
    for name in left:
        path = out_dir / name
        for f in [path / "lock"] if path.is_dir() else [path]:
            if f.exists():
                os.utime(f, (old, old))
    # a temporary mesh of the same name, as a run killed while writing leaves
    stale = out_dir / ".m.ply.abcd1234.tmp"
    stale.write_bytes(b"ply\n")
    os.utime(stale, (old, old))
    result = run(src, out, True)
    assert result.exit_code == 0, result.output
    assert sorted(os.listdir(out_dir)) == ["m.ply"]
    assert "removed work files left by an ended run" in result.stderr


# --------------------------------------------------------------------------- files changing under the reader

_TRUNCATE_WHILE_READING = r"""
import os, sys
import numpy as np
from hybrid_mesher.io import ply_reader
path, keep = sys.argv[1], int(sys.argv[2])
def cut():
    os.truncate(path, keep)
# the file is cut once its size has been checked and its rows are about to be read:
# right after a memory map of them is made, or right after the reader's own size check
real_memmap = np.memmap
class memmap(real_memmap):
    def __new__(cls, *a, **k):
        m = real_memmap.__new__(cls, *a, **k)
        if m.dtype.names:  # the rows (not a probe of whether the file can be mapped)
            cut()
        return m
np.memmap = memmap
if hasattr(ply_reader, "_check_room"):
    real_check = ply_reader._check_room
    def check(*a):
        real_check(*a)
        cut()
    ply_reader._check_room = check
from hybrid_mesher.cli import run
sys.argv = ["hybrid-mesh", path, "-o", sys.argv[3]]
run()
"""


def test_input_truncated_while_it_is_read_in_core(tmp_path):
    import subprocess
    import sys

    points, _ = sphere_cloud(200_000)
    src = write_ply_file(tmp_path / "big.ply", vertex_array(points))
    data = src.read_bytes()
    header = data.index(b"end_header\n") + len(b"end_header\n")
    keep = header + 12 * 1000 + 5  # 1000 whole rows and a piece of the next
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parent.parent),
                                                        os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-c", _TRUNCATE_WHILE_READING, str(src), str(keep), str(out_dir / "m.ply")],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 1, (p.returncode, p.stderr)
    assert p.stderr == f"Error: {src}: truncated data: element 'vertex': row 1000: early end-of-file\n"
    assert os.listdir(out_dir) == []


# --------------------------------------------------------------------------- output layout


@PATHS
@pytest.mark.parametrize("ascii_out", [False, True], ids=["binary", "ascii"])
def test_output_of_a_cloud_without_normals_has_them_added(tmp_path, out_dir, streamed, ascii_out):
    from hybrid_mesher import __version__

    points, true_normals = capsule()
    n = len(points)
    points[7] = np.nan  # a dropped row: the faces after it are renumbered
    src = write_ply_file(tmp_path / "bare.ply", vertex_array(points, extra={"i": np.arange(n, dtype=np.int32)}))
    out = out_dir / "mesh.ply"
    result = run(src, out, streamed, *(["--ascii"] if ascii_out else []))
    assert result.exit_code == 0, result.output
    ply = plyfile.PlyData.read(str(out))
    assert ply.comments == [f"generated by hybrid_mesher {__version__}"]
    v = ply["vertex"].data
    assert v.dtype.names == ("x", "y", "z", "i", "nx", "ny", "nz")
    assert list(v["i"]) == [k for k in range(n) if k != 7]
    n = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # estimated outward: they agree with the sphere's own
    assert (np.einsum("ij,ij->i", n, np.delete(true_normals, 7, axis=0)) > 0.95).all()
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
    assert mesh_report(faces, len(v)).is_clean


# --------------------------------------------------------------------------- scan sets (.conf)


@pytest.fixture
def scan_conf(tmp_path):
    """``scan_conf(pose_line) -> .conf path`` listing one small scan with that pose."""
    points, _ = sphere_cloud(200)
    write_ply_file(tmp_path / "small.ply", vertex_array(points))

    def make(pose: str) -> Path:
        conf = tmp_path / "set.conf"
        conf.write_text(f"bmesh small.ply {pose}\n")
        return conf

    return make


def test_quaternion_with_huge_components_is_normalised(scan_conf, out_dir):
    conf = scan_conf("0 0 0 1e200 1e200 0 0")
    out = out_dir / "m.ply"
    result = CliRunner().invoke(main, [str(conf), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    # one warning for the one line, whatever reads the file
    warnings = [ln for ln in result.stderr.splitlines() if "quaternion of length" in ln]
    assert warnings == [f"warning: {conf}: line 1: quaternion of length 1.41421e+200 normalised"]
    v, faces = read_mesh(out)
    assert mesh_report(faces, len(v)).is_clean and len(faces) > 0


def test_translation_beyond_the_coordinate_limit_names_the_conf_line(scan_conf, out_dir):
    conf = scan_conf("1e300 0 0 0 0 0 1")
    result = CliRunner().invoke(main, [str(conf), "-o", str(out_dir / "m.ply")])
    assert_refused(result, 1, f"{conf}: line 1: translation beyond +-1e+30 (no scan is that far away)", out_dir)


# --------------------------------------------------------------------------- inputs that are not files


class _Hang(Exception):
    pass


@pytest.fixture
def no_hang():
    """Fail (instead of waiting forever) when a run blocks for 20 s."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        pytest.skip("needs SIGALRM in the main thread")

    def alarm(signum, frame):
        raise _Hang("the run blocked")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, 20)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.signal(signal.SIGALRM, previous)


@PATHS
@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "fifo-conf"])
def test_input_that_is_not_a_regular_file_is_refused(tmp_path, out_dir, streamed, kind, no_hang):
    if kind == "fifo-conf" and streamed:
        pytest.skip("scan sets are meshed in core")
    if kind == "dev-zero":
        if not os.path.exists("/dev/zero"):
            pytest.skip("no /dev/zero")
        src = "/dev/zero"
    else:
        src = tmp_path / ("scans.conf" if kind == "fifo-conf" else "pipe.ply")
        os.mkfifo(src)
    result = run(src, out_dir / "m.ply", streamed)
    assert_refused(result, 1, f"{src}: not a regular file", out_dir)


# --------------------------------------------------------------------------- runs that make no triangle


@PATHS
@pytest.mark.parametrize("case", ["tiny-ball", "line-and-outlier"])
def test_a_run_that_makes_no_triangle_fails_the_same_way_on_both_paths(tmp_path, out_dir, streamed, case):
    if case == "tiny-ball":
        points, _ = sphere_cloud(2000)
        extra = ["--diameter", "1e-9"]
        span = "1e-09 to 2.25e-09"
    else:  # a line is no surface; the outlier makes the cloud not collinear
        points = np.column_stack([np.arange(1000.0) * 0.01, np.zeros(1000), np.zeros(1000)])
        points = np.vstack([points, [[5.0, 3.0, 0.0]]])
        extra = ["--diameter", "0.02"]
        span = "0.02 to 0.045"
    src = write_ply_file(tmp_path / "c.ply", vertex_array(points))
    result = run(src, out_dir / "m.ply", streamed, *extra)
    assert_refused(result, 1, f"{src}: no triangle could be made with ball diameters {span} (see --diameter)",
                   out_dir)


@PATHS
def test_a_ball_far_wider_than_the_cloud_is_refused_at_once(tmp_path, out_dir, streamed):
    points, _ = sphere_cloud(2000)
    src = write_ply_file(tmp_path / "c.ply", vertex_array(points))
    result = run(src, out_dir / "m.ply", streamed, "--diameter", "1e9")
    assert result.exit_code == 2, result.output
    diagonal = float(np.linalg.norm(points.astype(np.float32).max(axis=0) - points.astype(np.float32).min(axis=0)))
    assert result.stderr.splitlines()[-1] == (
        f"Error: --diameter 1e+09 is more than 4 times the size of the cloud (bounding box diagonal {diagonal:.6g})")
    assert os.listdir(out_dir) == []


# --------------------------------------------------------------------------- the run report


@PATHS
def test_stats_json_that_cannot_be_written_takes_the_mesh_with_it(small_cloud, out_dir, streamed, monkeypatch):
    import hybrid_mesher.cli as cli
    from hybrid_mesher.errors import OutputError

    js = out_dir / "run.json"

    def full_disk(path, data):
        raise OutputError(f"{path}: cannot write: no space left on device")

    monkeypatch.setattr(cli, "write_json", full_disk)
    result = run(small_cloud, out_dir / "m.ply", streamed, "--stats-json", js)
    assert_refused(result, 1, f"{js}: cannot write: no space left on device", out_dir)


# --------------------------------------------------------------------------- options


@PATHS
def test_max_diameter_below_the_chosen_diameter_is_refused_the_same_way(small_cloud, out_dir, streamed):
    result = run(small_cloud, out_dir / "m.ply", streamed, "--max-diameter", "1e-6")
    assert result.exit_code == 2, result.output
    last = result.stderr.splitlines()[-1]
    assert last.startswith("Error: --max-diameter (1e-06) is smaller than the ball diameter ")
    assert last.endswith(" chosen from the point spacing (give --diameter too, or a larger --max-diameter)")
    assert "--diameter (" not in last
    assert os.listdir(out_dir) == []


# --------------------------------------------------------------------------- input normals


@PATHS
def test_normals_input_refuses_unusable_normals(tmp_path, out_dir, streamed):
    points, _ = capsule()
    normals = np.full((len(points), 3), np.nan)
    src = write_ply_file(tmp_path / "nan_normals.ply", vertex_array(points, normals))
    result = run(src, out_dir / "m.ply", streamed, "--normals", "input")
    assert_refused(result, 1, f"{src}: --normals input was given but {len(points)} input normals are zero or not "
                   "finite", out_dir)


@PATHS
def test_unusable_normals_are_replaced_with_one_warning_naming_the_file(tmp_path, out_dir, streamed):
    points, true_normals = capsule()
    normals = true_normals.copy()
    normals[::2] = 0.0
    src = write_ply_file(tmp_path / "half.ply", vertex_array(points, normals))
    result = run(src, out_dir / "m.ply", streamed)
    assert result.exit_code == 0, result.output
    warnings = [ln for ln in result.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings == [f"warning: {src}: {(len(points) + 1) // 2} input normals are zero or not finite; "
                        "estimating all normals"]
    v, faces = read_mesh(out_dir / "m.ply")
    report = mesh_report(faces, len(v))
    assert report.is_clean and report.edges_boundary == 0, report


def test_unusable_normals_warning_names_the_file_in_library_calls(tmp_path, out_dir, caplog):
    """Called as a library (hybrid_mesher.files.mesh_file), the one warning names the file,
    and the reconstruction's own file-less warning does not follow it."""
    from hybrid_mesher.files import mesh_file

    points, true_normals = capsule()
    normals = true_normals.copy()
    normals[:7] = np.nan
    src = write_ply_file(tmp_path / "seven.ply", vertex_array(points, normals))
    with caplog.at_level("WARNING"):
        mesh_file(src, out_dir / "m.ply")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warnings == [f"{src}: 7 input normals are zero or not finite; estimating all normals"]


def _scan_pair(tmp_path: Path, bad: tuple[int, int]) -> list[Path]:
    """The capsule's two halves as two scans, the first ``bad[i]`` normals of scan ``i`` zero."""
    points, normals = capsule()
    half = points[:, 2] < np.median(points[:, 2])
    scans = []
    for i, part in enumerate((half, ~half)):
        n = normals[part].copy()
        n[: bad[i]] = 0.0
        scans.append(write_ply_file(tmp_path / f"scan{i}.ply", vertex_array(points[part], n)))
    return scans


@pytest.mark.parametrize("bad", [(4, 0), (4, 9)], ids=["one-scan", "two-scans"])
def test_unusable_normals_of_a_scan_set_are_named_by_scan(tmp_path, out_dir, caplog, bad):
    """A scan set (several files): the warning names the scans holding unusable normals,
    once; --normals input refuses them, naming them too."""
    from hybrid_mesher.scans import mesh_scans

    scans = _scan_pair(tmp_path, bad)
    with caplog.at_level("WARNING"):
        mesh_scans(scans, out_dir / "m.ply")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    names = f"{scans[0]}" if not bad[1] else f"{scans[0]} (4), {scans[1]} (9)"
    assert warnings == [f"{names}: {sum(bad)} input normals are zero or not finite; estimating all normals"]
    (out_dir / "m.ply").unlink()
    result = CliRunner().invoke(main, [*map(str, scans), "-o", str(out_dir / "m.ply"), "--normals", "input"])
    assert_refused(result, 1, f"{names}: --normals input was given but {sum(bad)} input normals are zero or "
                   "not finite", out_dir)


@PATHS
def test_partial_input_normals_are_replaced_whole(tmp_path, out_dir, streamed):
    points, true_normals = capsule()
    n = len(points)
    extra = {"nx": np.full(n, 5.0, np.float32), "ny": np.full(n, -7.0, np.float32)}
    src = write_ply_file(tmp_path / "nxny.ply", vertex_array(points, extra=extra))
    result = run(src, out_dir / "m.ply", streamed)
    assert result.exit_code == 0, result.output
    v, _ = read_mesh(out_dir / "m.ply")
    assert v.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    n = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", n, true_normals) > 0.95).all()


# --------------------------------------------------------------------------- headers


@PATHS
@pytest.mark.parametrize("shape", ["one-long-comment", "many-lines"])
def test_a_header_beyond_the_size_limit_is_refused_at_once(tmp_path, out_dir, streamed, shape):
    from hybrid_mesher.io.ply_reader import HEADER_LIMIT

    filler = b"comment " + b"x" * (2 * HEADER_LIMIT) + b"\n" if shape == "one-long-comment" else \
        b"comment padding\n" * (2 * HEADER_LIMIT // 16)
    points, _ = sphere_cloud(50)
    body = write_ply_file(tmp_path / "plain.ply", vertex_array(points)).read_bytes()
    src = tmp_path / "big_header.ply"
    src.write_bytes(body.replace(b"ply\n", b"ply\n" + filler, 1).replace(b"format binary_little_endian 1.0\n", b"", 1)
                    .replace(b"ply\n", b"ply\nformat binary_little_endian 1.0\n", 1))
    result = run(src, out_dir / "m.ply", streamed)
    assert_refused(result, 1, f"{src}: malformed header: no end_header in the first 256 KiB (header size limit)",
                   out_dir)


def test_a_header_just_below_the_limit_is_read(tmp_path, out_dir):
    points, _ = sphere_cloud(400)
    body = write_ply_file(tmp_path / "plain.ply", vertex_array(points)).read_bytes()
    src = tmp_path / "long_header.ply"
    src.write_bytes(body.replace(b"end_header\n", b"comment padding\n" * 8000 + b"end_header\n", 1))
    result = run(src, out_dir / "m.ply", False)
    assert result.exit_code == 0, result.output


# --------------------------------------------------------------------------- files both readers take


def _with_list_property(vertex: np.ndarray, width: int | np.ndarray) -> np.ndarray:
    """``vertex`` with a list property ``labels`` of ``width`` values (an array: per row)."""
    widths = np.broadcast_to(width, len(vertex))
    v = np.empty(len(vertex), dtype=vertex.dtype.descr + [("labels", object)])
    for name in vertex.dtype.names:
        v[name] = vertex[name]
    for k in range(len(v)):
        v["labels"][k] = np.arange(widths[k], dtype=np.int32)
    return v


@PATHS
@pytest.mark.parametrize("case", ["blank-lines", "vertex-list-ascii", "vertex-list-binary", "faces-first-binary"])
def test_files_meshed_in_core_are_meshed_when_streamed(tmp_path, out_dir, streamed, case):
    points, _ = capsule()
    vertex = vertex_array(points)
    src = tmp_path / f"{case}.ply"
    if case == "blank-lines":
        data = write_ply_file(src, vertex, text=True).read_bytes()
        head = data.index(b"end_header\n") + len(b"end_header\n")
        rows = data[head:].split(b"\n")
        rows.insert(0, b"")
        rows.insert(1000, b"   ")
        src.write_bytes(data[:head] + b"\n".join(rows))
    elif case.startswith("vertex-list"):
        element = plyfile.PlyElement.describe(_with_list_property(vertex, 3), "vertex",
                                              len_types={"labels": "u1"}, val_types={"labels": "i4"})
        plyfile.PlyData([element], text=case.endswith("ascii")).write(str(src))
    else:
        faces = np.empty(5, dtype=[("vertex_indices", "i4", (3,))])
        faces["vertex_indices"] = np.arange(15).reshape(5, 3)
        plyfile.PlyData([plyfile.PlyElement.describe(faces, "face"),
                         plyfile.PlyElement.describe(vertex, "vertex")]).write(str(src))
    result = run(src, out_dir / "m.ply", streamed)
    assert result.exit_code == 0, result.output
    v, faces = read_mesh(out_dir / "m.ply")
    assert len(v) == len(points) and np.allclose(v["x"], points[:, 0].astype(np.float32))
    report = mesh_report(faces, len(v))
    assert report.is_clean and report.edges_boundary == 0, report


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_vertex_lists_of_varying_length_are_meshed_when_streamed(tmp_path, text):
    """A vertex list property whose length changes from row to row (the first row's the
    longest): the streamed run meshes it as the in-core one does, the list left out of
    the output with the same warning."""
    points, _ = capsule()
    widths = np.random.default_rng(3).integers(0, 4, len(points))
    widths[0] = 6
    element = plyfile.PlyElement.describe(_with_list_property(vertex_array(points), widths), "vertex",
                                          len_types={"labels": "u1"}, val_types={"labels": "i4"})
    src = tmp_path / "varying.ply"
    plyfile.PlyData([element], text=text).write(str(src))
    meshes = []
    for streamed in (False, True):
        out = tmp_path / f"m{int(streamed)}.ply"
        result = run(src, out, streamed)
        assert result.exit_code == 0, result.output
        assert f"warning: {src}: vertex list property 'labels' is not carried over to the output" in result.stderr
        meshes.append(read_mesh(out))
    (core_v, core_f), (s4_v, s4_f) = meshes
    assert core_v.dtype.names == s4_v.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    for axis in "xyz":
        np.testing.assert_array_equal(s4_v[axis], core_v[axis])
        np.testing.assert_array_equal(core_v[axis], points[:, "xyz".index(axis)].astype(np.float32))
    assert face_set(s4_f) == face_set(core_f)
    assert mesh_report(s4_f, len(s4_v)).is_clean


@pytest.mark.parametrize("streamed", [False, True], ids=["in-core", "streamed"])
def test_two_rows_on_one_ascii_line_are_reported_as_such(tmp_path, out_dir, streamed):
    points, _ = capsule()
    data = write_ply_file(tmp_path / "c.ply", vertex_array(points), text=True).read_bytes()
    head = data.index(b"end_header\n") + len(b"end_header\n")
    rows = data[head:].split(b"\n")
    rows[100:102] = [rows[100] + b" " + rows[101]]
    src = tmp_path / "two_rows.ply"
    src.write_bytes(data[:head] + b"\n".join(rows))
    result = run(src, out_dir / "m.ply", streamed)
    assert_refused(result, 1, f"{src}: malformed data: element 'vertex': row 100: expected end-of-line", out_dir)


# --------------------------------------------------------------------------- full disks


def test_full_disk_while_bucketing_names_the_output(tmp_path, out_dir, monkeypatch):
    import errno

    from hybrid_mesher.streaming import workspace

    points, _ = capsule()
    src = write_ply_file(tmp_path / "c.ply", vertex_array(points))
    real_open = open

    def full_open(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        if "slice_" in os.fspath(path) and "a" in mode:
            class Full:
                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    f.close()
                    return False

                def write(self, data):
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return Full()
        return f

    monkeypatch.setattr(workspace, "open", full_open, raising=False)
    out = out_dir / "m.ply"
    result = run(src, out, True)
    assert_refused(result, 1, f"{out}: cannot write: no space left on device", out_dir)


def test_streamed_run_checks_the_free_space_first(tmp_path, out_dir, monkeypatch):
    import collections
    import shutil

    points, _ = capsule()
    src = write_ply_file(tmp_path / "c.ply", vertex_array(points))
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 4096, 4096))
    out = out_dir / "m.ply"
    result = run(src, out, True)
    assert result.exit_code == 1, result.output
    last = result.stderr.splitlines()[-1]
    assert last.startswith(f"Error: {out}: cannot write: not enough free space next to it (0.0 MiB free, about ")
    assert last.endswith(" MiB needed for the slice workspace and the mesh)")
    assert os.listdir(out_dir) == []


# --------------------------------------------------------------------------- messages


def test_a_memory_limit_too_small_is_named_as_given(tmp_path, out_dir):
    points, _ = capsule()
    src = write_ply_file(tmp_path / "c.ply", vertex_array(points))
    result = CliRunner().invoke(main, [str(src), "-o", str(out_dir / "m.ply"), "--memory-limit", "221MiB",
                                       "--workers", "1"])
    assert result.exit_code == 2, result.output
    last = result.stderr.splitlines()[-1]
    assert last.startswith(f"Error: --memory-limit of {221 * 2**20} bytes ({2**20} left for a slice after the "
                           "program's own 220 MiB) is too small: "), last
    assert os.listdir(out_dir) == []


# --------------------------------------------------------------------------- many scans


def test_one_layer_of_many_overlapping_scans_costs_lookups_linear_in_the_scans(monkeypatch):
    import hybrid_mesher.views as views

    lookups = []

    class CountingTree(views.cKDTree):
        def query(self, x, *a, **k):
            lookups.append(len(x))
            return super().query(x, *a, **k)

    monkeypatch.setattr(views, "cKDTree", CountingTree)
    points, normals = sphere_cloud(200)
    k = 40  # one scan listed k times
    p, n = np.tile(points, (k, 1)), np.tile(normals, (k, 1))
    index = np.repeat(np.arange(k), len(points))
    keep = views.select_best_views(p, n, index, np.full((k, 4), np.nan))
    # ties go to the scan listed first: it alone is kept
    assert np.array_equal(keep, index == 0)
    # each scan's points are looked up until they are left out, not once per other scan
    assert len(lookups) <= 3 * k, len(lookups)
