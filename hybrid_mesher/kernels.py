"""The compiled (numba) kernels as a whole: where they are cached, what is said while they compile.

The kernels are compiled on their first use in a new installation (about 26 s
of CPU for the example cloud's run) and cached; later runs load them in a fraction of a second. numba caches a
function next to its source (``__pycache__`` in the package folder) when that folder is
writable, else in the per-user cache (``~/.cache/numba``), or wherever
``NUMBA_CACHE_DIR`` says. When none of these can be written, numba refuses to define a
cached function at all: :func:`configure_cache` then turns caching off, and the kernels
are compiled for the running process only, with one warning.

:func:`compile_report` counts the compilations through numba's event API
(``numba.core.event``) and tells the user about them; :func:`quiet_thread` keeps a
background warm-up out of the run's log; :func:`warm_up` fills the cache without meshing
anything.
"""

from __future__ import annotations

import contextlib
import glob
import inspect
import logging
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from typing import Callable, TextIO

__all__ = [
    "JIT_HELPER",
    "JIT_KERNEL",
    "JIT_TYPED_HELPER",
    "configure_cache",
    "CompileReport",
    "compile_report",
    "dispatcher_is_cached",
    "kernels_cache_folder",
    "quiet_thread",
    "warm_up",
]

logger = logging.getLogger(__name__)

_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))
#: the kernel modules, in the order a full warm-up loads them
KERNEL_MODULES = ("pivot", "normals", "holes", "insertion")
#: the modules (or packages) whose compiled functions :func:`warm_up` counts
_COUNTED_MODULES = ("geometry", "hashing", "topology", "fragments") + KERNEL_MODULES
#: the loggers of the kernel modules' passes, which a background warm-up silences (a
#: logger's filter does not see its children's records: each module is named)
KERNEL_LOGGERS = (
    "hybrid_mesher.pivot.driver",
    "hybrid_mesher.pivot.grid",
    "hybrid_mesher.normals.neighbours",
    "hybrid_mesher.normals.signs",
    "hybrid_mesher.normals.rules",
    "hybrid_mesher.holes.fill",
    "hybrid_mesher.holes.flaps",
    "hybrid_mesher.holes.rings",
)

#: ``numba.njit`` options of every kernel called from Python. One set of options for all:
#: numba compiles a library function a kernel calls (``np.empty``, ``np.zeros``, ``min``,
#: ...) once per set of options of its callers, so mixed options compile them several
#: times. No cfunc wrapper: no kernel is passed as a C function pointer.
JIT_KERNEL = {"cache": True, "nogil": True, "no_cfunc_wrapper": True}
#: ... and of every function called only from compiled code: no Python wrapper either
#: (its arguments are never boxed or unboxed), and not cached: a cached kernel holds the
#: code of the helpers it calls, so a helper's own cache entry would never be read.
JIT_HELPER = {**JIT_KERNEL, "cache": False, "no_cpython_wrapper": True}
#: ... but a helper with an explicit signature is compiled when its module is imported:
#: cached, so that later imports load it.
JIT_TYPED_HELPER = {**JIT_HELPER, "cache": True}

_configured = False
_no_cache_warned = False
_lock = threading.Lock()


def _writable(folder: str) -> bool:
    """Can numba cache into ``folder``? The same test as numba's: create it, write a file."""
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


def _user_cache_dir() -> str:
    """numba's per-user cache folder (``numba.misc.appdirs``, without importing numba)."""
    if sys.platform == "darwin":
        return os.path.expanduser("~/Library/Caches/numba")
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or os.path.expanduser("~\\AppData\\Local")
        return os.path.join(base, "numba", "Cache")
    return os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "numba")


def _source_folders() -> list[str]:
    """The folders of the kernels' source files: numba caches a function next to its file."""
    folders = [_PACKAGE_DIR]
    for name in KERNEL_MODULES:
        folder = os.path.join(_PACKAGE_DIR, name)
        if os.path.isdir(folder):  # (a subpackage; else a module of the package folder)
            folders.append(folder)
    return folders


def _can_cache() -> bool:
    """Can numba cache the kernels anywhere? Its folders, in its order: ``NUMBA_CACHE_DIR``,
    the ``__pycache__`` next to each source file, the per-user cache."""
    user_dir = os.environ.get("NUMBA_CACHE_DIR")
    if user_dir and _writable(user_dir):
        return True
    if all(_writable(os.path.join(folder, "__pycache__")) for folder in _source_folders()):
        return True
    return _writable(_user_cache_dir())


def configure_cache() -> None:
    """Make sure the kernels can be defined wherever the package is installed.

    Called when the package is imported, before any kernel module: every kernel module
    takes its ``numba.njit`` options from :data:`JIT_KERNEL` and :data:`JIT_TYPED_HELPER`
    when it is imported. numba refuses to define a cached function when it can write
    none of its cache folders; then caching is turned off in those options (the kernels
    are compiled for the running process only) and the first compilation warns once.
    numba is not imported here unless nothing can be written (a run whose kernels come
    from the cache loads it in the background).
    """
    global _configured
    with _lock:
        if _configured:
            return
        _configured = True
    if _can_cache():
        return
    JIT_KERNEL["cache"] = False
    JIT_TYPED_HELPER["cache"] = False
    try:
        _warn_at_first_compilation()
    except Exception:  # an unknown numba: run without the warning
        logger.debug("cannot listen to numba's compilations", exc_info=True)


def dispatcher_cache_folder(dispatcher) -> str | None:
    """The folder a numba dispatcher saves its compilations in, or ``None`` when it saves
    none (not cached)."""
    try:
        return dispatcher.stats.cache_path
    except AttributeError:
        return None


def dispatcher_is_cached(dispatcher) -> bool:
    """Whether numba's cache holds compilations of ``dispatcher``: an index file of its
    function is in its cache folder (they may still be stale). ``False`` for a dispatcher
    that is not cached, ``True`` when it cannot be told."""
    try:
        folder = dispatcher.stats.cache_path
        py_func = dispatcher.py_func
        stem = os.path.splitext(os.path.basename(inspect.getfile(py_func)))[0]
        qualname = py_func.__qualname__
    except (AttributeError, TypeError):
        return True
    if folder is None:
        return False
    # numba's index file: "<file stem>.<qualname>-<first line>.py<version><abiflags>.nbi",
    # without the "<" and ">" of a qualname such as "f.<locals>.g"
    name = f"{stem}.{qualname}".replace("<", "").replace(">", "")
    version = f"py{sys.version_info[0]}{sys.version_info[1]}"
    return bool(glob.glob(os.path.join(glob.escape(folder), f"{glob.escape(name)}-*.{version}*.nbi")))


def kernels_cache_folder() -> str | None:
    """Where the pivot's kernels are cached (``None``: not cached); imports the pivot."""
    from . import pivot

    return dispatcher_cache_folder(pivot.run_pass)


def _no_cache_warning() -> None:
    global _no_cache_warned
    with _lock:
        if _no_cache_warned:
            return
        _no_cache_warned = True
    logger.warning(
        "no writable folder for the compiled kernels' cache (the package folder, %s, NUMBA_CACHE_DIR): "
        "they are compiled for this run only; set NUMBA_CACHE_DIR to a writable folder to keep them",
        _user_cache_dir(),
    )


def _warn_at_first_compilation() -> None:
    """Warn (once) when numba first compiles a function of the package."""
    from numba.core import event

    prefix = __package__ + "."

    class Warn(event.Listener):
        def on_start(self, ev) -> None:
            py_func = getattr(ev.data.get("dispatcher"), "py_func", None)
            if getattr(py_func, "__module__", "").startswith(prefix):
                _no_cache_warning()

        def on_end(self, ev) -> None:
            pass

    event.register("numba:compile", Warn())


# --------------------------------------------------------------------------- reporting

_quiet = threading.local()


class _QuietFilter(logging.Filter):
    """Drops the records of a thread inside :func:`quiet_thread`."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(_quiet, "active", False)


_QUIET_FILTER = _QuietFilter()


@contextlib.contextmanager
def quiet_thread(loggers: tuple[str, ...] = KERNEL_LOGGERS) -> Iterator[None]:
    """Silence the given loggers for the calling thread only (a background warm-up whose
    passes are not the run's); other threads log as usual."""
    for name in loggers:
        lg = logging.getLogger(name)
        if _QUIET_FILTER not in lg.filters:
            lg.addFilter(_QUIET_FILTER)
    _quiet.active = True
    try:
        yield
    finally:
        _quiet.active = False


class CompileReport:
    """Counts numba compilations while active and tells the user once that they happen.

    On the first compilation one line goes to ``stream``: that the kernels are compiled
    once and where they are cached. With ``show`` (a terminal's progress line, see
    :class:`hybrid_mesher.stats.ProgressLine`) a live count follows on that line, and the
    line is finished with the total when :meth:`close` is called. Nothing at all is
    written when nothing is compiled (every later run).

    Parameters
    ----------
    stream : text stream
        Where the line goes (stderr).
    show : callable(text), optional
        Draws a transient status text (a terminal); without it the line is plain.
    clock : callable
        Seconds, monotonic.
    """

    def __init__(self, stream: TextIO, show: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream
        self.show = show
        self.clock = clock
        self.count = 0
        self.t0: float | None = None
        self._last_draw = -float("inf")
        self._lock = threading.Lock()
        self._where = None

    def _headline(self) -> str:
        where = self._where
        cached = f"cached in {where}" if where else "not cached: no writable folder"
        return f"compiling the numba kernels, once ({cached})"

    def started(self, where: str | None) -> None:
        """One more compilation started, to be cached in ``where`` (``None``: not cached);
        called from numba's compile event, in any thread."""
        with self._lock:
            self.count += 1
            now = self.clock()
            first = self.t0 is None
            if first:
                self.t0 = now
                self._where = where
            if self.show is None:
                if first:
                    self._write(self._headline() + " ...\n")
                return
            if first or now - self._last_draw >= 0.1:
                self._last_draw = now
                self.show(f"{self._headline()}: {self.count} compiled, {now - self.t0:.0f} s")

    def close(self) -> None:
        """End of the run: on a terminal, the final line with the count and the time."""
        with self._lock:
            if self.t0 is None:
                return
            logger.info("%d kernel compilations in %.1f s", self.count, self.clock() - self.t0)
            if self.show is not None:
                self.show("")
                self._write(f"{self._headline()}: {self.count} compiled in {self.clock() - self.t0:.0f} s\n")

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stream must not fail the run
            pass


_reports: list[CompileReport] = []
_listening = False


def _listen() -> None:
    """Register the one listener that feeds the active reports (once per process)."""
    global _listening
    from numba.core import event

    class Listener(event.Listener):
        where: str | None = None

        def on_start(self, ev) -> None:
            if not _reports:
                return
            folder = dispatcher_cache_folder(ev.data["dispatcher"])
            if folder is not None:
                self.where = folder
            # else a helper (or numba's own function), never cached: it is compiled within
            # a kernel's compilation, and goes where that kernel goes
            for report in list(_reports):
                report.started(self.where)

        def on_end(self, ev) -> None:
            pass

    with _lock:
        if _listening:
            return
        _listening = True
        event.register("numba:compile", Listener())


@contextlib.contextmanager
def compile_report(report: CompileReport | None) -> Iterator[CompileReport | None]:
    """Feed ``report`` with numba's compile events while the block runs (``None``: nothing).

    Imports numba (its event module) now, in the calling thread: before the block starts
    any thread of its own that loads kernels, so that numba is never imported by two
    threads at once."""
    if report is None:
        yield None
        return
    _listen()
    with _lock:
        _reports.append(report)
    try:
        yield report
    finally:
        with _lock:
            _reports.remove(report)
        report.close()


# --------------------------------------------------------------------------- warm-up


def warm_up(modules: tuple[str, ...] = KERNEL_MODULES) -> int:
    """Load (and on a first run compile and cache) the kernels of ``modules`` by running
    each on a tiny input; nothing is meshed or written but the cache.

    Returns
    -------
    int
        The number of kernels (dispatcher specialisations) loaded.
    """
    import numpy as np

    with quiet_thread():
        if "pivot" in modules:
            from . import pivot

            pivot.warm_up(initial_faces=True)
        if "normals" in modules or "holes" in modules:
            from .config import Settings
            from .core import reconstruct

            # a sphere with a small hole: estimated normals, and a hole to fill
            points = _sphere(600)
            points = points[points[:, 2] < 0.9]  # (about 19 boundary edges: filled)
            settings = Settings(normals="estimate" if "normals" in modules else "auto")
            reconstruct(points, None if "normals" in modules else points.copy(), settings=settings)
        if "insertion" in modules:
            from .scans import reconstruct_scans

            # two overlapping scans of the sphere, seen from above and from below; the
            # second's points fall between the first's, and are inserted into its mesh
            c, s = math.cos(0.1), math.sin(0.1)
            a, b = _sphere(300), _sphere(300) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) * 1.001
            scan_index = np.repeat(np.arange(2), 300)
            scanners = np.array([[0.0, 0.0, 5.0, 1.0], [0.0, 0.0, -5.0, 1.0]])  # positions (x, y, z, 1)
            reconstruct_scans(np.concatenate([a, b]), scan_index, scanners)
    return _loaded_kernels()


def _sphere(n: int):
    """(n, 3) float64 points spread evenly on the unit sphere (Fibonacci lattice)."""
    import numpy as np

    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = k * 2.399963229728653  # golden angle
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _loaded_kernels() -> int:
    from numba.core.registry import CPUDispatcher

    prefixes = tuple(f"{__package__}.{name}" for name in _COUNTED_MODULES)
    seen: set[int] = set()  # (a package re-exports its modules' functions)
    n = 0
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name in prefixes or name.startswith(tuple(p + "." for p in prefixes))):
            continue
        for obj in vars(mod).values():
            if isinstance(obj, CPUDispatcher) and id(obj) not in seen:
                seen.add(id(obj))
                n += len(obj.overloads)
    return n
