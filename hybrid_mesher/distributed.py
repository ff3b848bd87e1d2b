"""Slice tasks on a Dask cluster: a :class:`~hybrid_mesher.streaming.executors.SliceExecutor`
over ``dask.distributed``.

The streamed run's slice tasks are functions of files in a workspace folder (see
:mod:`~hybrid_mesher.streaming`), so they run on any machine that sees that folder at the
same path. :class:`DaskSliceExecutor` submits them through the concurrent.futures
executor of a ``distributed.Client``, either of a running scheduler
(``--scheduler tcp://HOST:PORT``) or of a ``LocalCluster`` of single-threaded worker
processes it starts on this machine (``--cluster local:N``). Scheduling, worker
replacement and the rerun of a task whose worker died are Dask's own; the driver keeps
at most :attr:`DaskSliceExecutor.capacity` tasks in flight and appends the results in
slice order, so the output bytes are those of the in-process run.

``dask[distributed]`` is an optional extra: ``pip install 'hybrid-mesher[dask]'``.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import threading
import uuid
from collections.abc import Collection
from concurrent.futures import CancelledError, Future
from pathlib import Path
from typing import Any, Callable

from . import __version__
from .errors import ConfigError, HybridMesherError, OutputError, ReconstructionError, literal
from .stats import release_freed_memory_promptly
from .streaming.executors import WARM_UP_THREAD, first_completed, run_in_worker, sigint_ignored, warm_up
from .streaming.tasks import SliceTask
from .streaming.workspace import WorkspaceError

__all__ = ["DaskSliceExecutor", "INSTALL_HINT", "parse_cluster", "require_distributed", "threads_per_task",
           "CONNECT_TIMEOUT_S"]

logger = logging.getLogger(__name__)

#: what to install when dask.distributed is missing
INSTALL_HINT = "pip install 'hybrid-mesher[dask]'"
#: seconds to wait for a scheduler to answer before the run fails
CONNECT_TIMEOUT_S = 10.0
#: seconds to wait for a LocalCluster's workers to start
LOCAL_START_TIMEOUT_S = 120.0

#: share of a worker's memory limit (per thread) a slice is sized for: Dask pauses a
#: worker at 80 % of its limit and restarts it at 95 %
MEMORY_FRACTION = 0.7

_CLUSTER = re.compile(r"local:([0-9]+)")


def require_distributed(option: str) -> None:
    """Raise the one-line error naming the extra to install when ``distributed`` is missing;
    ``option`` is the one that asks for it (``"scheduler"`` or ``"cluster"``).

    Raises
    ------
    HybridMesherError
    """
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise HybridMesherError.naming(f"${option} needs dask.distributed: {literal(INSTALL_HINT)}") from None


def parse_cluster(value: str) -> int:
    """Worker processes of a ``--cluster`` value ``local:N``.

    Raises
    ------
    ConfigError
        Anything but ``local:N`` with ``N >= 1``.
    """
    m = _CLUSTER.fullmatch(value.strip())
    if m is None or int(m.group(1)) < 1:
        raise ConfigError.naming(f"$cluster must be local:N with N >= 1 worker processes, got {literal(repr(value))}")
    return int(m.group(1))


def _worker_check(folder: str, probe: str, version: str) -> str | None:
    """Run on every worker before the slices are: the problem that stops it from taking
    part in the run, or None. The workspace must be the driver's (its probe file is
    there), writable, and the worker must run the driver's hybrid_mesher version. The
    problem is a :meth:`~hybrid_mesher.errors.HybridMesherError.naming` template."""
    try:
        import hybrid_mesher
    except ImportError:
        return "cannot import hybrid_mesher"
    if hybrid_mesher.__version__ != version:
        return f"runs hybrid_mesher {literal(hybrid_mesher.__version__)}, the driver {literal(version)}"
    if not os.path.isdir(folder):
        return f"does not see the workspace folder {literal(folder)}"
    if not os.path.exists(os.path.join(folder, probe)):
        return f"sees another folder at {literal(folder)} (not the driver's: $workspace must be on a shared filesystem)"
    mine = os.path.join(folder, f".probe-{uuid.uuid4().hex}")
    try:
        with open(mine, "wb") as f:
            f.write(b"ok")
        os.unlink(mine)
    except OSError as e:
        return f"cannot write in the workspace folder {literal(folder)}: {literal(e.strerror or e)}"
    return None


def threads_per_task(info: dict[str, dict], cores: dict[str, int | None]) -> int:
    """Threads one task may use: the cores of a worker's machine divided by the worker
    threads of every worker there (the smallest share over the cluster).

    Parameters
    ----------
    info : dict
        ``address -> worker info`` (``host``, ``nthreads``) as the scheduler reports it.
    cores : dict
        ``address -> os.cpu_count()`` of each worker.
    """
    on_host: dict[str, int] = {}
    for address, w in info.items():
        host = str(w.get("host") or address)
        on_host[host] = on_host.get(host, 0) + max(1, int(w["nthreads"]))
    return max(1, min(
        (cores.get(address) or 1) // on_host[str(w.get("host") or address)] for address, w in info.items()
    ))


class _TaskFailed:
    """What a task that raised one of the library's errors returns instead of its result.

    Returned, not raised: for Dask the task succeeded, so nothing (a retry setting, a
    worker's error log) treats a deterministic problem (a truncated slice file, a full
    disk) as something to try again or to report twice; the driver raises ``error``."""

    def __init__(self, error: HybridMesherError) -> None:
        self.error = error


def _run_task(fn: Callable, task: SliceTask, level: int) -> Any:
    """A slice task on a worker: :func:`~hybrid_mesher.streaming.executors.run_in_worker`,
    the library's errors returned as :class:`_TaskFailed`."""
    try:
        return run_in_worker(fn, task, level)
    except HybridMesherError as e:
        e.__traceback__ = None
        return _TaskFailed(e)


def _warm_up_in_background() -> None:
    release_freed_memory_promptly()
    # on a thread: the worker keeps talking to the scheduler while the kernels load (or
    # compile, on a cold numba cache); a task that needs them waits for numba's lock
    threading.Thread(target=warm_up, name=WARM_UP_THREAD, daemon=True).start()


def _ignore_sigint() -> None:
    """In a worker of this run's own LocalCluster: Ctrl-C is the driver's to handle (it
    closes the cluster); the workers, in the same process group, would each print a
    traceback."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm_up_plugin(local: bool):
    """A worker plugin that loads the compiled kernels on every worker, also on workers
    that join (or are restarted) later; on the workers of a LocalCluster, it also leaves
    Ctrl-C to the driver."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class KernelWarmUp(WorkerPlugin):
        name = "hybrid-mesher-warm-up"

        def __init__(self, local: bool) -> None:
            self.local = local

        def setup(self, worker) -> None:
            if self.local:
                _ignore_sigint()
            _warm_up_in_background()

    return KernelWarmUp(local)


class DaskSliceExecutor:
    """Runs slice tasks on a Dask cluster: a running scheduler, or a ``LocalCluster``.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:PORT``); its workers must see the
        run's workspace folder at the same path.
    local_workers : int, optional
        Start a ``LocalCluster`` of this many single-threaded worker processes on the
        loopback interface instead (exactly one of the two is given).
    memory_limit : int, optional
        Bytes for all local workers together (each gets its share); default Dask's
        (the machine's memory shared by the workers).
    name : str
        Names the run in messages (the input file).
    connect_timeout : float
        Seconds to wait for the scheduler.

    Attributes
    ----------
    capacity : int
        Worker threads of the cluster when it was joined: the tasks kept in flight.
    threads : int
        Threads per task: a machine's cores divided by the worker threads on it (the smallest share).
    slice_memory : int or None
        Bytes one task may use: ``MEMORY_FRACTION`` of the smallest worker memory limit
        per worker thread (None when the workers have no limit).
    """

    def __init__(self, scheduler: str | None = None, local_workers: int | None = None, *,
                 memory_limit: int | None = None, name: str = "",
                 connect_timeout: float = CONNECT_TIMEOUT_S) -> None:
        if (scheduler is None) == (local_workers is None):
            raise ConfigError("give either a scheduler address or a number of local workers")
        self.scheduler = scheduler
        self.local_workers = local_workers
        self.memory_limit = memory_limit
        self.name = name
        self.connect_timeout = connect_timeout
        self.capacity = 1
        self.threads = 1
        self.slice_memory: int | None = None
        self.worker_pids: dict[str, int] = {}
        self._cluster = None
        self._client = None
        self._executor = None
        self._futures: set[Future] = set()
        self._token = uuid.uuid4().hex[:8]
        self._submitted = 0
        self._level = logging.getLogger("hybrid_mesher.streaming").getEffectiveLevel()

    # ------------------------------------------------------------------ lifetime

    def __enter__(self) -> DaskSliceExecutor:
        require_distributed("scheduler" if self.scheduler else "cluster")
        try:
            self._connect()
            info = self._client.scheduler_info()["workers"]
            if not info:
                raise ReconstructionError(f"{self._where()}: the Dask cluster has no workers")
            self.worker_pids = self._client.run(os.getpid)
            cores = self._client.run(os.cpu_count)
            self.capacity = sum(int(w["nthreads"]) for w in info.values())
            self.threads = threads_per_task(info, cores)
            limits = [int(w.get("memory_limit") or 0) // max(1, int(w["nthreads"])) for w in info.values()]
            self.slice_memory = int(MEMORY_FRACTION * min(limits)) if all(limits) else None
            self._client.register_plugin(_warm_up_plugin(self._cluster is not None))
            # no retries of a task that raised (the library's own errors do not even raise,
            # see _TaskFailed): a second run would fail the same way; a task whose worker
            # died is rerun by the scheduler regardless (up to its allowed failures)
            self._executor = self._client.get_executor(pure=False, retries=0)
        except BaseException:
            self._close()
            raise
        logger.info(
            "Dask cluster %s: %d workers, %d task%s at a time, %s per task", self._where(), len(info),
            self.capacity, "s" if self.capacity > 1 else "",
            "no memory limit" if self.slice_memory is None else f"{self.slice_memory / 2**20:.0f} MiB",
        )
        return self

    def _where(self) -> str:
        return self.scheduler if self.scheduler else f"local:{self.local_workers}"

    def _connect(self) -> None:
        from distributed import Client, LocalCluster

        if self.scheduler is not None:
            try:
                self._client = Client(self.scheduler, timeout=self.connect_timeout, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as e:
                # (Dask retries a refused or unresolved address until the timeout, then
                # raises an OSError: no answer; a ValueError is an address it cannot read)
                problem = " ".join(str(e).split()) or type(e).__name__
                if isinstance(e, (OSError, TimeoutError)) or len(problem) > 160:
                    problem = f"no answer within {self.connect_timeout:g} s"
                raise ReconstructionError(f"{self.scheduler}: cannot reach the Dask scheduler: {problem}") from None
            return
        per_worker: Any = "auto" if self.memory_limit is None else max(1, self.memory_limit // self.local_workers)
        try:
            # started with Ctrl-C ignored, which the worker processes inherit
            with sigint_ignored():
                self._cluster = LocalCluster(
                    n_workers=self.local_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address=None, memory_limit=per_worker,
                    # the workers' own logs (a worker restarted after it died) only with -vv: the
                    # run reports what matters in its own words
                    silence_logs=logging.WARNING if logger.isEnabledFor(logging.DEBUG) else logging.CRITICAL,
                    death_timeout=LOCAL_START_TIMEOUT_S,
                )
                self._client = Client(self._cluster, set_as_default=False)
                self._client.wait_for_workers(self.local_workers, timeout=LOCAL_START_TIMEOUT_S)
        except (OSError, RuntimeError, TimeoutError) as e:
            # e.g. a script without the ``if __name__ == "__main__":`` guard spawned workers import
            problem = " ".join(str(e).split()) or type(e).__name__
            raise ReconstructionError.naming(f"$cluster local:{self.local_workers}: cannot start the Dask workers: "
                                             f"{literal(problem)}") from None

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        self._close()

    def abort(self) -> None:
        """Stop the tasks in flight (the run failed): cancel them, and stop the local
        workers before the workspace is removed. Workers of a remote cluster finish the
        task they are running; what it writes into the removed workspace is lost."""
        for future in list(self._futures):
            future.cancel()
        if self._executor is not None:
            try:
                self._executor.shutdown(wait=False)
            except Exception as e:  # noqa: BLE001 (shutting down: nothing more to say)
                logger.debug("Dask executor shutdown: %s", e)
        if self._cluster is not None:
            self._close()

    def _close(self) -> None:
        client, cluster = self._client, self._cluster
        self._client = self._cluster = self._executor = None
        for thing in (client, cluster):
            if thing is None:
                continue
            try:
                thing.close()
            except Exception as e:  # noqa: BLE001 (closing: the run's own outcome matters)
                logger.debug("closing the Dask %s: %s", type(thing).__name__, e)

    # ------------------------------------------------------------------ the run

    def prepare(self, workspace: Path) -> None:
        """Check, before the run starts, that every worker can take part in it.

        Raises
        ------
        OutputError
            A worker does not see ``workspace`` (the driver's, at the same path) or
            cannot write there, or runs another hybrid_mesher version.
        """
        probe = f".probe-{self._token}"
        path = Path(workspace) / probe
        try:
            path.write_bytes(b"driver")
        except OSError as e:
            raise WorkspaceError(workspace, e.strerror or str(e), writing=True) from None
        try:
            answers = self._client.run(_worker_check, str(Path(workspace).resolve()), probe, __version__)
        except Exception as e:  # noqa: BLE001 (a worker that cannot even run the check)
            raise ReconstructionError(
                f"{self._where()}: a Dask worker cannot run hybrid_mesher: {' '.join(str(e).split())}"
            ) from None
        finally:
            path.unlink(missing_ok=True)
        for address, problem in sorted(answers.items()):
            if problem:
                # named by the folder the user gave (the run's own folder is inside it)
                raise OutputError.naming(f"Dask worker {literal(address)} {problem}", Path(workspace).parent)

    def submit(self, fn: Callable, task: SliceTask) -> Future:
        """Start ``fn(task)`` on a worker; the future's result is ``(fn(task), log records)``."""
        if self._executor is None:
            raise RuntimeError("the Dask executor is not open")
        self._submitted += 1
        name = getattr(fn, "__name__", type(fn).__name__).strip("_")
        key = f"{name}-{task.index:05d}-{self._token}-{self._submitted}"
        inner = self._executor.submit(_run_task, fn, task, self._level, key=key)
        outer: Future = Future()
        outer.set_running_or_notify_cancel()
        self._futures.add(inner)

        def copy(f: Future) -> None:
            self._futures.discard(f)
            try:
                result = f.result()
                if isinstance(result, _TaskFailed):
                    outer.set_exception(result.error)
                else:
                    outer.set_result(result)
            except CancelledError:
                outer.set_exception(ReconstructionError(
                    f"{self.name}: a slice task was cancelled (the Dask scheduler is gone or closed the run)"
                ))
            except BaseException as e:  # noqa: BLE001 (handed to the driver as it is)
                outer.set_exception(_translate(e, self.name))

        inner.add_done_callback(copy)
        return outer

    def wait(self, futures: Collection[Future]) -> set[Future]:
        """Wait until at least one of ``futures`` (of :meth:`submit`) is done; the done ones."""
        return first_completed(futures)


def _translate(e: BaseException, name: str) -> BaseException:
    """The driver's error for a task that failed on the cluster: errors of the library as
    they are, a task whose workers kept dying in one line."""
    if isinstance(e, HybridMesherError):
        return e
    from distributed import KilledWorker

    if isinstance(e, KilledWorker):
        return ReconstructionError(
            f"{name}: the Dask workers meshing a slice died repeatedly (killed, or out of memory)"
        )
    return e
