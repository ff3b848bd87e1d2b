"""The hybrid-mesh command through click's CliRunner: exit codes, one-line messages, no tracebacks."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher import __version__
from hybrid_mesher.cli import main
from hybrid_mesher.config import Settings
from hybrid_mesher.errors import ReconstructionError
from hybrid_mesher.io.ply_writer import PlyMeshWriter
from hybrid_mesher.core import ReconstructionResult, ReconstructionStats

reconstruct_module = importlib.import_module("hybrid_mesher.core")


def runner() -> CliRunner:
    try:  # click < 8.2 mixes stderr into output unless told otherwise
        return CliRunner(mix_stderr=False)
    except TypeError:
        return CliRunner()


def run(*args: str):
    return runner().invoke(main, [str(a) for a in args], catch_exceptions=False)


class Stub:
    def __init__(self, error: BaseException | None = None):
        self.settings: Settings | None = None
        self.error = error

    def __call__(self, points, normals=None, diameter=None, *, settings=None, progress=None):
        self.settings = settings
        if progress:
            progress("pivot", 1, 1)
        if self.error is not None:
            raise self.error
        faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        return ReconstructionResult(faces=faces, normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)),
                                    stats=ReconstructionStats(points=len(points)))


@pytest.fixture
def stub(monkeypatch):
    s = Stub()
    monkeypatch.setattr(reconstruct_module, "reconstruct", s)
    return s


@pytest.fixture
def cloud(tmp_path):
    points, _ = sphere_cloud(40)
    return write_ply_file(tmp_path / "in.ply", vertex_array(points))


def assert_one_line_error(result, code: int, message: str):
    assert result.exit_code == code, result.output
    assert result.stderr == f"Error: {message}\n"
    assert "Traceback" not in result.output


def test_success_writes_output_and_summary(tmp_path, cloud, stub):
    out = tmp_path / "out.ply"
    result = run(cloud, "-o", out)
    assert result.exit_code == 0, result.output
    assert out.is_file()
    lines = result.stderr.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"{out}: 40 points, 2 triangles, ")
    assert lines[0].endswith(" s")
    assert result.stdout == ""


def test_options_reach_settings(tmp_path, cloud, stub):
    result = run(cloud, "-o", tmp_path / "out.ply", "--diameter", "0.1", "--max-diameter", "0.4",
                 "--normals", "estimate", "--viewpoint", "-1,2.5,3e1", "--max-hole", "0", "--no-rotate")
    assert result.exit_code == 0, result.output
    assert stub.settings == Settings(diameter=0.1, max_diameter=0.4, normals="estimate",
                                     viewpoint=(-1.0, 2.5, 30.0), max_hole=0, rotate_ball=False)


def test_defaults_reach_settings(tmp_path, cloud, stub):
    assert run(cloud, "-o", tmp_path / "out.ply").exit_code == 0
    assert stub.settings == Settings()


def test_ascii_flag(tmp_path, cloud, stub):
    assert run(cloud, "-o", tmp_path / "out.ply", "--ascii").exit_code == 0
    assert (tmp_path / "out.ply").read_bytes().startswith(b"ply\nformat ascii 1.0\n")


def test_quiet_hides_warnings_and_summary(tmp_path, stub):
    points, _ = sphere_cloud(10)
    points[3] = np.nan
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    loud = run(src, "-o", tmp_path / "a.ply")
    assert loud.exit_code == 0
    assert f"warning: {src}: 1 points with non-finite coordinates" in loud.stderr
    assert "(1 non-finite dropped)" in loud.stderr
    quiet = run(src, "-q", "-o", tmp_path / "b.ply")
    assert quiet.exit_code == 0
    assert quiet.stderr == ""


def test_verbose_logs_stages(tmp_path, cloud, stub):
    result = run(cloud, "-v", "-o", tmp_path / "out.ply")
    assert result.exit_code == 0
    assert "pivot ..." in result.stderr
    assert "read 40 points" in result.stderr


def test_version():
    result = run("--version")
    assert result.exit_code == 0
    assert result.stdout == f"hybrid-mesh {__version__}\n"


def test_help():
    result = run("--help")
    assert result.exit_code == 0
    for option in ("--diameter", "--max-diameter", "--normals", "--viewpoint", "--max-hole", "--no-rotate", "--ascii"):
        assert option in result.stdout


# -- bad input: exit 1, one line -------------------------------------------------

def test_missing_input(tmp_path, stub):
    src = tmp_path / "x.ply"
    assert_one_line_error(run(src, "-o", tmp_path / "out.ply"), 1, f"{src}: no such file")


def test_not_a_ply(tmp_path, stub):
    src = tmp_path / "bunny.ply"
    src.write_text("hello\n")
    assert_one_line_error(run(src, "-o", tmp_path / "out.ply"), 1, f"{src}: not a PLY file")


def test_truncated_input(tmp_path, stub):
    src = tmp_path / "t.ply"
    src.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
                    b"property float y\nproperty float z\nend_header\n" + bytes(20))
    assert_one_line_error(run(src, "-o", tmp_path / "out.ply"), 1,
                          f"{src}: truncated data: element 'vertex': row 1: early end-of-file")
    assert not (tmp_path / "out.ply").exists()


def test_output_is_input(tmp_path, cloud, stub):
    assert_one_line_error(run(cloud, "-o", cloud), 1, f"{cloud}: output path is the input file")


def test_output_folder_missing(tmp_path, cloud, stub):
    out = tmp_path / "no" / "out.ply"
    assert_one_line_error(run(cloud, "-o", out), 1, f"{out}: output folder does not exist")


def test_reconstruction_failure(tmp_path, cloud, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct", Stub(ReconstructionError("no seed triangle found")))
    assert_one_line_error(run(cloud, "-o", tmp_path / "out.ply"), 1, f"{cloud}: no seed triangle found")
    assert not (tmp_path / "out.ply").exists()


def test_interrupt_while_writing_leaves_nothing(tmp_path, cloud, stub, monkeypatch):
    def interrupted(self, faces):
        raise KeyboardInterrupt

    monkeypatch.setattr(PlyMeshWriter, "write_faces", interrupted)
    result = run(cloud, "-o", tmp_path / "out.ply")
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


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


@pytest.mark.parametrize(
    "points, problem",
    [
        (np.array([[0.0, 0, 0], [1, 0, 0]]), "too few usable points: 2 (at least 3 are needed)"),
        (np.zeros((5, 3)), "too few usable points: 1 (at least 3 are needed)"),
        (np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), "too few usable points: 2 (at least 3 are needed)"),
        (np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)]), "all points are collinear"),
    ],
)
@pytest.mark.parametrize("streamed", [False, True], ids=["in-core", "streamed"])
def test_unusable_point_sets_end_with_one_line_error(tmp_path, points, problem, streamed):
    from click.testing import CliRunner

    from hybrid_mesher.cli import main as cli_main

    src = write_ply_file(tmp_path / "few.ply", vertex_array(points))
    out = tmp_path / "out.ply"
    args = [str(src), "-o", str(out)] + (["--slices", "2"] if streamed else [])
    result = CliRunner().invoke(cli_main, args)
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == f"Error: {src}: {problem}"
    assert "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["few.ply"]
