"""The hybrid-mesh command through click's CliRunner: options, report, JSON, progress, exit codes.

Bad input files and what the command says about them are in ``test_bad_input.py``.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import warnings

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from helpers import sphere_cloud, torus_cloud, vertex_array, write_ply_file

from hybrid_mesher import __version__, cli
from hybrid_mesher.cli import main
from hybrid_mesher.config import Settings
from hybrid_mesher.core import ReconstructionResult, ReconstructionStats
from hybrid_mesher.errors import ReconstructionError
from hybrid_mesher.io.ply_writer import PlyMeshWriter
from hybrid_mesher.stats import SUMMARY_KEYS, PeakMemoryMonitor, ProgressLine, format_duration

reconstruct_module = importlib.import_module("hybrid_mesher.core")

#: the keys --stats-json promises (README)
REQUIRED_KEYS = {"points", "triangles", "faces_per_point", "io_time_s", "cpu_time_s", "wall_time_s",
                 "peak_memory_mb", "slices", "version"}
REPORT_ROWS = ["input", "output", "points", "triangles", "slices", "diameters", "holes filled", "normals", "I/O time",
               "CPU time", "wall time", "peak memory", "version"]


def runner() -> CliRunner:
    try:  # click < 8.2 mixes stderr into output unless told otherwise
        return CliRunner(mix_stderr=False)
    except TypeError:
        return CliRunner()


def run(*args: str):
    return runner().invoke(main, [str(a) for a in args], catch_exceptions=False)


class Stub:
    """Stands in for core.reconstruct: two triangles, or ``error``; ``action`` runs inside."""

    def __init__(self, error: BaseException | None = None, action=None):
        self.settings: Settings | None = None
        self.workers: int | None = None
        self.error = error
        self.action = action

    def __call__(self, points, normals=None, diameter=None, *, settings=None, progress=None, workers=1, copy=True):
        self.settings = settings
        self.workers = workers
        if progress:
            progress("pivot", 1, 1)
        if self.action is not None:
            self.action()
        if self.error is not None:
            raise self.error
        faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        return ReconstructionResult(faces=faces, normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)),
                                    stats=ReconstructionStats(points=len(points), points_used=4, holes_filled=1))


@pytest.fixture
def stub(monkeypatch):
    s = Stub()
    monkeypatch.setattr(reconstruct_module, "reconstruct", s)
    return s


@pytest.fixture
def cloud(tmp_path):
    points, _ = sphere_cloud(40)
    return write_ply_file(tmp_path / "in.ply", vertex_array(points))


def report_rows(stderr: str) -> dict[str, str]:
    """The report table's rows (name -> value); warning lines and the first run's compile
    line before it are skipped."""
    rows = {}
    for line in stderr.splitlines():
        if line.startswith(("warning: ", "compiling the numba kernels")):
            continue
        m = re.fullmatch(r"(\S+(?: \S+)?)\s{2,}(.*)", line)
        assert m, f"not a report row: {line!r}"
        rows[m.group(1)] = m.group(2)
    return rows


# -- the report ------------------------------------------------------------------

def test_success_writes_output_and_report(tmp_path, cloud, stub):
    out = tmp_path / "out.ply"
    result = run(cloud, "-o", out)
    assert result.exit_code == 0, result.output
    assert out.is_file()
    assert result.stdout == ""
    rows = report_rows(result.stderr)
    assert list(rows) == REPORT_ROWS
    assert rows["input"] == str(cloud) and rows["output"] == str(out)
    assert rows["points"] == "40 read, 4 used, 0 dropped"
    assert rows["triangles"] == "2 (0.50 per point)"
    assert rows["slices"] == "1"
    assert rows["holes filled"] == "1"
    assert re.fullmatch(r"read \d+\.\d\d s, write \d+\.\d\d s", rows["I/O time"])
    assert re.fullmatch(r"\d+\.\d\d s", rows["CPU time"]) and re.fullmatch(r"\d+\.\d\d s", rows["wall time"])
    assert re.fullmatch(r"\d+\.\d MiB", rows["peak memory"])
    assert rows["version"] == __version__


def test_stats_json_has_the_report_numbers(tmp_path, cloud, stub):
    out, js = tmp_path / "out.ply", tmp_path / "run.json"
    result = run(cloud, "-o", out, "--stats-json", js)
    assert result.exit_code == 0, result.output
    d = json.loads(js.read_text())
    assert list(d) == list(SUMMARY_KEYS) + ["input", "output", "streamed", "memory_limit_mb"]
    assert REQUIRED_KEYS <= set(d)
    assert (d["points"], d["points_used"], d["points_dropped"], d["triangles"], d["slices"]) == (40, 4, 0, 2, 1)
    assert d["faces_per_point"] == 0.5 and d["holes_filled"] == 1
    assert d["input"] == str(cloud) and d["output"] == str(out) and d["streamed"] is False
    assert d["memory_limit_mb"] is None and d["version"] == __version__
    assert set(d["io_time_s"]) == {"read", "write"}
    rows = report_rows(result.stderr)
    assert rows["peak memory"] == f"{d['peak_memory_mb']:.1f} MiB"
    assert rows["wall time"] == f"{d['wall_time_s']:.2f} s"
    assert sorted(os.listdir(tmp_path)) == ["in.ply", "out.ply", "run.json"]  # no temporary files


def test_in_core_and_streamed_report_the_same_keys(tmp_path):
    # long enough along its axis for three slices (each core two overlaps wide)
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    n = len(points)
    points[5] = np.nan
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    records = {}
    for name, extra in (("core", []), ("stream", ["--slices", "3", "--workers", "1"])):
        out, js = tmp_path / f"{name}.ply", tmp_path / f"{name}.json"
        result = run(src, "-o", out, "--stats-json", js, *extra)
        assert result.exit_code == 0, result.output
        d = records[name] = json.loads(js.read_text())
        assert list(report_rows(result.stderr)) == REPORT_ROWS
        assert d["points"] == n and d["points_dropped"] == 1
        assert d["triangles"] > 1.9 * n and d["faces_per_point"] == pytest.approx(d["triangles"] / d["points_used"])
        assert 0.99 * n <= d["points_used"] <= n - 1
        assert len(d["diameters"]) == 3 and d["peak_memory_mb"] > 0 and d["wall_time_s"] > 0
        assert d["cpu_time_s"] >= 0 and d["io_time_s"]["read"] >= 0 and d["io_time_s"]["write"] >= 0
    assert list(records["core"]) == list(records["stream"])
    assert (records["core"]["slices"], records["stream"]["slices"]) == (1, 3)
    assert (records["core"]["streamed"], records["stream"]["streamed"]) == (False, True)


def test_stats_json_not_written_when_the_run_fails(tmp_path, cloud, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct", Stub(ReconstructionError("no seed triangle found")))
    result = run(cloud, "-o", tmp_path / "out.ply", "--stats-json", tmp_path / "run.json")
    assert result.exit_code == 1
    assert result.stderr == f"Error: {cloud}: no seed triangle found\n"
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


@pytest.mark.parametrize("which, code, message", [
    ("output", 2, "--stats-json {js}: is the output mesh"),
    ("input", 2, "--stats-json {js}: is the input file"),
    ("missing", 1, "{js}: output folder does not exist"),
])
def test_stats_json_path_checked_before_any_work(tmp_path, cloud, stub, which, code, message):
    out = tmp_path / "out.ply"
    js = {"output": out, "input": cloud, "missing": tmp_path / "no" / "run.json"}[which]
    result = run(cloud, "-o", out, "--stats-json", js)
    assert result.exit_code == code
    assert result.stderr.splitlines()[-1] == "Error: " + message.format(js=js)
    assert stub.settings is None  # nothing was meshed
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


def test_quiet_hides_warnings_and_report(tmp_path, stub):
    points, _ = sphere_cloud(10)
    points[3] = np.nan
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    loud = run(src, "-o", tmp_path / "a.ply")
    assert loud.exit_code == 0
    first, *table = loud.stderr.splitlines()
    assert first == f"warning: {src}: 1 points with non-finite coordinates are not meshed and not written"
    assert report_rows("\n".join(table))["points"] == "10 read, 4 used, 1 dropped"
    quiet = run(src, "-q", "-o", tmp_path / "b.ply", "--stats-json", tmp_path / "b.json")
    assert quiet.exit_code == 0
    assert quiet.stderr == ""
    assert json.loads((tmp_path / "b.json").read_text())["points_dropped"] == 1  # -q keeps the JSON


def test_errors_stay_visible_with_quiet(tmp_path, stub):
    src = tmp_path / "x.ply"
    result = run(src, "-qq", "-o", tmp_path / "out.ply")
    assert result.exit_code == 1
    assert result.stderr == f"Error: {src}: no such file\n"


def test_verbose_logs_stages(tmp_path, cloud, stub):
    result = run(cloud, "-v", "-o", tmp_path / "out.ply")
    assert result.exit_code == 0
    assert "pivot ..." in result.stderr
    assert "read 40 points" in result.stderr
    assert "\r" not in result.stderr  # not a terminal: no progress line


def test_python_warnings_are_logged_not_printed(tmp_path, cloud, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct",
                        Stub(action=lambda: warnings.warn("overflow encountered in cast", RuntimeWarning)))
    plain = run(cloud, "-o", tmp_path / "a.ply")
    assert plain.exit_code == 0
    assert "RuntimeWarning" not in plain.stderr
    debug = run(cloud, "-vv", "-o", tmp_path / "b.ply")
    assert re.search(r"^RuntimeWarning: overflow encountered in cast \(test_cli\.py:\d+\)$", debug.stderr, re.M)


# -- progress ----------------------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_progress_line_counts_and_eta():
    clock, stream = FakeClock(), io.StringIO()
    line = ProgressLine(stream, clock=clock, min_interval=0.0)
    clock.t += 3
    line("normals", 1, 1)
    assert stream.getvalue() == "\rnormals 1/1 (100%), 0:03"
    clock.t += 10  # the first slice took 10 s: 30 s left for three more
    line("slices", 1, 4)
    clock.t += 20
    line("slices", 2, 4)
    clock.t += 3600
    line("slices", 4, 4)
    assert stream.getvalue().split("\r")[1:] == [
        "normals 1/1 (100%), 0:03",
        "slices 1/4 (25%), 0:10, ETA 0:30",
        "slices 2/4 (50%), 0:30, ETA 0:30",
        "slices 4/4 (100%), 1:00:30".ljust(len("slices 2/4 (50%), 0:30, ETA 0:30")),  # covers the longer line
    ]
    line.clear()
    assert stream.getvalue().endswith("\r" + " " * 26 + "\r")
    line.clear()  # nothing shown: nothing written
    assert stream.getvalue().endswith("\r" + " " * 26 + "\r")


def test_progress_line_is_throttled_but_shows_the_end():
    clock, stream = FakeClock(), io.StringIO()
    line = ProgressLine(stream, clock=clock, min_interval=1.0)
    for i in range(1, 11):
        clock.t += 0.25
        line("slices", i, 10)
    assert [s.split(" ")[1] for s in stream.getvalue().split("\r")[1:]] == ["1/10", "5/10", "9/10", "10/10"]


@pytest.mark.parametrize("seconds, text", [(0, "0:00"), (59.9, "0:59"), (61, "1:01"), (3600, "1:00:00"),
                                           (86399, "23:59:59"), (-5, "0:00")])
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


def test_progress_shown_on_a_terminal_only(tmp_path, cloud, stub, monkeypatch):
    monkeypatch.setattr(cli, "_stderr_is_terminal", lambda: True)
    shown = run(cloud, "-o", tmp_path / "a.ply")
    assert shown.exit_code == 0
    progress, table = shown.stderr.split("\n", 1)[0].rsplit("\r", 1)
    assert progress.startswith("\rpivot 1/1 (100%), 0:00")
    assert progress.endswith("\r" + " " * len("pivot 1/1 (100%), 0:00"))  # cleared before the report
    assert table == "input         " + str(cloud)
    quiet = run(cloud, "-q", "-o", tmp_path / "b.ply")
    assert quiet.stderr == ""


def test_progress_line_is_cleared_before_log_lines(tmp_path, cloud, stub, monkeypatch):
    monkeypatch.setattr(cli, "_stderr_is_terminal", lambda: True)
    result = run(cloud, "-v", "-o", tmp_path / "a.ply")
    assert result.exit_code == 0
    blank = "\r" + " " * len("pivot 1/1 (100%), 0:00") + "\r"
    # the INFO line after the pivot stage starts on a clean line
    assert re.search(re.escape(blank) + r"\S", result.stderr)


def test_streamed_run_reports_each_slice(tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "_stderr_is_terminal", lambda: True)
    monkeypatch.setattr(cli, "ProgressLine", lambda stream: ProgressLine(stream, min_interval=0.0))
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    result = run(src, "-o", tmp_path / "out.ply", "--slices", "3", "--workers", "1")
    assert result.exit_code == 0, result.output
    shown = re.findall(r"\r(slices \d/3 \(\d+%\)[^\r]*)", result.stderr)
    assert [s.split()[1] for s in shown] == ["1/3", "2/3", "3/3"]
    assert "ETA" in shown[0] and "ETA" not in shown[-1]


# -- memory limit (CI mode): exit 3 with the output written -----------------------

def fake_peak(monkeypatch, mib: float):
    monkeypatch.setattr(PeakMemoryMonitor, "peak_mb", property(lambda self: mib))


@pytest.mark.parametrize("slices", [[], ["--slices", "2"]], ids=["one-slice", "two-slices"])
def test_memory_limit_exceeded_exits_3_after_writing(tmp_path, cloud, monkeypatch, slices):
    fake_peak(monkeypatch, 612.0)
    out, js = tmp_path / "out.ply", tmp_path / "run.json"
    result = run(cloud, "-o", out, "--memory-limit", "512MB", "--stats-json", js, *slices)
    assert result.exit_code == 3
    *table, last = result.stderr.splitlines()
    assert last == f"Error: {out}: peak memory 612.0 MiB exceeded the limit of 488.3 MiB (--memory-limit 512MB)"
    assert report_rows("\n".join(table))["peak memory"] == "612.0 MiB (limit 488.3 MiB, exceeded)"
    assert out.is_file() and out.read_bytes().startswith(b"ply\n")  # the output is complete
    d = json.loads(js.read_text())
    assert d["peak_memory_mb"] == 612.0 and d["memory_limit_mb"] == pytest.approx(488.28125)
    assert sorted(os.listdir(tmp_path)) == ["in.ply", "out.ply", "run.json"]


def test_memory_limit_kept_exits_0(tmp_path, cloud, monkeypatch):
    fake_peak(monkeypatch, 300.0)
    result = run(cloud, "-o", tmp_path / "out.ply", "--memory-limit", "512MB")
    assert result.exit_code == 0, result.output
    assert report_rows(result.stderr)["peak memory"] == "300.0 MiB (limit 488.3 MiB)"


def test_memory_limit_exceeded_quiet_still_says_why(tmp_path, cloud, monkeypatch):
    fake_peak(monkeypatch, 612.0)
    out = tmp_path / "out.ply"
    result = run(cloud, "-q", "-o", out, "--memory-limit", "0.5GiB")
    assert result.exit_code == 3
    assert result.stderr == f"Error: {out}: peak memory 612.0 MiB exceeded the limit of 512.0 MiB (--memory-limit 0.5GiB)\n"


def test_memory_limit_measured_in_a_real_process(tmp_path, cloud):
    # --slices fixes the slicing, so the limit only checks; no Python process fits in 50 MB
    out = tmp_path / "out.ply"
    proc = subprocess.run([sys.executable, "-m", "hybrid_mesher", str(cloud), "-o", str(out), "-q",
                           "--slices", "2", "--memory-limit", "50MB"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 3, proc.stderr
    assert re.fullmatch(rf"Error: {re.escape(str(out))}: peak memory \d+\.\d MiB exceeded the limit of 47\.7 MiB "
                        r"\(--memory-limit 50MB\)\n", proc.stderr)
    assert out.is_file()


def test_in_core_run_in_a_real_process_ends_with_its_code_and_everything_written(tmp_path, cloud):
    # after an in-core run the process exits at once (no interpreter teardown): the mesh,
    # the report, the JSON record and the exit code must all be there
    out, record = tmp_path / "out.ply", tmp_path / "run.json"
    proc = subprocess.run([sys.executable, "-m", "hybrid_mesher", str(cloud), "-o", str(out), "--stats-json", str(record)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = report_rows(proc.stderr)
    faces = plyfile.PlyData.read(str(out))["face"].count
    assert faces > 0 and rows["triangles"].startswith(f"{faces:,}")
    assert json.loads(record.read_text())["triangles"] == faces
    few = write_ply_file(tmp_path / "few.ply", vertex_array(np.eye(3)[:2]))
    proc = subprocess.run([sys.executable, "-m", "hybrid_mesher", str(few), "-o", str(tmp_path / "few.out.ply")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert proc.stderr == f"Error: {few}: too few usable points: 2 (at least 3 are needed)\n"
    assert not (tmp_path / "few.out.ply").exists()


# -- options ---------------------------------------------------------------------

def test_options_reach_settings(tmp_path, cloud, stub):
    result = run(cloud, "-o", tmp_path / "out.ply", "--diameter", "0.1", "--max-diameter", "0.4",
                 "--normals", "estimate", "--viewpoint", "-1,2.5,3e1", "--max-hole", "0", "--no-rotate")
    assert result.exit_code == 0, result.output
    assert stub.settings == Settings(diameter=0.1, max_diameter=0.4, normals="estimate",
                                     viewpoint=(-1.0, 2.5, 30.0), max_hole=0, rotate_ball=False)


def test_defaults_reach_settings(tmp_path, cloud, stub):
    assert run(cloud, "-o", tmp_path / "out.ply").exit_code == 0
    assert stub.settings == Settings()
    assert stub.workers == (os.cpu_count() or 1)


def test_workers_reach_the_in_core_reconstruction(tmp_path, cloud, stub):
    assert run(cloud, "-o", tmp_path / "out.ply", "--workers", "3").exit_code == 0
    assert stub.workers == 3


def test_ascii_flag(tmp_path, cloud, stub):
    assert run(cloud, "-o", tmp_path / "out.ply", "--ascii").exit_code == 0
    assert (tmp_path / "out.ply").read_bytes().startswith(b"ply\nformat ascii 1.0\n")


def test_version():
    result = run("--version")
    assert result.exit_code == 0
    assert result.stdout == f"hybrid-mesh {__version__}\n"


def test_help():
    result = run("--help")
    assert result.exit_code == 0
    for option in ("--diameter", "--max-diameter", "--normals", "--viewpoint", "--max-hole", "--no-rotate", "--ascii",
                   "--slices", "--memory-limit", "--stats-json", "--verbose", "--quiet"):
        assert option in result.stdout


# -- failures: exit 1, 130, 143 -----------------------------------------------------

def test_reconstruction_failure(tmp_path, cloud, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct", Stub(ReconstructionError("no seed triangle found")))
    result = run(cloud, "-o", tmp_path / "out.ply")
    assert result.exit_code == 1
    assert result.stderr == f"Error: {cloud}: no seed triangle found\n"
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


def test_interrupt_while_writing_exits_130_and_leaves_nothing(tmp_path, cloud, stub, monkeypatch):
    def interrupted(self, faces):
        raise KeyboardInterrupt

    monkeypatch.setattr(PlyMeshWriter, "write_faces", interrupted)
    result = run(cloud, "-o", tmp_path / "out.ply", "--stats-json", tmp_path / "run.json")
    assert result.exit_code == 130
    assert result.stderr == f"Error: {cloud}: interrupted (SIGINT)\n"
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


def test_sigterm_exits_143_and_restores_the_handler(tmp_path, cloud, monkeypatch):
    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(reconstruct_module, "reconstruct", Stub(action=lambda: os.kill(os.getpid(), signal.SIGTERM)))
    result = run(cloud, "-o", tmp_path / "out.ply")
    assert result.exit_code == 143
    assert result.stderr == f"Error: {cloud}: terminated (SIGTERM)\n"
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]
    assert signal.getsignal(signal.SIGTERM) is before


# -- usage errors: exit 2 -----------------------------------------------------------

@pytest.mark.parametrize(
    "args, message",
    [
        (["--diameter", "-1"], "--diameter must be a positive number, got -1.0"),
        (["--diameter", "nan"], "--diameter must be a positive number, got nan"),
        (["--diameter", "0.5", "--max-diameter", "0.1"], "--max-diameter (0.1) is smaller than --diameter (0.5)"),
        (["--max-hole", "-1"], "--max-hole must be 0 or more, got -1"),
        (["--viewpoint", "1,2"], "Invalid value for '--viewpoint': expected three finite numbers X,Y,Z, got '1,2'"),
        (["--viewpoint", "1,2,inf"], "Invalid value for '--viewpoint': expected three finite numbers X,Y,Z, got '1,2,inf'"),
        (["--normals", "guess"], "Invalid value for '--normals': 'guess' is not one of 'auto', 'input', 'estimate'."),
        (["--diameter", "big"], "Invalid value for '--diameter': 'big' is not a valid float."),
        (["--memory-limit", "lots"], "--memory-limit: cannot read 'lots' as a size; expected a number with an "
                                     "optional unit, e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"),
        (["--slices", "0"], "Invalid value for '--slices': 0 is not in the range x>=1."),
    ],
)
def test_usage_errors(tmp_path, cloud, stub, args, message):
    result = run(cloud, "-o", tmp_path / "out.ply", *args)
    assert result.exit_code == 2
    assert result.stderr.rstrip("\n").splitlines()[-1] == f"Error: {message}"
    assert "Traceback" not in result.output
    assert stub.settings is None


def test_output_option_required(cloud):
    result = run(cloud)
    assert result.exit_code == 2
    assert "Missing option '-o' / '--output'" in result.stderr


def test_python_dash_m():
    proc = subprocess.run([sys.executable, "-m", "hybrid_mesher", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    assert proc.stdout == f"hybrid-mesh {__version__}\n"


# -- end to end, real reconstruction ----------------------------------------------

def _read_mesh(path):
    import plyfile

    ply = plyfile.PlyData.read(str(path))
    faces = np.vstack(ply["face"].data["vertex_indices"]) if ply["face"].count else np.zeros((0, 3), int)
    return ply["vertex"].data, faces


def test_end_to_end_sphere_is_clean_and_deterministic(tmp_path):
    from hybrid_mesher.topology import mesh_report

    points, _ = sphere_cloud(400)
    points[7] = np.nan
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    first = run(src, "-o", tmp_path / "a.ply")
    second = run(src, "-q", "-o", tmp_path / "b.ply")
    assert first.exit_code == 0 and second.exit_code == 0, first.output + second.output
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    vertex, faces = _read_mesh(tmp_path / "a.ply")
    assert len(vertex) == 399
    assert np.isfinite(np.column_stack([vertex["x"], vertex["y"], vertex["z"]])).all()
    report = mesh_report(faces, len(vertex))
    assert report.is_clean, report
    assert report.faces > 700


def test_end_to_end_example_cloud(tmp_path, example_cloud):
    from hybrid_mesher.topology import mesh_report

    out = tmp_path / "bunny_res3_mesh.ply"
    result = run(example_cloud, "-o", out)
    assert result.exit_code == 0, result.output
    vertex, faces = _read_mesh(out)
    assert vertex.dtype.names == ("x", "y", "z", "confidence", "intensity", "nx", "ny", "nz")
    assert len(vertex) == 1889
    report = mesh_report(faces, len(vertex))
    assert report.is_clean, report
    assert report.vertices_used > 0.95 * len(vertex)
    rows = report_rows(result.stderr)
    assert rows["points"] == f"1,889 read, {report.vertices_used:,} used, 0 dropped"
    assert rows["triangles"].startswith(f"{report.faces:,} (")
