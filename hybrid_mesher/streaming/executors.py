"""Where the slice tasks of a streamed run execute: the executor interface and the
process pool behind it.

An executor runs picklable functions of one
:class:`~hybrid_mesher.streaming.tasks.SliceTask` whose inputs and outputs are files in
the run's workspace, and hands back futures; the scheduler
(:mod:`~hybrid_mesher.streaming.scheduler`) decides what to submit when, so every
executor gives the same output bytes. :class:`ProcessSliceExecutor` runs the tasks in
the calling process or in a pool of worker processes;
:class:`hybrid_mesher.distributed.DaskSliceExecutor` on a Dask cluster.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
import warnings
from collections.abc import Collection, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Protocol

import numpy as np

from ..config import Settings
from ..errors import HybridMesherError, ReconstructionError
from ..stats import release_freed_memory_promptly
from .tasks import SliceTask, mesh_slice

__all__ = [
    "ProcessSliceExecutor",
    "SliceExecutor",
    "TaskFunction",
    "WARM_UP_THREAD",
    "first_completed",
    "run_in_worker",
    "sigint_ignored",
    "task_result",
    "warm_up",
]

logger = logging.getLogger(__name__)

#: a slice task: a picklable function of one task, returning a small result
TaskFunction = Callable[[SliceTask], Any]

#: seconds between a worker's checks that its parent is alive
PARENT_POLL_S = 0.5
#: name of the thread on which a Dask worker loads its kernels (see :mod:`~hybrid_mesher.distributed`)
WARM_UP_THREAD = "hybrid-mesher-warm-up"
#: the package whose log records a task hands back to the driver
_PACKAGE = __name__.split(".")[0]


class SliceExecutor(Protocol):
    """Where the slice tasks of a streamed run execute.

    The scheduler keeps at most ``capacity`` tasks in flight, submits each when the
    tasks it depends on are done, and the driver appends the results in slice order
    whatever order they finish in, so any executor gives the same output bytes. A task
    is a picklable function of one :class:`~hybrid_mesher.streaming.tasks.SliceTask`
    whose inputs and outputs are files in the run's workspace: an executor whose workers
    see that folder can run it anywhere. Used as a context manager around the run.

    Attributes
    ----------
    capacity : int
        Tasks run at the same time.
    threads : int
        Threads each task may use (-1: all of the machine's).

    Notes
    -----
    Optional members: ``slice_memory`` (bytes one task may use: the slices are sized
    from it instead of the memory limit), ``prepare(workspace)`` (called once the
    workspace exists, before any task: check that the workers can use it), ``abort()``
    (the run failed: stop the tasks in flight before the workspace is removed) and
    ``wait(futures)`` (block until at least one of the futures is done and return the
    done ones; :func:`first_completed` when absent).
    """

    capacity: int
    threads: int

    def __enter__(self) -> SliceExecutor: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...

    def submit(self, fn: TaskFunction, task: SliceTask) -> Future:
        """Start ``fn(task)``; the future's result is ``(fn(task), log records)``, the
        records (:class:`logging.LogRecord`) to be emitted here."""
        ...


def first_completed(futures: Collection[Future]) -> set[Future]:
    """Wait until at least one of ``futures`` is done; the done ones."""
    done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
    return set(done)


def worker_died(name: str) -> ReconstructionError:
    """The run's error when a worker process died meshing a slice."""
    return ReconstructionError(f"{name}: a worker process meshing a slice died (killed, or out of memory)")


def task_result(future: Future, name: str) -> Any:
    """The result of a finished task future; its log records are emitted here.

    Raises
    ------
    ReconstructionError
        The worker process died.
    HybridMesherError
        The task's own error.
    """
    try:
        result, records = future.result()
    except BrokenProcessPool:
        raise worker_died(name) from None
    for record in records:
        logging.getLogger(record.name).handle(record)
    return result


# --------------------------------------------------------------------------- in a worker


def _exit_with_parent(parent: int) -> None:
    """Watchdog thread of a worker: end the process as soon as its parent is gone."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(1)  # nobody is left to take the result; the work files are the parent's


def _init_worker(parent: int) -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the workers), and a
    parent killed outright (SIGKILL), which stops nothing, takes the workers with it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    release_freed_memory_promptly()
    if os.getppid() != parent:  # gone already
        os._exit(1)
    threading.Thread(target=_exit_with_parent, args=(parent,), name="hybrid-mesher-parent-watch", daemon=True).start()


def warm_up() -> None:
    """Load the compiled kernels of a worker (meshes a few points on a sphere)."""
    from .. import normals as normals_module

    k = np.arange(64) + 0.5
    z = 1.0 - k / 32.0
    r = np.sqrt(1.0 - z * z)
    phi = k * 2.399963  # golden angle: evenly spread directions
    points = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    logging.getLogger(_PACKAGE).setLevel(logging.ERROR)  # each task sets its own
    with warnings.catch_warnings(), contextlib.suppress(HybridMesherError):
        warnings.simplefilter("ignore")
        normals = normals_module.estimate_normals(points, k=8, workers=1, return_pieces=True)[0]
        mesh_slice(points, normals, np.zeros((0, 3), np.int64), Settings(diameter=0.6))


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ctrl-C ignored meanwhile (on the main thread): a worker process started meanwhile
    inherits the ignored disposition through exec, so a Ctrl-C during its start-up cannot
    kill it with a traceback."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _ListHandler(logging.Handler):
    def __init__(self, level: int) -> None:
        super().__init__(level)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.threadName == WARM_UP_THREAD:
            return  # a worker loading its kernels meanwhile: not the task's to report
        record.msg, record.args = record.getMessage(), None  # plain text: picklable
        record.exc_info = record.exc_text = None
        self.records.append(record)


def run_in_worker(fn: TaskFunction, task: SliceTask, level: int) -> tuple[Any, list[logging.LogRecord]]:
    """Run a slice task in a worker process, returning its log records for the driver to emit.

    Parameters
    ----------
    fn : callable
        The task function.
    task : SliceTask
    level : int
        The driver's log level of the package.

    Returns
    -------
    result
        ``fn(task)``.
    records : list of logging.LogRecord
    """
    pkg = logging.getLogger(_PACKAGE)
    handler = _ListHandler(level)
    pkg.addHandler(handler)
    pkg.setLevel(level)
    pkg.propagate = False

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None,
             line: str | None = None) -> None:
        logger.debug("%s: %s (%s:%d)", category.__name__, message, os.path.basename(filename), lineno)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return fn(task), handler.records
    finally:
        pkg.removeHandler(handler)


# --------------------------------------------------------------------------- the process pool


class ProcessSliceExecutor:
    """Runs slice tasks here (``workers == 1``) or in a pool of worker processes.

    Worker processes are started with ``spawn``: a fork would copy this process's
    threads' state (the memory monitor, thread pools, locks held by them) and is unsafe
    with compiled kernels' runtimes. On an error or interrupt the workers are terminated,
    not waited for; on exit they are always gone.

    Parameters
    ----------
    workers : int
        Processes; 1 runs every task in the calling process, at once.
    name : str
        Names the run in messages (the input file).
    """

    def __init__(self, workers: int, name: str = "") -> None:
        self.workers = workers
        self.name = name
        self.threads = -1 if workers == 1 else max(1, (os.cpu_count() or 1) // workers)
        self.slice_memory: int | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._processes: list[multiprocessing.process.BaseProcess] = []
        self._level = logging.getLogger(_PACKAGE + ".streaming").getEffectiveLevel()

    @property
    def capacity(self) -> int:
        """Tasks run at the same time: the worker processes."""
        return self.workers

    def __enter__(self) -> ProcessSliceExecutor:
        if self.workers > 1:
            before = set(multiprocessing.active_children())
            with sigint_ignored():
                self._pool = ProcessPoolExecutor(
                    self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                    initargs=(os.getpid(),),
                )
                # start every worker now: they load their libraries while this process buckets
                for _ in range(self.workers):
                    self._pool.submit(warm_up)
            # (the pool starts one process per task submitted while none is idle: all of them)
            self._processes = [p for p in multiprocessing.active_children() if p not in before]
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.abort()
            return
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def prepare(self, workspace: Path) -> None:
        """(Nothing to check: the workers are on this machine.)"""

    def abort(self) -> None:
        """Stop the running tasks (the run failed) instead of waiting for them."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # stop the running tasks instead of waiting for them: Python 3.14 has
        # terminate_workers(); before, the processes this executor started
        if hasattr(pool, "terminate_workers"):
            with contextlib.suppress(Exception):
                pool.terminate_workers()
            return
        processes, self._processes = self._processes, []
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            with contextlib.suppress(Exception):
                p.terminate()
        for p in processes:
            with contextlib.suppress(Exception):
                p.join(10)
        with contextlib.suppress(Exception):
            pool.shutdown(wait=True)

    def submit(self, fn: TaskFunction, task: SliceTask) -> Future:
        """Start ``fn(task)``: here, at once (errors and interrupts propagate from this
        call), or in a worker process."""
        if self._pool is None:
            future: Future = Future()
            future.set_result((fn(task), []))
            return future
        try:
            return self._pool.submit(run_in_worker, fn, task, self._level)
        except BrokenProcessPool:
            raise worker_died(self.name) from None

    def wait(self, futures: Collection[Future]) -> set[Future]:
        """Wait until at least one of ``futures`` is done; the done ones."""
        return first_completed(futures)
