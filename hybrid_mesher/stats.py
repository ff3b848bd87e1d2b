"""Run statistics: peak memory of the process tree, CPU, wall and I/O time, a report, progress."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import sys
import threading
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, TextIO

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # (imported where measured: the stages import this module for PassStats)
    import psutil

try:  # not on Windows
    import resource
except ImportError:  # pragma: no cover
    resource = None  # type: ignore[assignment]

__all__ = [
    "PassStats",
    "PeakMemoryMonitor",
    "ProgressCallback",
    "ProgressLine",
    "RunTimer",
    "RunStats",
    "SUMMARY_KEYS",
    "format_duration",
    "tree_rss_bytes",
    "descendants",
    "TreeRss",
    "write_json",
]

logger = logging.getLogger(__name__)

_MIB = 2**20


#: progress callback: (stage name, done, total)
ProgressCallback = Callable[[str, int, int], None]


@dataclass(frozen=True)
class PassStats:
    """One ball-pivoting pass."""

    diameter: float
    triangles_added: int
    seeds: int
    #: points this pass gave their first face
    points_reached: int = 0


def tree_rss_bytes(process: psutil.Process, children: list[psutil.Process] | None = None) -> int:
    """Resident set size of a process plus its descendants, in bytes: ``children`` when
    given (as :func:`descendants` found them a moment ago), else all of them, searched for
    now. Processes that exit while being measured are left out.
    """
    import psutil

    try:
        total = process.memory_info().rss
    except psutil.Error:
        return 0
    for child in descendants(process) if children is None else children:
        try:
            total += child.memory_info().rss
        except psutil.Error:
            pass
    return total


def descendants(process: psutil.Process) -> list[psutil.Process]:
    """The descendants of ``process`` (none when it has exited). The search reads every
    process of the system (1-3 ms of CPU, against 0.02 ms for one RSS): a sampler does it
    every ``CHILDREN_SEARCH_INTERVAL`` seconds, not at every sample."""
    import psutil

    try:
        return process.children(recursive=True)
    except psutil.Error:
        return []


def _maxrss_bytes(who: int) -> int:
    if resource is None:  # pragma: no cover
        return 0
    value = resource.getrusage(who).ru_maxrss
    # kibibytes on Linux and the BSDs, bytes on macOS
    return int(value) if sys.platform == "darwin" else int(value) * 1024


#: blocks at least this large are mapped on their own and given back to the system when
#: freed (glibc's default threshold grows with every large block freed, up to 32 MiB, and
#: then keeps freed blocks below it: the mesh's temporaries would stay counted in the RSS)
LARGE_BLOCK_BYTES = 4 << 20


@functools.lru_cache(maxsize=1)
def _libc() -> Any:
    """The C library when it is glibc's (it has ``mallopt`` and ``malloc_trim``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None  # (musl has neither)


def release_freed_memory_promptly() -> bool:
    """Have the C allocator return large freed blocks to the system (glibc only): the peak
    memory then measures what a run holds, not what it once held. Process-wide, so it is
    the command's (and its workers') choice, not the library's. Returns whether it applied."""
    libc = _libc()
    m_mmap_threshold = -3
    return libc is not None and bool(libc.mallopt(m_mmap_threshold, LARGE_BLOCK_BYTES))


def return_free_pages() -> None:
    """Give the C allocator's free pages back to the system (glibc's ``malloc_trim``),
    where a stage has just freed many mid-sized arrays: they are below the threshold of
    :func:`release_freed_memory_promptly`, and the free chunks they leave between live
    ones would otherwise stay counted in the RSS while the next stage allocates anew.
    A no-op elsewhere; costs about a millisecond."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


#: seconds between two searches for the process's children while sampling (see
#: :func:`descendants`): at every sample of 0.02 s they would cost a tenth of a core for the
#: whole run; children that live less than this are still counted through ``RUSAGE_CHILDREN``
CHILDREN_SEARCH_INTERVAL = 0.5


class TreeRss:
    """The RSS of a process and its descendants, sampled as often as wanted: the
    descendants are searched for again every ``CHILDREN_SEARCH_INTERVAL`` seconds (the first
    call searches), or when a call asks."""

    def __init__(self, process: psutil.Process) -> None:
        self.process = process
        self._children: list[psutil.Process] = []
        self._next_search = 0.0

    def __call__(self, search_children: bool | None = None) -> int:
        """Tree RSS in bytes; ``search_children`` True or False overrides the schedule."""
        now = time.monotonic()
        if search_children or (search_children is None and now >= self._next_search):
            self._children = descendants(self.process)
            self._next_search = now + CHILDREN_SEARCH_INTERVAL
        return tree_rss_bytes(self.process, self._children)


class PeakMemoryMonitor:
    """Peak resident memory of this process and its children while the block runs.

    A background thread sums the RSS of the process and all its descendants every
    ``interval`` seconds (looking for new descendants every ``CHILDREN_SEARCH_INTERVAL``
    seconds; :meth:`sample` looks at once). On exit ``getrusage`` is read as well: ``RUSAGE_SELF``
    gives this process's lifetime peak and ``RUSAGE_CHILDREN`` the peak of the largest
    child that has exited and been waited for, which catches short-lived children the
    sampler missed. Each counts only if it grew while the block ran: a lifetime peak
    that predates the block is not the block's (on Linux a process started by a large
    parent inherits the parent's ``ru_maxrss`` through fork and exec).

    Parameters
    ----------
    interval : float
        Seconds between samples.

    Attributes
    ----------
    sampled_peak_bytes : int
        Largest sampled sum of RSS over the process tree.
    maxrss_self_bytes, maxrss_children_bytes : int
        ``ru_maxrss`` of ``RUSAGE_SELF`` and ``RUSAGE_CHILDREN`` at exit, or 0 when it
        did not grow during the block.
    samples : int
        Number of samples taken.

    Examples
    --------
    ::

        with PeakMemoryMonitor() as mem:
            run()
        print(mem.peak_mb)
    """

    def __init__(self, interval: float = 0.02) -> None:
        if interval <= 0:
            raise ValueError(f"interval must be positive, got {interval}")
        self.interval = interval
        self.sampled_peak_bytes = 0
        self.maxrss_self_bytes = 0
        self.maxrss_children_bytes = 0
        self.samples = 0
        import psutil

        self._process = psutil.Process(os.getpid())
        self._tree = TreeRss(self._process)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def peak_bytes(self) -> int:
        """The largest of the sampled tree peak and both ``ru_maxrss`` values."""
        return max(self.sampled_peak_bytes, self.maxrss_self_bytes, self.maxrss_children_bytes)

    @property
    def peak_mb(self) -> float:
        """``peak_bytes`` in mebibytes (2**20 bytes)."""
        return self.peak_bytes / _MIB

    def sample(self) -> int:
        """Take one sample now (the children searched for again); returns the current tree
        RSS in bytes."""
        return self._sample(search_children=True)

    def _sample(self, search_children: bool | None) -> int:
        rss = self._tree(search_children)
        with self._lock:
            self.samples += 1
            if rss > self.sampled_peak_bytes:
                self.sampled_peak_bytes = rss
        return rss

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample(search_children=None)  # (on the tree's schedule)

    def __enter__(self) -> PeakMemoryMonitor:
        if resource is not None:
            self._maxrss_at_start = (_maxrss_bytes(resource.RUSAGE_SELF), _maxrss_bytes(resource.RUSAGE_CHILDREN))
        # the children are searched for by the sampling thread, from its first sample on: a
        # search reads every process's status (milliseconds), and a short run has none
        self._tree = TreeRss(self._process)
        self._sample(search_children=False)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="PeakMemoryMonitor", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._sample(search_children=False)  # (the children the thread found; exited ones count by ru_maxrss)
        if resource is not None:
            start_self, start_children = getattr(self, "_maxrss_at_start", (0, 0))
            end_self = _maxrss_bytes(resource.RUSAGE_SELF)
            end_children = _maxrss_bytes(resource.RUSAGE_CHILDREN)
            self.maxrss_self_bytes = end_self if end_self > start_self else 0
            self.maxrss_children_bytes = end_children if end_children > start_children else 0


class RunTimer:
    """Wall time, CPU time of the process and its children, and time spent in named phases.

    CPU time comes from ``os.times()``: user plus system time of this process and of
    its children that have exited and been waited for. Phase times (``"read"``,
    ``"write"``, ...) are wall-clock seconds accumulated inside :meth:`phase` blocks.
    """

    def __init__(self) -> None:
        self._wall0 = time.perf_counter()
        self._cpu0 = self._cpu_now()
        self.phases: dict[str, float] = {}

    @staticmethod
    def _cpu_now() -> float:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system

    @property
    def wall_time_s(self) -> float:
        """Seconds since the timer was created."""
        return time.perf_counter() - self._wall0

    @property
    def cpu_time_s(self) -> float:
        """CPU seconds (process and waited-for children) since the timer was created."""
        return self._cpu_now() - self._cpu0

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Add the wall time of the block to phase ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` to phase ``name`` (for time measured elsewhere, e.g. in a worker)."""
        self.phases[name] = self.phases.get(name, 0.0) + seconds


def _version() -> str:
    from . import __version__  # late: the package imports this module's users

    return __version__


@dataclass
class RunStats:
    """Statistics of one run, serialisable to JSON.

    Attributes
    ----------
    points : int
        Vertices in the input.
    points_used : int
        Vertices that took part in meshing.
    points_dropped : int
        Vertices left out (non-finite coordinates, duplicates).
    points_filtered : int
        Vertices left out by ``--classes`` / ``--returns`` (counted in ``points``,
        neither meshed nor written).
    triangles : int
        Faces written.
    slices : int
        Spatial slices (1 for an in-core run).
    diameters : list of float
        Ball diameters of the pivoting passes.
    points_reached : list of int
        Points each pass gave their first face (in core; empty for a streamed run).
    points_inserted : int
        Points no ball reached, inserted into the faces they lie on (in core).
    holes_filled : int
        Boundary loops closed by hole filling.
    normals_source : str
        ``"input"`` (the input's normals), ``"estimated"``, or ``"scanner"`` (a scan set's
        normals estimated towards each scan's scanner).
    orientation : str
        Which way the normals face: ``"up"``, ``"outward"``, ``"viewpoint"`` or
        ``"scanner"``, or ``"input"`` for the input's normals as given.
    height_field : bool
        The cloud was meshed as a height field seen from above (every face facing up).
    io_time_s : dict of str to float
        Wall seconds spent reading (``"read"``) and writing (``"write"``).
    cpu_time_s : float
        CPU seconds of the process and its children.
    wall_time_s : float
    peak_memory_mb : float
        Peak resident memory of the process tree, in mebibytes (2**20 bytes).
    version : str
        hybrid_mesher version.
    """

    points: int = 0
    points_used: int = 0
    points_dropped: int = 0
    points_filtered: int = 0
    triangles: int = 0
    slices: int = 1
    diameters: list[float] = field(default_factory=list)
    points_reached: list[int] = field(default_factory=list)
    points_inserted: int = 0
    holes_filled: int = 0
    normals_source: str = ""
    orientation: str = ""
    height_field: bool = False
    io_time_s: dict[str, float] = field(default_factory=lambda: {"read": 0.0, "write": 0.0})
    cpu_time_s: float = 0.0
    wall_time_s: float = 0.0
    peak_memory_mb: float = 0.0
    version: str = field(default_factory=_version)

    @property
    def faces_per_point(self) -> float:
        """Triangles per used point (about 2 for a closed, well-sampled surface)."""
        return self.triangles / self.points_used if self.points_used else 0.0

    def record(self, timer: RunTimer | None = None, monitor: PeakMemoryMonitor | None = None) -> RunStats:
        """Copy times from ``timer`` and peak memory from ``monitor``; returns ``self``."""
        if timer is not None:
            self.wall_time_s = timer.wall_time_s
            self.cpu_time_s = timer.cpu_time_s
            self.io_time_s = {"read": timer.phases.get("read", 0.0), "write": timer.phases.get("write", 0.0)}
        if monitor is not None:
            self.peak_memory_mb = monitor.peak_mb
        return self

    def to_dict(self) -> dict:
        """Plain dict of all fields (a subclass's too) plus ``faces_per_point``."""
        d = asdict(self)
        d["faces_per_point"] = self.faces_per_point
        return d

    def to_json(self, indent: int | None = 2) -> str:
        """JSON text of :meth:`to_dict`, keys in field order (the README's example prints it)."""
        return json.dumps(self.to_dict(), indent=indent)

    def summary(self) -> dict[str, Any]:
        """The :class:`RunStats` fields plus ``faces_per_point``, whatever the subclass.

        The in-core and the streamed run return different subclasses; this is the
        part they share, with the keys of :data:`SUMMARY_KEYS` in that order.
        """
        d = {f.name: getattr(self, f.name) for f in fields(RunStats)}
        d["diameters"] = [float(x) for x in self.diameters]
        d["points_reached"] = [int(x) for x in self.points_reached]
        d["io_time_s"] = dict(self.io_time_s)
        d["faces_per_point"] = self.faces_per_point
        return d

    def format_report(self, extra: Sequence[tuple[str, str]] = (), memory_limit_bytes: int | None = None) -> str:
        """A compact two-column text table, one quantity per line.

        Parameters
        ----------
        extra : sequence of (name, value)
            Rows put in front (e.g. the files of the run).
        memory_limit_bytes : int, optional
            A limit to show next to the peak memory (and whether it was exceeded).
        """
        peak = f"{self.peak_memory_mb:.1f} MiB"
        if memory_limit_bytes is not None:
            over = ", exceeded" if self.peak_memory_mb * _MIB > memory_limit_bytes else ""
            peak += f" (limit {memory_limit_bytes / _MIB:.1f} MiB{over})"
        io = self.io_time_s
        diam = ", ".join(f"{d:.4g}" for d in self.diameters) or "-"
        if self.points_reached:
            reached = ", ".join(f"{k:,}" for k in self.points_reached)
            diam += f" (points reached {reached}; {self.points_inserted:,} inserted)"
        filtered = f"{self.points_filtered:,} filtered out, " if self.points_filtered else ""
        rows = list(extra) + [
            ("points", f"{self.points:,} read, {filtered}{self.points_used:,} used, {self.points_dropped:,} dropped"),
            ("triangles", f"{self.triangles:,} ({self.faces_per_point:.2f} per point)"),
            ("slices", f"{self.slices}"),
            ("diameters", diam),
            ("holes filled", f"{self.holes_filled:,}"),
            ("normals", _normals_row(self.normals_source, self.orientation) + (", height field" * self.height_field)),
            ("I/O time", f"read {io.get('read', 0.0):.2f} s, write {io.get('write', 0.0):.2f} s"),
            ("CPU time", f"{self.cpu_time_s:.2f} s"),
            ("wall time", f"{self.wall_time_s:.2f} s"),
            ("peak memory", peak),
            ("version", self.version),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


#: how the report names each orientation rule
_ORIENTATION_WORDS = {
    "up": "facing up",
    "outward": "facing outwards",
    "viewpoint": "facing the viewpoint",
    "scanner": "facing their scanners",
    "input": "as given",
}


def _normals_row(source: str, orientation: str) -> str:
    """``estimated, facing up`` and the like; ``-`` when nothing is known."""
    words = [w for w in (source, _ORIENTATION_WORDS.get(orientation, orientation)) if w]
    return ", ".join(dict.fromkeys(words)) or "-"


#: keys of :meth:`RunStats.summary`, in order
SUMMARY_KEYS = tuple(f.name for f in fields(RunStats)) + ("faces_per_point",)


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented JSON through a temporary file renamed at the end.

    Parameters
    ----------
    path : str or path-like
    data : JSON-serialisable object

    Raises
    ------
    OutputError
        The file cannot be written; nothing is left behind.
    """
    from .errors import OutputError  # late, like _version: keeps this module import-light

    from .io.ply_writer import output_target

    path = os.fspath(path)
    target = output_target(path)  # through a symlink; never over a device or a FIFO
    folder = os.path.dirname(os.path.abspath(target))
    text = json.dumps(data, indent=2) + "\n"
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(target)}.", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except OSError as e:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        problem = "permission denied" if isinstance(e, PermissionError) else (e.strerror or str(e))
        raise OutputError(f"{path}: cannot write: {problem[0].lower() + problem[1:]}") from None


def format_duration(seconds: float) -> str:
    """``m:ss`` below an hour, ``h:mm:ss`` above (seconds rounded down)."""
    s = max(0, int(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class ProgressLine:
    """A progress callback ``(stage, done, total)`` that keeps one line up to date on a terminal.

    Each call rewrites the line with a carriage return: the stage, ``done/total``,
    the percentage, the time spent in the stage and, while the stage is not done, an
    estimate of the time left (the stage's mean time per step so far times the steps
    left). A stage starts when the previous one last reported, since stages report
    after each step, not before the first.

    Parameters
    ----------
    stream : text stream
        Where the line goes (a terminal).
    clock : callable
        Seconds, monotonic; replaceable in tests.
    min_interval : float
        Seconds between two redraws of the same stage; the last step is always drawn.

    Examples
    --------
    >>> line = ProgressLine(sys.stderr)  # doctest: +SKIP
    >>> mesh_file_streaming(src, out, progress=line); line.clear()  # doctest: +SKIP
    """

    def __init__(self, stream: TextIO, clock: Callable[[], float] = time.monotonic, min_interval: float = 0.1) -> None:
        self.stream = stream
        self.clock = clock
        self.min_interval = min_interval
        self._stage: str | None = None
        self._stage_t0 = self._last_event = clock()
        self._last_draw = -float("inf")
        self._width = 0

    def format(self, stage: str, done: int, total: int, now: float) -> str:
        """The text of the line for this state (no carriage return)."""
        elapsed = now - self._stage_t0
        text = f"{stage} {done}/{total}"
        if total > 0:
            text += f" ({100.0 * done / total:.0f}%)"
        text += f", {format_duration(elapsed)}"
        if 0 < done < total:
            text += f", ETA {format_duration(elapsed / done * (total - done))}"
        return text

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = self.clock()
        if stage != self._stage:
            self._stage, self._stage_t0 = stage, self._last_event
            self._last_draw = -float("inf")
        self._last_event = now
        if done < total and now - self._last_draw < self.min_interval:
            return
        self._last_draw = now
        text = self.format(stage, done, total, now)
        self._draw(text.ljust(self._width))
        self._width = len(text)

    def _draw(self, text: str) -> None:
        try:
            self.stream.write("\r" + text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken terminal must not fail the run
            pass

    def show(self, text: str) -> None:
        """Draw ``text`` on the line instead of a stage (empty: blank it); the next stage
        redraws over it."""
        if not text:
            self.clear()
            return
        self._draw(text.ljust(self._width))
        self._width = len(text)
        self._last_draw = -float("inf")

    def clear(self) -> None:
        """Blank the line (before other output, and at the end); the next call draws it again."""
        if self._width:
            self._draw(" " * self._width + "\r")
            self._width = 0
