"""Slices meshed in worker processes: same bytes as in one process, clean seams, shared memory budget, clean stops."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from helpers import sphere_cloud, torus_cloud, vertex_array, write_ply_file
from plyfile import PlyData

from hybrid_mesher import Settings
from hybrid_mesher import streaming
from hybrid_mesher.errors import OutputError, ReconstructionError
from hybrid_mesher.io.chunked import PlyVertexSource
from hybrid_mesher.streaming import bucket_points, load_slice, plan_run, plan_slices_from_histogram, scan_bounds
from hybrid_mesher.streaming import driver, orientation, workspace
from hybrid_mesher.streaming.tasks import NormalsMode, SliceTask, normals_task
from hybrid_mesher.streaming import mesh_file_streaming
from hybrid_mesher.topology import mesh_report

pytestmark = pytest.mark.slow

_MIB = 2**20


def capsule_cloud(spacing: float = 0.06, radius: float = 1.0, length: float = 8.0, jitter: float = 0.0):
    """A closed capsule along z (cylinder plus two hemispherical caps), evenly sampled.

    Returns
    -------
    points, normals : (n, 3) float64
        Points (moved by up to ``jitter`` along their normals) and outward unit normals.
    """
    n_theta, n_z = int(round(2 * np.pi * radius / spacing)), int(round(length / spacing))
    i, j = np.meshgrid(np.arange(n_theta), np.arange(n_z), indexing="ij")
    theta = (2 * np.pi * (i + 0.5 * (j % 2)) / n_theta).ravel()
    z = (j.ravel() + 0.5) * length / n_z - length / 2
    side = np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    n_cap = int(round(2 * np.pi * radius**2 / spacing**2))
    k = np.arange(n_cap) + 0.5
    cz = k / n_cap
    phi = 2 * np.pi * k / ((1 + 5**0.5) / 2)
    cap = np.column_stack([np.sqrt(1 - cz * cz) * np.cos(phi), np.sqrt(1 - cz * cz) * np.sin(phi), cz])
    normals = np.vstack([side, cap, cap * [1, 1, -1]])
    points = normals * radius
    points[: len(side), 2] = z
    points[len(side):len(side) + n_cap, 2] += length / 2
    points[len(side) + n_cap:, 2] -= length / 2
    if jitter:
        points = points + normals * np.random.default_rng(0).uniform(-jitter, jitter, (len(points), 1))
    return points, normals


def _faces(path: Path) -> tuple[int, np.ndarray]:
    ply = PlyData.read(str(path))
    return len(ply["vertex"]), np.vstack(ply["face"]["vertex_indices"]).astype(np.int64)


def _outward(path: Path, points: np.ndarray, normals: np.ndarray) -> float:
    """Fraction of faces whose winding agrees with the true outward normals of their corners."""
    _, f = _faces(path)
    a, b, c = points[f[:, 0]], points[f[:, 1]], points[f[:, 2]]
    return float(np.mean(np.einsum("ij,ij->i", np.cross(b - a, c - a), normals[f].sum(axis=1)) > 0))


def _workers_alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                alive.append(pid)
        except psutil.NoSuchProcess:
            pass
    return alive


def _pool_children() -> set[int]:
    """This process's children except multiprocessing's long-lived resource tracker."""
    out = set()
    for c in psutil.Process().children(recursive=True):
        try:
            if not any("resource_tracker" in part for part in c.cmdline()):
                out.add(c.pid)
        except psutil.Error:
            pass
    return out


def tall_sphere(n: int = 20000):
    """A sphere stretched by 15 % along z: cut across z, its bottom slice's highest points are on
    the cut and their outward normals point down, so that slice cannot be oriented by itself."""
    points, normals = sphere_cloud(n)
    return points * [1.0, 1.0, 1.15], normals


# the sphere: 3 slices along z; a torus of tube radius 0.5 around a ring of radius 3: 3 slices
# along x, the middle one with two separate arcs
CLOUDS = {
    "sphere": tall_sphere,
    "torus": lambda: torus_cloud(290, 48, major=3.0, minor=0.5),
}


def _torus_job(tmp_path: Path, with_normals: bool = False) -> tuple[Path, Path]:
    """The small torus as a PLY file in a folder of its own, and an empty output folder
    (which must stay empty after a failed or interrupted run)."""
    points, normals = torus_cloud(290, 48, major=3.0, minor=0.5)
    rows = vertex_array(points, normals) if with_normals else vertex_array(points)
    src = write_ply_file(Path(tempfile.mkdtemp(dir=tmp_path)) / "t.ply", rows)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    return src, out_dir


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each cloud, with and without normals in the file, meshed in 1 slice and in 3 slices by 1, 2 (and 3) workers."""
    folder = tmp_path_factory.mktemp("workers")
    out = {}
    for name, make in CLOUDS.items():
        points, normals = make()
        for with_normals in (False, True):
            key = (name, with_normals)
            path = write_ply_file(folder / f"{name}_{with_normals}.ply", vertex_array(points, normals if with_normals else None))
            meshes: dict = {"input": path}
            for n_slices, workers in [(1, 1), (3, 1), (3, 2)] + ([(3, 3)] if key == ("torus", False) else []):
                mesh = folder / f"{name}_{with_normals}_{n_slices}_{workers}.ply"
                stats = mesh_file_streaming(path, mesh, Settings(), n_slices=n_slices, workers=workers)
                meshes[n_slices, workers] = (mesh, stats)
            out[key] = (points, normals, meshes)
    return out


@pytest.mark.parametrize("with_normals", [False, True], ids=["estimated", "file-normals"])
@pytest.mark.parametrize("name", list(CLOUDS))
def test_workers_write_the_same_bytes(runs, name, with_normals):
    _, _, meshes = runs[name, with_normals]
    reference, stats = meshes[3, 1]
    assert stats.slices == 3 and stats.workers == 1
    pooled = [(key[1], *meshes[key]) for key in meshes if key != "input" and key[0] == 3 and key[1] > 1]
    assert pooled
    for workers, mesh, stats in pooled:
        assert stats.workers == workers
        assert mesh.read_bytes() == reference.read_bytes(), f"{workers} workers"


@pytest.mark.parametrize("with_normals", [False, True], ids=["estimated", "file-normals"])
@pytest.mark.parametrize("name", list(CLOUDS))
def test_sliced_closed_surfaces_are_watertight_and_outward(runs, name, with_normals):
    points, normals, meshes = runs[name, with_normals]
    n, faces = _faces(meshes[1, 1][0])
    one = mesh_report(faces, n)
    n, faces = _faces(meshes[3, 1][0])
    report = mesh_report(faces, n)
    # manifold, consistently oriented, no duplicate or degenerate face
    assert report.is_clean, report
    # no cracks at the seams: as closed as the one-slice mesh, with as many faces and points
    assert one.edges_boundary == 0
    assert report.edges_boundary <= one.edges_boundary + 6
    assert abs(report.faces - one.faces) <= 0.001 * one.faces
    assert report.vertices_used >= one.vertices_used - 2
    assert _outward(meshes[3, 1][0], points, normals) == 1.0


def test_faces_appended_in_chunks_give_the_same_bytes(runs, tmp_path, monkeypatch):
    _, _, meshes = runs["torus", False]
    monkeypatch.setattr(driver, "FACE_CHUNK", 1000)  # some 9000 faces per slice
    monkeypatch.setattr(workspace, "FACE_CHUNK", 1000)  # (and read back from the spool)
    out = tmp_path / "o.ply"
    mesh_file_streaming(meshes["input"], out, Settings(), n_slices=3)
    assert out.read_bytes() == meshes[3, 1][0].read_bytes()


def test_estimated_normals_replace_the_file_normals(tmp_path):
    points, normals = tall_sphere()
    path = write_ply_file(tmp_path / "s.ply", vertex_array(points, -normals))  # the file's normals face in
    out = tmp_path / "o.ply"
    stats = mesh_file_streaming(path, out, Settings(normals="estimate"), n_slices=3, workers=2)
    assert stats.slices == 3
    n, faces = _faces(out)
    report = mesh_report(faces, n)
    assert report.is_clean and report.edges_boundary == 0, report
    assert _outward(out, points, normals) == 1.0


def test_estimated_orientation_agrees_across_slices(tmp_path):
    """Slices oriented each on its own agree with each other and face out once the
    driver has turned their pieces.

    A capsule standing along z is cut across its height: the highest points of a slab of
    its side lie on the cut, with normals across the axis, so a slab cannot tell out from
    in by itself; the seams' votes carry the orientation from slab to slab, and the
    whole is turned by its top.
    """
    points, normals = capsule_cloud(jitter=0.01)
    path = write_ply_file(tmp_path / "capsule.ply", vertex_array(points))
    source = PlyVertexSource(path)
    bounds = scan_bounds(source)
    overlap = 0.4
    plan = plan_slices_from_histogram(bounds, n_slices=8, bytes_per_point=1, overlap=overlap, min_core=2 * overlap)
    assert plan.axis == 2 and plan.n_slices == 8
    # the rule the driver decides once for the whole (closed) cloud and gives every slice
    settings = Settings(diameter=0.12, orient="outward")
    files = bucket_points(source, plan, tmp_path)
    tasks = [SliceTask(i, plan, files[i], workspace.Workspace(tmp_path), settings, NormalsMode.SPOOL)
             for i in range(plan.n_slices)]
    results = [normals_task(task) for task in reversed(tasks)][::-1]  # in any order
    votes = {
        i: orientation.seam_votes(results[i].bands[i + 1], results[i + 1].bands[i])
        for i in range(plan.n_slices - 1)
    }
    tops = {i: r.top for i, r in enumerate(results)}
    flips = orientation.resolve_orientation([r.n_pieces for r in results], votes, tops, 17)
    # once every piece is turned, neighbours agree on the points they share
    for i in range(plan.n_slices - 1):
        (ra, pa, na), (rb, pb, nb) = results[i].bands[i + 1], results[i + 1].bands[i]
        _, ia, ib = np.intersect1d(ra, rb, return_indices=True)
        turned_a = na[ia] * flips[i][pa[ia]][:, None]
        turned_b = nb[ib] * flips[i + 1][pb[ib]][:, None]
        agree = np.einsum("ij,ij->i", turned_a, turned_b) > 0
        assert len(ia) > 100 and agree.mean() > 0.99, f"seam {i}: {agree.mean():.3f} agree"
    for i, f in enumerate(files):
        rows = load_slice(f).global_index
        nrm = np.load(tmp_path / f"normals_{i:05d}.npy") * flips[i][np.load(tmp_path / f"pieces_{i:05d}.npy")][:, None]
        outward = np.einsum("ij,ij->i", nrm, normals[rows]) > 0
        assert outward.mean() > 0.995, f"slice {i}: {outward.mean():.3f} of the normals face out"


def test_tall_capsule_in_many_slices_faces_out(tmp_path):
    # with each slice's normals oriented on its own, a quarter of these faces come out inward
    # (two of the six slabs) and the seams to them crack open
    points, normals = capsule_cloud(jitter=0.01)
    path = write_ply_file(tmp_path / "capsule.ply", vertex_array(points))
    settings = Settings(diameter=0.12, max_diameter=0.12)  # one pass: a narrow overlap, many slices
    out = tmp_path / "out.ply"
    stats = mesh_file_streaming(path, out, settings, n_slices=6, workers=2)
    assert stats.slices == 6
    n, faces = _faces(out)
    report = mesh_report(faces, n)
    assert report.is_clean, report
    assert report.edges_boundary <= 6
    assert _outward(out, points, normals) == 1.0
    one = tmp_path / "one.ply"
    mesh_file_streaming(path, one, settings, n_slices=6, workers=1)
    assert one.read_bytes() == out.read_bytes()


def test_peak_memory_counts_the_workers(tmp_path, monkeypatch):
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    path = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    monitors = []

    class Recording(driver.PeakMemoryMonitor):
        def __enter__(self):
            monitors.append(self)
            return super().__enter__()

    monkeypatch.setattr(driver, "PeakMemoryMonitor", Recording)
    stats = mesh_file_streaming(path, tmp_path / "o.ply", Settings(), n_slices=3, workers=2)
    (monitor,) = monitors
    own = psutil.Process().memory_info().rss
    # two worker processes, each with its own interpreter, numpy, scipy and kernels, were sampled
    assert monitor.sampled_peak_bytes >= own + 2 * 100 * _MIB
    assert stats.peak_memory_mb * _MIB >= monitor.sampled_peak_bytes
    assert stats.workers == 2


def test_memory_limit_is_shared_by_the_workers(tmp_path):
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    path = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    bounds = scan_bounds(PlyVertexSource(path))
    overlap = 0.2
    limit = streaming.BASELINE_BYTES + 2 * streaming.WORKER_BASELINE_BYTES + 2 * 6000 * streaming.BYTES_PER_POINT
    plan2, workers2 = plan_run(bounds, overlap, None, limit, 2)
    plan1, workers1 = plan_run(bounds, overlap, None, limit, 1)
    assert workers2 == 2 and workers1 == 1
    # two slices at a time get half the room each: more, smaller slices
    assert plan2.n_slices > plan1.n_slices
    first, last = plan2.slices_touching(points[:, plan2.axis])
    held = [np.count_nonzero((first <= i) & (i <= last)) for i in range(plan2.n_slices)]
    assert max(held) <= 1.05 * 6000
    # no room for a second worker's baseline: one process meshes the slices
    small = streaming.BASELINE_BYTES + streaming.WORKER_BASELINE_BYTES
    assert plan_run(bounds, overlap, None, small, 2)[1] == 1


def test_workers_with_room_for_the_whole_cloud_still_get_a_slice_each_round(tmp_path):
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    path = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    bounds = scan_bounds(PlyVertexSource(path))
    overlap = 0.2
    roomy = streaming.WORKER_BASELINE_BYTES + 100 * len(points) * streaming.BYTES_PER_POINT
    # one slice would fit a worker; three workers need six slices (three even, three odd)
    assert plan_run(bounds, overlap, None, 0, 1, roomy)[0].n_slices == 1
    assert plan_run(bounds, overlap, None, 0, 1, roomy, min_slices=6)[0].n_slices == 6
    # a cloud too short for that many cores of two overlaps gets as many as fit
    short = plan_run(bounds, overlap, None, 0, 1, roomy, min_slices=1000)[0]
    assert short.n_slices == int((bounds.hi[short.axis] - bounds.lo[short.axis]) // (2 * overlap))
    # a given slice count is kept
    assert plan_run(bounds, overlap, 3, 0, 1, roomy, min_slices=6)[0].n_slices == 3


def test_interrupt_stops_the_workers_and_leaves_nothing(tmp_path):
    src, out_dir = _torus_job(tmp_path)
    before = _pool_children()
    seen = set()

    def interrupt(i):
        seen.update(_pool_children() - before)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mesh_file_streaming(src, out_dir / "o.ply", Settings(), n_slices=3, workers=2, after_slice=interrupt)
    assert len(seen) == 2
    assert _workers_alive(seen) == []
    assert os.listdir(out_dir) == []


def test_worker_error_is_raised_and_cleans_up(tmp_path):
    src, out_dir = _torus_job(tmp_path, with_normals=True)
    seen = set()

    def damage(i):
        # slice 2 (even) is meshed; slice 1 (odd) needs it and has not started yet
        seen.update(_pool_children())
        (work,) = [p for p in out_dir.iterdir() if p.is_dir()]
        with open(work / "slice_00001.bin", "r+b") as f:
            f.truncate(100)

    with pytest.raises(OutputError, match=r"slice_00001\.bin: slice file holds \d+ records, expected \d+"):
        mesh_file_streaming(src, out_dir / "o.ply", Settings(), n_slices=3, workers=2, after_slice=damage)
    assert _workers_alive(seen) == []
    assert os.listdir(out_dir) == []


def test_killed_worker_fails_the_run_in_one_line(tmp_path):
    src, out_dir = _torus_job(tmp_path, with_normals=True)
    seen = set()

    def kill(i):
        # as the out-of-memory killer would: slice 1 still needs a worker
        seen.update(_pool_children())
        os.kill(min(seen), signal.SIGKILL)

    with pytest.raises(ReconstructionError) as e:
        mesh_file_streaming(src, out_dir / "o.ply", Settings(), n_slices=3, workers=2, after_slice=kill)
    assert str(e.value) == f"{src}: a worker process meshing a slice died (killed, or out of memory)"
    assert _workers_alive(seen) == []
    assert os.listdir(out_dir) == []


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hybrid_mesher", *args], stderr=subprocess.PIPE, text=True, **kwargs)


def test_cli_workers_option(tmp_path):
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    src = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"o{workers}.ply"
        p = _cli(str(src), "-o", str(out), "--slices", "3", "--workers", workers, "-v")
        err = p.communicate(timeout=300)[1]
        assert p.returncode == 0, err
        assert "3 slices along x, overlap" in err and f", {workers} worker process" in err
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    p = _cli(str(src), "-o", str(tmp_path / "x.ply"), "--workers", "0")
    err = p.communicate(timeout=60)[1]
    assert p.returncode == 2 and "--workers" in err


def test_ctrl_c_on_the_process_group(tmp_path):
    points, _ = torus_cloud(290, 48, major=3.0, minor=0.5)
    src = write_ply_file(tmp_path / "t.ply", vertex_array(points))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    # its own session: the signal goes to the command and its workers, as Ctrl-C in a terminal does
    p = _cli(str(src), "-o", str(out_dir / "o.ply"), "--slices", "3", "--workers", "2", start_new_session=True)
    deadline = time.monotonic() + 120
    while not any(f.name.endswith(".tmp") for f in out_dir.iterdir()) and p.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    group = [c.pid for c in psutil.Process(p.pid).children(recursive=True)] if p.poll() is None else []
    if p.poll() is not None:
        pytest.skip("the run ended before it could be interrupted")
    os.killpg(p.pid, signal.SIGINT)
    err = p.communicate(timeout=120)[1]
    if p.returncode == 0:
        pytest.skip("the run ended before the signal arrived")
    assert p.returncode == 130, err
    assert err.strip().splitlines()[-1] == f"Error: {src}: interrupted (SIGINT)"
    assert "Traceback" not in err
    deadline = time.monotonic() + 10
    while _workers_alive(group) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _workers_alive(group) == []
    assert os.listdir(out_dir) == []
