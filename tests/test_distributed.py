"""Slice tasks on a Dask cluster: real LocalClusters of worker processes on the loopback interface.

Every run is compared byte for byte with the in-process run of the same slicing. One
cluster is shared by the library-level tests (reached through its scheduler address, as
``--scheduler`` reaches a remote one); the command-line tests start their own with
``--cluster local:2`` and check that nothing of it is left afterwards.
"""

from __future__ import annotations

import functools
import os
import re
import signal
import sys
import uuid
from pathlib import Path

import numpy as np
import psutil
import pytest
from click.testing import CliRunner

from helpers import torus_cloud, vertex_array, write_ply_file
from hybrid_mesher import cli
from hybrid_mesher.streaming import driver as streaming_driver
from hybrid_mesher.config import Settings
from hybrid_mesher.distributed import DaskSliceExecutor, threads_per_task
from hybrid_mesher.errors import OutputError
from hybrid_mesher.streaming import mesh_file_streaming

try:
    import cloudpickle
    import distributed
except ImportError:
    distributed = None
else:
    # the task wrappers below travel to the workers by value (the workers do not import tests)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])

needs_dask = pytest.mark.skipif(distributed is None, reason="needs dask.distributed (the dask extra)")

N_SLICES = 4


@pytest.fixture(scope="module")
def long_torus(tmp_path_factory) -> Path:
    """A torus stretched along x, without normals (they are estimated)."""
    points, _ = torus_cloud(320, 24)
    points[:, 0] *= 4.0
    return write_ply_file(tmp_path_factory.mktemp("dask") / "long.ply", vertex_array(points))


@pytest.fixture(scope="module")
def wide_torus(tmp_path_factory) -> Path:
    """A torus of major radius 4 with its true normals."""
    points, normals = torus_cloud(400, 16, major=4.0)
    return write_ply_file(tmp_path_factory.mktemp("dask") / "wide.ply", vertex_array(points, normals))


@pytest.fixture(scope="module")
def reference(tmp_path_factory, long_torus, wide_torus) -> dict[str, bytes]:
    """The in-process runs (one process, no executor of its own)."""
    out = {}
    folder = tmp_path_factory.mktemp("reference")
    for name, path in (("long", long_torus), ("wide", wide_torus)):
        stats = mesh_file_streaming(path, folder / f"{name}.ply", Settings(), n_slices=N_SLICES, workers=1)
        assert stats.slices == N_SLICES
        out[name] = (folder / f"{name}.ply").read_bytes()
    return out


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
        silence_logs=50,
    ) as c:
        yield c


def _traced(fn, task, *, log_dir: str, kill: tuple[str, int] | None = None):
    """Run a slice task, leaving one file per attempt that names the worker's pid; the
    first attempt of the task ``kill`` names (function, slice) kills its own worker with
    SIGKILL once the task's files are written, before its result is returned."""
    result = fn(task)
    name = f"{fn.__name__}-{task.index}"
    first = not any(p.startswith(name + "-") for p in os.listdir(log_dir))
    with open(os.path.join(log_dir, f"{name}-{os.getpid()}-{uuid.uuid4().hex}"), "w"):
        pass
    if kill == (fn.__name__, task.index) and first:
        os.kill(os.getpid(), signal.SIGKILL)
    return result


def _truncating(fn, task, *, log_dir: str, target: int):
    """Record the attempt; the mesh task of slice ``target`` finds its slice file cut short."""
    with open(os.path.join(log_dir, f"{fn.__name__}-{task.index}-{os.getpid()}-{uuid.uuid4().hex}"), "w"):
        pass
    if fn.__name__ == "mesh_task" and task.index == target:
        with open(task.file.path, "r+b") as f:
            f.truncate(os.path.getsize(task.file.path) // 2)
    return fn(task)


class Wrapped:
    """A DaskSliceExecutor whose tasks run through ``wrapper(fn, task)`` (for the tests)."""

    def __init__(self, inner: DaskSliceExecutor, wrapper) -> None:
        self.inner, self.wrapper = inner, wrapper

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __enter__(self):
        self.inner.__enter__()
        return self

    def __exit__(self, *exc):
        return self.inner.__exit__(*exc)

    def submit(self, fn, task):
        return self.inner.submit(functools.partial(self.wrapper, fn), task)


def _attempts(log_dir: Path) -> dict[str, list[int]]:
    """``"function-slice" -> [pid of each attempt]``."""
    out: dict[str, list[int]] = {}
    for p in log_dir.iterdir():
        fn, i, pid, _ = p.name.rsplit("-", 3)
        out.setdefault(f"{fn}-{i}", []).append(int(pid))
    return out


def _workspaces(folder: Path) -> list[Path]:
    return sorted(folder.glob(".hybrid_mesher-slices-*"))


@needs_dask
def test_tasks_run_in_the_workers_and_give_the_in_process_bytes(cluster, wide_torus, reference, tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    inner = DaskSliceExecutor(cluster.scheduler_address)
    executor = Wrapped(inner, functools.partial(_traced, log_dir=str(log)))
    out = tmp_path / "wide.ply"
    stats = mesh_file_streaming(wide_torus, out, Settings(), n_slices=N_SLICES, executor=executor,
                                workspace=tmp_path)
    assert stats.slices == N_SLICES and stats.workers == 2
    # the two workers share this machine's cores, as the two processes of --workers 2 do
    assert inner.threads == max(1, (os.cpu_count() or 1) // 2)
    assert out.read_bytes() == reference["wide"]
    attempts = _attempts(log)
    # given normals: one mesh task per slice, each run once, in the worker processes
    assert sorted(attempts) == [f"mesh_task-{i}" for i in range(N_SLICES)]
    assert all(len(runs) == 1 for runs in attempts.values())
    pids = {pid for runs in attempts.values() for pid in runs}
    assert os.getpid() not in pids and pids <= set(inner.worker_pids.values())
    assert _workspaces(tmp_path) == []


@needs_dask
def test_without_a_slice_count_every_worker_gets_a_slice_in_each_round(cluster, wide_torus, reference, tmp_path):
    # the workers' memory would hold the whole torus: two workers get four slices (two even,
    # two odd), the plan of --slices 4, and so its bytes
    out = tmp_path / "wide.ply"
    stats = mesh_file_streaming(wide_torus, out, Settings(), executor=DaskSliceExecutor(cluster.scheduler_address),
                                workspace=tmp_path)
    assert stats.slices == 2 * 2 == N_SLICES
    assert out.read_bytes() == reference["wide"]


def test_a_task_gets_its_share_of_the_cores_of_its_machine():
    two_here = {f"tcp://10.0.0.1:{port}": {"host": "10.0.0.1", "nthreads": 1} for port in (1, 2)}
    assert threads_per_task(two_here, {"tcp://10.0.0.1:1": 8, "tcp://10.0.0.1:2": 8}) == 4
    # the smallest share over the machines; never less than one thread
    other = {"tcp://10.0.0.2:1": {"host": "10.0.0.2", "nthreads": 2}}
    assert threads_per_task({**two_here, **other}, {"tcp://10.0.0.1:1": 8, "tcp://10.0.0.1:2": 8,
                                                     "tcp://10.0.0.2:1": 2}) == 1
    assert threads_per_task(two_here, {"tcp://10.0.0.1:1": 1, "tcp://10.0.0.1:2": None}) == 1


@needs_dask
def test_a_worker_killed_mid_task_is_replaced_and_the_bytes_stay_the_same(cluster, long_torus, reference, tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    # the even slice 2's mesh task: its files are written, its worker dies before it returns
    executor = Wrapped(
        DaskSliceExecutor(cluster.scheduler_address),
        functools.partial(_traced, log_dir=str(log), kill=("mesh_task", 2)),
    )
    out = tmp_path / "long.ply"
    mesh_file_streaming(long_torus, out, Settings(), n_slices=N_SLICES, executor=executor, workspace=tmp_path)
    assert out.read_bytes() == reference["long"]
    attempts = _attempts(log)
    assert len(attempts["mesh_task-2"]) == 2  # killed once, run again by the scheduler
    assert len(set(attempts["mesh_task-2"])) == 2  # by another worker process
    assert all(len(runs) == 1 for key, runs in attempts.items() if key != "mesh_task-2")
    assert _workspaces(tmp_path) == []


@needs_dask
def test_a_truncated_slice_file_fails_once_without_a_retry(cluster, wide_torus, tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    executor = Wrapped(
        DaskSliceExecutor(cluster.scheduler_address), functools.partial(_truncating, log_dir=str(log), target=1)
    )
    out = tmp_path / "wide.ply"
    with pytest.raises(OutputError, match=r"slice_00001\.bin: slice file holds \d+ records, expected \d+$"):
        mesh_file_streaming(wide_torus, out, Settings(), n_slices=N_SLICES, executor=executor, workspace=tmp_path)
    assert len(_attempts(log)["mesh_task-1"]) == 1  # an error of the task: not run again
    assert not out.exists() and _workspaces(tmp_path) == []


def _children() -> set[int]:
    """Processes this one started (but Python's own resource tracker, which lives as long)."""
    return {
        p.pid for p in psutil.Process().children(recursive=True)
        if "multiprocessing.resource_tracker" not in " ".join(p.cmdline())
    }


@needs_dask
def test_workers_of_another_version_are_refused_before_the_run(cluster, wide_torus, tmp_path, monkeypatch):
    import hybrid_mesher
    from hybrid_mesher import distributed as dask_module

    monkeypatch.setattr(dask_module, "__version__", "0.0.0-driver")
    out = tmp_path / "wide.ply"
    with pytest.raises(OutputError) as info:
        mesh_file_streaming(wide_torus, out, Settings(), n_slices=N_SLICES,
                            executor=DaskSliceExecutor(cluster.scheduler_address), workspace=tmp_path)
    assert re.fullmatch(
        rf"{re.escape(str(tmp_path))}: Dask worker tcp://127\.0\.0\.1:\d+ runs hybrid_mesher "
        rf"{re.escape(hybrid_mesher.__version__)}, the driver 0\.0\.0-driver", str(info.value),
    ), str(info.value)
    assert not out.exists() and _workspaces(tmp_path) == []


@needs_dask
@pytest.mark.parametrize("cloud", ["long", "wide"])  # estimated normals, given normals
def test_cli_cluster_gives_the_in_process_bytes_and_leaves_nothing(cloud, long_torus, wide_torus, reference,
                                                                    tmp_path):
    before = _children()
    out = tmp_path / f"{cloud}.ply"
    path = long_torus if cloud == "long" else wide_torus
    result = CliRunner().invoke(
        cli.main, [str(path), "-o", str(out), "--slices", str(N_SLICES), "--cluster", "local:2", "-q"]
    )
    assert result.exit_code == 0, result.output
    assert out.read_bytes() == reference[cloud]
    assert _children() <= before and _workspaces(tmp_path) == []


@needs_dask
def test_cli_truncated_slice_file_is_one_line_and_leaves_nothing(wide_torus, tmp_path, monkeypatch):
    bucket = streaming_driver.bucket_points

    def cut_short(*args, **kwargs):
        files = bucket(*args, **kwargs)
        with open(files[2].path, "r+b") as f:
            f.truncate(files[2].n_points // 2)
        return files

    monkeypatch.setattr(streaming_driver, "bucket_points", cut_short)
    before = _children()
    out = tmp_path / "wide.ply"
    result = CliRunner().invoke(
        cli.main, [str(wide_torus), "-o", str(out), "--slices", str(N_SLICES), "--cluster", "local:2",
                   "--workspace", str(tmp_path)],
    )
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert re.fullmatch(
        rf"Error: {re.escape(str(tmp_path))}/\.hybrid_mesher-slices-\w+/slice_00002\.bin: "
        r"slice file holds \d+ records, expected \d+", lines[0],
    ), lines
    assert not out.exists() and _workspaces(tmp_path) == []
    assert _children() <= before


@needs_dask
def test_cli_unreachable_scheduler_is_one_line(wide_torus, tmp_path):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "o.ply"
    result = CliRunner().invoke(
        cli.main, [str(wide_torus), "-o", str(out), "--scheduler", f"tcp://127.0.0.1:{port}"],
    )
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: tcp://127.0.0.1:{port}: cannot reach the Dask scheduler: no answer within 10 s"
    ], result.output
    assert not out.exists()


@pytest.mark.parametrize("option", [["--cluster", "local:2"], ["--scheduler", "tcp://127.0.0.1:8786"]])
def test_without_dask_the_options_say_what_to_install(wide_torus, tmp_path, monkeypatch, option):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed: ImportError
    out = tmp_path / "o.ply"
    result = CliRunner().invoke(cli.main, [str(wide_torus), "-o", str(out), *option])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: {option[0]} needs dask.distributed: pip install 'hybrid-mesher[dask]'"
    ]
    assert not out.exists() and _workspaces(tmp_path) == []


@pytest.mark.parametrize("value", ["local", "local:0", "local:x", "remote:2"])
def test_bad_cluster_values_are_usage_errors(wide_torus, tmp_path, value):
    result = CliRunner().invoke(cli.main, [str(wide_torus), "-o", str(tmp_path / "o.ply"), "--cluster", value])
    assert result.exit_code == 2
    assert f"--cluster must be local:N with N >= 1 worker processes, got {value!r}" in result.output
