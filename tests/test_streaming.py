"""Streaming path: slice counts agree, seams are clean, output is incremental and atomic."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from helpers import plane_grid_cloud, sphere_cloud, torus_cloud, vertex_array, write_ply_file
from plyfile import PlyData

from hybrid_mesher import Settings
from hybrid_mesher import streaming
from hybrid_mesher.errors import ConfigError
from hybrid_mesher.streaming import estimate_spacing_streaming, mesh_file_streaming
from hybrid_mesher.io.chunked import PlyVertexSource
from hybrid_mesher.streaming import plan_slices_from_histogram, scan_bounds
from hybrid_mesher.topology import mesh_report


def _faces(path: Path) -> tuple[int, np.ndarray]:
    ply = PlyData.read(str(path))
    return len(ply["vertex"]), np.vstack(ply["face"]["vertex_indices"]).astype(np.int64)


@pytest.fixture(scope="module")
def torus_file(tmp_path_factory) -> Path:
    # a long torus, so slices along x cut it many times
    points, normals = torus_cloud(320, 24)
    points[:, 0] *= 4.0
    path = tmp_path_factory.mktemp("stream") / "torus.ply"
    return write_ply_file(path, vertex_array(points))


@pytest.mark.parametrize("n_slices", [1, 2, 3])
def test_slices_give_a_clean_mesh_like_one_slice(torus_file, tmp_path, n_slices):
    out = tmp_path / f"out{n_slices}.ply"
    stats = mesh_file_streaming(torus_file, out, Settings(), n_slices=n_slices)
    assert stats.slices == n_slices
    n, faces = _faces(out)
    report = mesh_report(faces, n)
    assert report.is_clean, report
    one = tmp_path / "one.ply"
    mesh_file_streaming(torus_file, one, Settings(), n_slices=1)
    n1, faces1 = _faces(one)
    ref = mesh_report(faces1, n1)
    assert report.edges_boundary <= 1.02 * ref.edges_boundary + 10
    assert abs(report.faces - ref.faces) <= 0.005 * ref.faces
    assert report.vertices_used >= ref.vertices_used - 2


def test_streamed_normals_stay_oriented_across_seams(torus_file, tmp_path):
    out = tmp_path / "out.ply"
    assert mesh_file_streaming(torus_file, out, Settings(), n_slices=3).slices == 3
    ply = PlyData.read(str(out))
    v = ply["vertex"]
    p = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    f = np.vstack(ply["face"]["vertex_indices"])
    a, b, c = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
    centre = (a + b + c) / 3
    ring = centre * [0.25, 1.0, 0.0]
    ring /= np.linalg.norm(ring, axis=1, keepdims=True)
    outward = centre * [0.25, 1.0, 1.0] - ring
    n = np.cross(b - a, c - a) * [0.25, 1.0, 1.0]
    # every face agrees with one orientation: all outward or all inward
    agree = (n * outward).sum(axis=1) > 0
    assert agree.all() or (~agree).all()


def test_spacing_estimate_from_a_sample_matches_full_cloud(tmp_path):
    points, _ = sphere_cloud(20000)
    path = write_ply_file(tmp_path / "s.ply", vertex_array(points))
    from hybrid_mesher.core import estimate_spacing

    full = estimate_spacing(points)
    sampled = estimate_spacing_streaming(PlyVertexSource(path), len(points), chunk_points=3000).spacing
    assert sampled == pytest.approx(full, rel=0.15)


def test_streamed_ball_estimate_is_the_in_core_one(tmp_path):
    """The streamed path measures the same sampled points with the same neighbours (collected
    chunk by chunk), so it chooses the same initial diameter as the in-core path."""
    from helpers import random_sphere_cloud

    from hybrid_mesher.spacing import estimate_spacing_profile

    points = random_sphere_cloud(30000, seed=4)[0].astype(np.float32).astype(np.float64)
    path = write_ply_file(tmp_path / "r.ply", vertex_array(points))
    streamed = estimate_spacing_streaming(PlyVertexSource(path), len(points), chunk_points=4000)
    in_core = estimate_spacing_profile(points)
    assert streamed == in_core
    assert streamed.diameter > 5 * streamed.spacing  # random sampling: a ball well above 2 spacings


def test_spacing_estimate_does_not_depend_on_the_row_order(tmp_path):
    # a Fibonacci lattice written in lattice order: every k-th row is a sample with a
    # spacing of its own (as scan lines are), so a strided subsample misjudges the density
    n = 60000
    t = np.arange(n) + 0.5
    z = 1.0 - 2.0 * t / n
    rho = np.sqrt(1.0 - z * z)
    phi = 2.0 * np.pi * t / ((1 + 5**0.5) / 2)
    points = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])
    from hybrid_mesher.core import estimate_spacing

    full = estimate_spacing(points)
    for order in (np.arange(n), np.random.default_rng(0).permutation(n)):
        path = write_ply_file(tmp_path / "lattice.ply", vertex_array(points[order]))
        streamed = estimate_spacing_streaming(PlyVertexSource(path), n, chunk_points=7000, sample=3000).spacing
        assert streamed == pytest.approx(full, rel=0.02)
        # the same points are sampled as in core: the same value, whatever the chunks
        assert streamed == estimate_spacing(points[order].astype(np.float32).astype(np.float64), sample=3000)


@pytest.mark.parametrize("with_normals", [True, False], ids=["normals", "no-normals"])
def test_output_grows_while_slices_are_written(torus_file, tmp_path, with_normals):
    out = tmp_path / "out.ply"
    src = torus_file
    if with_normals:
        points, normals = torus_cloud(320, 24)  # the torus of ``torus_file``, with its normals
        points[:, 0] *= 4.0
        src = write_ply_file(tmp_path.parent / f"{tmp_path.name}-torus.ply", vertex_array(points, normals))
    sizes = []

    def after_slice(i):
        temps = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        if with_normals:
            assert len(temps) == 1 and not out.exists()
            sizes.append(temps[0].stat().st_size)
        else:
            # the added normals are known at the end: the faces wait in the workspace
            assert temps == [] and not out.exists()
            spool = [p / "faces_out.bin" for p in tmp_path.iterdir() if p.name.startswith(".hybrid_mesher-slices-")]
            assert len(spool) == 1
            sizes.append(spool[0].stat().st_size)

    mesh_file_streaming(src, out, Settings(), n_slices=3, after_slice=after_slice)
    assert len(sizes) == 3
    assert all(b > a for a, b in zip(sizes, sizes[1:]))
    assert out.stat().st_size >= sizes[-1]


def test_interrupted_run_leaves_nothing_behind(torus_file, tmp_path):
    out = tmp_path / "out.ply"

    def interrupt(i):
        if i == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mesh_file_streaming(torus_file, out, Settings(), n_slices=4, after_slice=interrupt)
    assert sorted(os.listdir(tmp_path)) == []


def test_non_finite_points_are_not_written(tmp_path):
    points, _ = sphere_cloud(3000)
    points = points.copy()
    points[[10, 2000]] = np.nan
    path = write_ply_file(tmp_path / "s.ply", vertex_array(points))
    out = tmp_path / "o.ply"
    stats = mesh_file_streaming(path, out, Settings(), n_slices=2)
    n, faces = _faces(out)
    assert n == 2998 and stats.points_dropped == 2
    report = mesh_report(faces, n)
    assert report.is_clean and report.faces_bad_index == 0
    assert report.edges_boundary <= 12


def test_same_input_same_bytes(torus_file, tmp_path):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    mesh_file_streaming(torus_file, a, Settings(), n_slices=3)
    mesh_file_streaming(torus_file, b, Settings(), n_slices=3)
    assert a.read_bytes() == b.read_bytes()


class ShuffledExecutor:
    """Runs the slice tasks in this process, one at a time on a thread of its own, taking
    the next one at random among those submitted (as a cluster's workers finish in any
    order)."""

    def __init__(self, capacity: int, seed: int) -> None:
        import random
        import threading

        self.capacity, self.threads = capacity, 1
        self._random = random.Random(seed)
        self._pending: list = []
        self._ready = threading.Condition()
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._stop = False
        self.ran: list[str] = []

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        with self._ready:
            self._stop = True
            self._ready.notify()
        self._thread.join()

    def submit(self, fn, task):
        from concurrent.futures import Future

        future = Future()
        with self._ready:
            self._pending.append((fn, task, future))
            self._ready.notify()
        return future

    def _work(self) -> None:
        import time

        while True:
            with self._ready:
                while not self._pending and not self._stop:
                    self._ready.wait()
                if self._stop and not self._pending:
                    return
            time.sleep(0.02)  # let the driver submit what else is ready
            with self._ready:
                fn, task, future = self._pending.pop(self._random.randrange(len(self._pending)))
            self.ran.append(f"{fn.__name__}:{task.index}")
            try:
                future.set_result((fn(task), []))
            except BaseException as exc:  # handed to the driver, as a pool would
                future.set_exception(exc)


def test_any_executor_finishing_tasks_in_any_order_gives_the_same_bytes(torus_file, tmp_path):
    reference = tmp_path / "reference.ply"
    mesh_file_streaming(torus_file, reference, Settings(), n_slices=4)
    orders = []
    for seed in (1, 2, 3):
        shuffled = tmp_path / f"shuffled{seed}.ply"
        executor = ShuffledExecutor(capacity=3, seed=seed)
        stats = mesh_file_streaming(torus_file, shuffled, Settings(), n_slices=4, executor=executor)
        assert stats.workers == 3 and stats.slices == 4
        # the normals pass and the meshing pass, each of the four slices, all through the executor
        kinds = ("normals_task", "mesh_task")
        assert sorted(executor.ran) == sorted(f"{kind}:{i}" for kind in kinds for i in range(4))
        assert shuffled.read_bytes() == reference.read_bytes()
        orders.append([int(r.split(":")[1]) for r in executor.ran if r.startswith("mesh")])
    assert any(order != sorted(order) for order in orders), orders  # slices did finish out of order


class _InlineExecutor:
    """Keeps the tasks submitted; they run in the driver's own thread when it waits."""

    threads = 1

    def __init__(self) -> None:
        self.pending: list = []

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def submit(self, fn, task):
        from concurrent.futures import Future

        future = Future()
        self.pending.append((fn, task, future))
        return future


class InlineShuffledExecutor(_InlineExecutor):
    """Runs the slice tasks in the driver's own thread, only when the driver waits: a
    random share of those submitted, in a random order, and reports one finished task
    at a time, chosen at random (the scheduler's ``wait`` hook)."""

    def __init__(self, capacity: int, seed: int) -> None:
        import random

        super().__init__()
        self.capacity = capacity
        self._random = random.Random(seed)
        self._finished: list = []
        self.ran: list[str] = []

    def wait(self, futures):
        if not self._finished:
            self._random.shuffle(self.pending)
            k = self._random.randint(1, len(self.pending))
            run, self.pending = self.pending[:k], self.pending[k:]
            for fn, task, future in run:
                self.ran.append(f"{fn.__name__}:{task.index}")
                future.set_result((fn(task), []))
                self._finished.append(future)
        return {self._finished.pop(self._random.randrange(len(self._finished)))}


@pytest.mark.parametrize("with_normals", [False, True])
def test_inline_tasks_in_a_shuffled_order_give_the_process_pool_bytes(tmp_path, with_normals):
    points, normals = torus_cloud(320, 24)
    points[:, 0] *= 4.0
    path = write_ply_file(tmp_path / "torus.ply", vertex_array(points, normals if with_normals else None))
    reference = tmp_path / "pool.ply"
    stats = mesh_file_streaming(path, reference, Settings(), n_slices=4, workers=2)
    assert stats.workers == 2 and stats.slices == 4
    n, faces = _faces(reference)
    assert mesh_report(faces, n).is_clean
    orders = []
    for seed in (1, 2, 3):
        out = tmp_path / f"inline{seed}.ply"
        executor = InlineShuffledExecutor(capacity=4, seed=seed)
        mesh_file_streaming(path, out, Settings(), n_slices=4, executor=executor)
        assert out.read_bytes() == reference.read_bytes()
        meshed = [int(r.split(":")[1]) for r in executor.ran if r.startswith("mesh_task")]
        assert sorted(meshed) == list(range(4))
        # an odd slice never runs before both of its even neighbours
        for i in (1, 3):
            assert all(meshed.index(j) < meshed.index(i) for j in (i - 1, i + 1) if j < 4), meshed
        orders.append(executor.ran)
    # the order did change, and slices ran out of their order
    assert len({tuple(order) for order in orders}) > 1, orders
    assert any(order != sorted(order, key=lambda r: (r.startswith("mesh"), int(r.split(":")[1])))
               for order in orders), orders


def test_cores_are_two_overlaps_wide(torus_file, tmp_path):
    # more slices than fit: as many as can have cores of two overlap widths
    stats = mesh_file_streaming(torus_file, tmp_path / "o.ply", Settings(), n_slices=40)
    overlap = streaming.OVERLAP_DIAMETERS * stats.diameters[-1]
    bounds = scan_bounds(PlyVertexSource(torus_file))
    length = bounds.hi[0] - bounds.lo[0]
    assert stats.slices == int(length // (streaming.MIN_CORE_OVERLAPS * overlap)) >= 2
    n, faces = _faces(tmp_path / "o.ply")
    assert mesh_report(faces, n).is_clean


def test_plan_cores_have_the_smallest_width(tmp_path):
    rng = np.random.default_rng(3)
    p = rng.random((40_000, 3)) * [10, 1, 1]
    p[: 30_000, 0] = rng.normal(5.0, 0.3, 30_000).clip(0, 10)  # dense in the middle
    path = write_ply_file(tmp_path / "c.ply", vertex_array(p))
    bounds = scan_bounds(PlyVertexSource(path))
    overlap, width = 0.1, 0.5
    plan = plan_slices_from_histogram(bounds, n_slices=12, bytes_per_point=1, overlap=overlap, min_core=width)
    assert plan.n_slices == 12
    assert np.diff(plan.edges).min() >= width * (1 - 1e-9)
    # the balanced plan would cut the dense middle finer than that
    balanced = plan_slices_from_histogram(bounds, n_slices=12, bytes_per_point=1, overlap=overlap)
    assert np.diff(balanced.edges).min() < width
    # too short an axis for the count asked: the most that fit
    fewer = plan_slices_from_histogram(bounds, n_slices=40, bytes_per_point=1, overlap=overlap, min_core=width)
    assert fewer.n_slices == int((bounds.hi[0] - bounds.lo[0]) // width) == 19
    assert np.diff(fewer.edges).min() >= width * (1 - 1e-9)
    # from a memory limit: every slice, its core at least the width, fits
    limit = 26_000
    plan = plan_slices_from_histogram(bounds, memory_limit_bytes=limit, bytes_per_point=1, overlap=overlap,
                                      min_core=width)
    first, last = plan.slices_touching(p[:, 0])
    held = [np.count_nonzero((first <= i) & (i <= last)) for i in range(plan.n_slices)]
    assert max(held) <= 1.03 * limit and np.diff(plan.edges).min() >= width * (1 - 1e-9)
    # a memory limit below the narrowest slice's points
    with pytest.raises(ConfigError, match="too small: the narrowest slice"):
        plan_slices_from_histogram(bounds, memory_limit_bytes=20_000, bytes_per_point=1, overlap=overlap,
                                   min_core=width)


class _RoundExecutor(_InlineExecutor):
    """Runs the tasks in flight in rounds: whenever the driver waits, every task it has
    submitted by then runs. With room for every task at once, the number of rounds is
    the longest chain of tasks that depend on each other (the task graph's depth)."""

    capacity = 10**6

    def __init__(self) -> None:
        super().__init__()
        self.rounds: list[list[str]] = []

    def wait(self, futures):
        batch, self.pending = self.pending, []
        self.rounds.append([f"{fn.__name__}:{task.index}" for fn, task, _ in batch])
        for fn, task, future in batch:
            future.set_result((fn(task), []))
        return set(futures)


@pytest.fixture(scope="module")
def strip_file(tmp_path_factory) -> Path:
    # a long strip (normals estimated): cores of two overlaps fit 64 times along x
    points, _ = plane_grid_cloud(640, 4)
    return write_ply_file(tmp_path_factory.mktemp("strip") / "strip.ply", vertex_array(points))


def test_estimated_normals_task_graph_depth_does_not_grow_with_the_slices(strip_file, tmp_path):
    settings = Settings(diameter=1.5, max_diameter=1.5)
    depths = {}
    for n_slices in (4, 16, 64):
        executor = _RoundExecutor()
        out = tmp_path / f"s{n_slices}.ply"
        stats = mesh_file_streaming(strip_file, out, settings, n_slices=n_slices, executor=executor)
        assert stats.slices == n_slices
        depths[n_slices] = len(executor.rounds)
        # every slice's normals at once, then the even slices, then the odd ones
        assert sorted(executor.rounds[0]) == sorted(f"normals_task:{i}" for i in range(n_slices))
        assert sorted(executor.rounds[1]) == sorted(f"mesh_task:{i}" for i in range(0, n_slices, 2))
        assert sorted(executor.rounds[2]) == sorted(f"mesh_task:{i}" for i in range(1, n_slices, 2))
        n, faces = _faces(out)
        report = mesh_report(faces, n)
        assert report.is_clean and stats.points_used == n
    assert depths == {4: 3, 16: 3, 64: 3}


@pytest.mark.parametrize("orient", ["up", "outward"])
def test_an_odd_slice_continues_its_neighbours_orientation_through_its_core(tmp_path, orient):
    # a wall along the slicing axis that the odd slice oriented the other way round from
    # both even neighbours: not only the bands it shares with them, its whole core turns,
    # so the wall keeps one side across both seams (a sign change would crack it open)
    from hybrid_mesher.streaming import SlicePlan
    from hybrid_mesher.streaming.tasks import NormalsMode, SliceTask, start_from_neighbours
    from hybrid_mesher.streaming.workspace import Seam, Workspace

    plan = SlicePlan(axis=0, edges=np.array([0.0, 4.0, 8.0, 12.0]), overlap=1.0)
    x, z = np.meshgrid(np.arange(3.0, 9.0001, 0.05), np.arange(0.0, 1.0, 0.05), indexing="ij")
    pts = np.column_stack([x.ravel(), np.zeros(x.size), z.ravel()])
    rows = np.arange(len(pts), dtype=np.int64)
    for j in (0, 2):
        lo, hi = plan.extended_range(j)
        shared = (pts[:, 0] >= lo) & (pts[:, 0] <= hi)
        Workspace(tmp_path).save_seam(
            j, 1, Seam(np.zeros((0, 3), np.int64), rows[shared], np.tile([0.0, 1.0, 0.0], (int(shared.sum()), 1)))
        )
    task = SliceTask(1, plan, None, Workspace(tmp_path), Settings(orient=orient), NormalsMode.SPOOL)
    nrm = np.tile([0.0, -1.0, 0.0], (len(pts), 1))
    initial = start_from_neighbours(task, rows, pts, nrm, [0, 2])
    assert len(initial) == 0
    assert np.all(nrm[:, 1] == 1.0)
