"""examples/batch_mesh.sh: meshes a folder, carries on past a bad file, summarises, fails if any failed."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import plyfile
import pytest
from helpers import REPO_ROOT, sphere_cloud, torus_cloud, vertex_array, write_ply_file

SCRIPT = REPO_ROOT / "examples" / "batch_mesh.sh"

pytestmark = [pytest.mark.slow, pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")]


def batch(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    # the installed command may not be on PATH in every environment: run this interpreter's
    env = dict(os.environ, HYBRID_MESH=f"{sys.executable} -m hybrid_mesher", PYTHON=sys.executable)
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], capture_output=True, text=True, env=env,
                          timeout=timeout)


def summary(stdout: str) -> tuple[list[str], list[list[str]], str]:
    """Header fields, rows (file, points, triangles, seconds, peak, status) and the last line."""
    lines = stdout.splitlines()
    rows = []
    for line in lines[1:-1]:
        name, rest = line[:28].rstrip(), line[29:].split(None, 4)
        rows.append([name, *rest])
    return lines[0].split(None, 4), rows, lines[-1]


@pytest.fixture
def folder(tmp_path) -> Path:
    d = tmp_path / "scans"
    d.mkdir()
    write_ply_file(d / "ball.ply", vertex_array(sphere_cloud(300)[0]))
    write_ply_file(d / "ring.ply", vertex_array(torus_cloud(32, 12)[0]), text=True)
    (d / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                                   b"property float z\nend_header\n0 0 0\n")
    (d / "notes.txt").write_text("not a cloud, not meshed\n")
    return d


def test_batch_continues_past_a_bad_file_and_fails_at_the_end(tmp_path, folder):
    out = tmp_path / "meshes"
    proc = batch(folder, out)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr == (f"Error: {folder}/broken.ply: truncated data: element 'vertex': row 1: "
                           "early end-of-file\n")
    header, rows, last = summary(proc.stdout)
    assert header == ["file", "points", "triangles", "seconds", "peak MiB  status"]
    assert [r[0] for r in rows] == ["ball.ply", "broken.ply", "ring.ply"]  # every .ply, in name order
    assert last == "3 files: 2 meshed, 1 failed"
    by_name = {r[0]: r for r in rows}
    assert by_name["broken.ply"][1:] == ["-", "-", "-", "-", "failed (1)"]
    for name in ("ball", "ring"):
        row = by_name[f"{name}.ply"]
        report = json.loads((out / f"{name}.stats.json").read_text())
        mesh = plyfile.PlyData.read(str(out / f"{name}.ply"))
        assert row[5] == "ok"
        assert int(row[1]) == report["points"] == mesh["vertex"].count
        assert int(row[2]) == report["triangles"] == mesh["face"].count > 0
        assert float(row[3]) == pytest.approx(report["wall_time_s"], abs=0.006)
        assert float(row[4]) == pytest.approx(report["peak_memory_mb"], abs=0.06)
    # nothing for the bad file, no temporary files, the text file ignored
    assert sorted(os.listdir(out)) == ["ball.ply", "ball.stats.json", "ring.ply", "ring.stats.json"]


def test_batch_passes_options_and_succeeds(tmp_path, folder):
    (folder / "broken.ply").unlink()
    out = tmp_path / "meshes"
    proc = batch(folder, out, "--ascii", "--max-hole", "0")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert summary(proc.stdout)[2] == "2 files: 2 meshed, 0 failed"
    assert (out / "ball.ply").read_bytes().startswith(b"ply\nformat ascii 1.0\n")
    assert json.loads((out / "ring.stats.json").read_text())["holes_filled"] == 0


def test_batch_reports_the_memory_limit(tmp_path, folder):
    (folder / "broken.ply").unlink()
    (folder / "ring.ply").unlink()
    out = tmp_path / "meshes"
    # --slices fixes the slicing, so the limit only checks the peak; no Python process fits in 50 MB
    proc = batch(folder, out, "--slices", "1", "--memory-limit", "50MB")
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"Error: {out}/ball.ply: peak memory ")
    _, rows, last = summary(proc.stdout)
    assert rows[0][5] == "over memory limit" and rows[0][1] == "300"  # measured, and the mesh written
    assert (out / "ball.ply").is_file()
    assert last == "1 files: 0 meshed, 1 failed"


@pytest.mark.parametrize("args, message", [
    ([], "usage: batch_mesh.sh IN_DIR OUT_DIR [hybrid-mesh options...]\n"),
    (["{tmp}/none", "{tmp}/out"], "error: {tmp}/none: not a folder\n"),
    (["{tmp}", "{tmp}"], "error: {tmp}: the output folder must differ from the input folder\n"),
])
def test_batch_usage_errors(tmp_path, args, message):
    proc = batch(*[a.format(tmp=tmp_path) for a in args])
    assert proc.returncode == 2
    assert proc.stderr == message.format(tmp=tmp_path)
    assert proc.stdout == ""


def test_batch_on_a_folder_without_clouds(tmp_path):
    (tmp_path / "in").mkdir()
    proc = batch(tmp_path / "in", tmp_path / "out")
    assert proc.returncode == 1
    assert proc.stderr == f"error: {tmp_path}/in: no .ply, .las or .laz files\n"


def test_batch_on_the_shared_bunny_scans(tmp_path, shared_data):
    bunny = shared_data / "bunny"
    if not bunny.is_dir():
        pytest.skip("no bunny folder in the shared data")
    small = tmp_path / "bunny"
    small.mkdir()
    for name in ("bun_zipper_res3.ply", "bun_zipper_res4.ply"):  # the small ones: a quick run
        os.symlink(bunny / name, small / name)
    proc = batch(small, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    _, rows, last = summary(proc.stdout)
    assert [(r[0], r[1], r[5]) for r in rows] == [("bun_zipper_res3.ply", "1889", "ok"),
                                                  ("bun_zipper_res4.ply", "453", "ok")]
    assert all(int(r[2]) > 1.5 * int(r[1]) for r in rows)
    assert np.all([float(r[4]) > 0 for r in rows])


def test_batch_meshes_laz_tiles_with_the_options(tmp_path):
    laspy = pytest.importorskip("laspy")
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    x, y = np.meshgrid(np.arange(20.0), np.arange(20.0), indexing="ij")
    for k, name in enumerate(["b.laz", "a.LAS"]):
        las = laspy.LasData(laspy.LasHeader(point_format=1, version="1.2"))
        las.header.offsets, las.header.scales = np.array([600_000.0, 4_100_000.0, 0.0]), np.array([0.001] * 3)
        las.x, las.y = x.ravel() + 600_000 + 20 * k, y.ravel() + 4_100_000
        las.z = 0.1 * np.sin(x.ravel())
        las.classification = np.where(x.ravel() < 10, 2, 6).astype(np.uint8)
        las.write(str(tiles / name))
    out = tmp_path / "dtm"
    proc = batch(tiles, out, "--classes", "ground")
    assert proc.returncode == 0, proc.stderr
    _, rows, last = summary(proc.stdout)
    assert [r[0] for r in rows] == ["a.LAS", "b.laz"] and last == "2 files: 2 meshed, 0 failed"
    for stem in ("a", "b"):
        d = json.loads((out / f"{stem}.stats.json").read_text())
        assert (d["points"], d["points_filtered"]) == (400, 200)
        v = plyfile.PlyData.read(str(out / f"{stem}.ply"))["vertex"].data
        assert len(v) == 200 and (v["classification"] == 2).all()
