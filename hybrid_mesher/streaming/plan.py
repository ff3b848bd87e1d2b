"""Slice plans: where the slabs of a streamed run are cut, and how many there are.

The cloud is cut into slabs along its longest axis. Slice ``i`` *owns* the points of
its core ``[edges[i], edges[i+1])`` (the last core is closed), and holds as well the
points of an overlap band of width ``overlap`` on both sides, so that meshing near a
core boundary sees the neighbours' points. Planning is pure arithmetic on bounds and
on a coarse histogram gathered by one streaming pass (:func:`scan_bounds`); bucketing
the points into slice files is :mod:`~hybrid_mesher.streaming.workspace`'s.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil

from ..errors import ConfigError, InputError, literal
from ..io.inputs import open_source
from .bounds import AxisHistogram, Bounds

__all__ = [
    "SlicePlan",
    "DEFAULT_MEMORY_SHARE",
    "MAX_SLICES",
    "BYTES_PER_POINT",
    "BASELINE_BYTES",
    "WORKER_BASELINE_BYTES",
    "OVERLAP_DIAMETERS",
    "MIN_CORE_OVERLAPS",
    "default_memory_limit",
    "plan_slices",
    "plan_slices_from_histogram",
    "plan_run",
    "run_centre",
    "needs_streaming",
]

logger = logging.getLogger(__name__)

#: share of the currently available memory used when no memory limit is given
DEFAULT_MEMORY_SHARE = 0.5
#: upper bound on the number of slices a plan may have
MAX_SLICES = 10_000

#: peak memory per point held in a slice while it is meshed (points, normals, neighbour
#: search, pivoting state, hole filling), measured on closed surfaces and scans
BYTES_PER_POINT = 850
#: memory the interpreter, numpy, scipy and the compiled kernels take before any data
BASELINE_BYTES = 220 * 2**20
#: resident memory of one worker process before it holds a slice (its own interpreter,
#: numpy, scipy and compiled kernels; shared library pages count in every process's RSS)
WORKER_BASELINE_BYTES = 190 * 2**20
#: width of the overlap band in largest ball diameters: pivoting needs one diameter of context,
#: normal estimation its neighbourhoods, and faces near a seam the mesh a little beyond
OVERLAP_DIAMETERS = 3.0
#: smallest core width, in overlaps: a point then lies in at most two slices, and slices
#: of one parity (meshed at the same time) never share a point
MIN_CORE_OVERLAPS = 2.0


# --------------------------------------------------------------------------- memory


def default_memory_limit(share: float = DEFAULT_MEMORY_SHARE) -> int:
    """The memory budget used when none is given: ``share`` of the memory available now.

    Parameters
    ----------
    share : float
        Fraction in (0, 1] of ``psutil.virtual_memory().available``.

    Returns
    -------
    int
        Bytes.
    """
    return int(share * psutil.virtual_memory().available)


# --------------------------------------------------------------------------- plans


@dataclass(frozen=True, eq=False)
class SlicePlan:
    """Slabs along one axis: cores that tile the bounds, plus an overlap band.

    Attributes
    ----------
    axis : int
        0, 1 or 2: the axis the slabs cut (the longest extent of the bounds).
    edges : (n_slices + 1,) float64
        Strictly increasing core boundaries; ``edges[0]`` and ``edges[-1]`` are the
        bounds' low and high coordinates on ``axis``. Read-only.
    overlap : float
        Width of the band added on both sides of each core (>= 0).

    Notes
    -----
    The core of slice ``i`` is ``edges[i] <= c < edges[i+1]``, except the last one,
    which also contains ``edges[-1]``. Coordinates outside the bounds belong to the
    nearest end slice. The extended range of slice ``i`` is
    ``lower[i] <= c <= upper[i]`` with ``lower = edges[:-1] - overlap`` and
    ``upper = edges[1:] + overlap`` (computed once, so membership tests agree exactly
    everywhere); end slices extend without limit outwards.
    """

    axis: int
    edges: np.ndarray
    overlap: float

    def __post_init__(self) -> None:
        edges = np.array(self.edges, dtype=np.float64)  # own copy
        if edges.ndim != 1 or len(edges) < 2 or not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
            raise ConfigError("slice edges must be a finite, strictly increasing sequence of at least 2 values")
        if not (math.isfinite(self.overlap) and self.overlap >= 0):
            raise ConfigError(f"slice overlap must be a finite number >= 0, got {self.overlap!r}")
        if self.axis not in (0, 1, 2):
            raise ConfigError(f"slice axis must be 0, 1 or 2, got {self.axis!r}")
        edges.flags.writeable = False
        lower = edges[:-1] - self.overlap
        upper = edges[1:] + self.overlap
        lower[0], upper[-1] = -np.inf, np.inf
        lower.flags.writeable = False
        upper.flags.writeable = False
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "overlap", float(self.overlap))
        object.__setattr__(self, "_lower", lower)
        object.__setattr__(self, "_upper", upper)

    @property
    def n_slices(self) -> int:
        """Number of slices."""
        return len(self.edges) - 1

    def core_range(self, i: int) -> tuple[float, float]:
        """``(lo, hi)`` of the core of slice ``i`` (half-open, closed for the last slice)."""
        return float(self.edges[i]), float(self.edges[i + 1])

    def extended_range(self, i: int) -> tuple[float, float]:
        """``(lo, hi)`` of the extended range of slice ``i`` (closed; infinite at the ends)."""
        return float(self._lower[i]), float(self._upper[i])

    def slice_of(self, coord: np.ndarray) -> np.ndarray:
        """Index of the slice whose core owns each coordinate.

        Parameters
        ----------
        coord : (k,) float
            Coordinates along ``axis``.

        Returns
        -------
        (k,) int64
            In ``[0, n_slices)``.
        """
        idx = np.searchsorted(self.edges, np.asarray(coord, dtype=np.float64), side="right") - 1
        return np.clip(idx, 0, self.n_slices - 1).astype(np.int64, copy=False)

    def slices_touching(self, coord: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slices whose extended range holds each coordinate (``coord`` as in :meth:`slice_of`):
        a contiguous run ``first..last``.

        Returns
        -------
        first, last : (k,) int64
            Inclusive slice index range; ``first <= slice_of(coord) <= last``.
        """
        c = np.asarray(coord, dtype=np.float64)
        # extended ranges are intervals with increasing ends, so the set is contiguous
        first = np.searchsorted(self._upper, c, side="left")
        last = np.searchsorted(self._lower, c, side="right") - 1
        return first.astype(np.int64, copy=False), last.astype(np.int64, copy=False)


def _check_plan_args(n_points: int, n_slices: int | None, memory_limit_bytes: int | None,
                     bytes_per_point: float, overlap: float) -> None:
    if n_points < 0:
        raise ConfigError(f"point count must be >= 0, got {n_points}")
    if n_slices is not None and not (1 <= n_slices <= MAX_SLICES):
        raise ConfigError.naming(f"$n_slices must be between 1 and {MAX_SLICES}, got {literal(n_slices)}")
    if memory_limit_bytes is not None and memory_limit_bytes < 1:
        raise ConfigError.naming(f"$memory_limit must be positive, got {literal(memory_limit_bytes)}")
    if not (math.isfinite(bytes_per_point) and bytes_per_point > 0):
        raise ConfigError(f"bytes per point must be positive, got {bytes_per_point!r}")
    if not (math.isfinite(overlap) and overlap >= 0):
        raise ConfigError(f"slice overlap must be a finite number >= 0, got {overlap!r}")


def _longest_axis(lo: np.ndarray, hi: np.ndarray) -> tuple[int, float, float]:
    lo = np.asarray(lo, dtype=np.float64).reshape(3)
    hi = np.asarray(hi, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise ConfigError(f"slice bounds must be finite with hi >= lo, got lo={lo.tolist()} hi={hi.tolist()}")
    axis = int(np.argmax(hi - lo))  # first of equal extents: deterministic
    return axis, float(lo[axis]), float(hi[axis])


def _make_plan(axis: int, a: float, b: float, interior: np.ndarray, overlap: float) -> SlicePlan:
    """Plan over ``[a, b]`` from candidate interior edges; ones rounding made equal are dropped."""
    if b <= a:
        # every point at one coordinate: one slice, whose closed core still holds them
        return SlicePlan(axis, np.array([a, np.nextafter(a, np.inf)]), overlap)
    interior = np.unique(interior[(interior > a) & (interior < b)])  # sorted, strictly increasing
    return SlicePlan(axis, np.concatenate([[a], interior, [b]]), overlap)


def plan_slices(
    lo: np.ndarray,
    hi: np.ndarray,
    n_points: int,
    *,
    n_slices: int | None = None,
    memory_limit_bytes: int | None = None,
    bytes_per_point: float,
    overlap: float,
) -> SlicePlan:
    """Equal-width slabs along the longest axis of the bounds.

    With ``n_slices`` given it is used as is. Otherwise the count is the smallest one
    for which a slice (core plus both overlap bands) fits the memory limit, assuming
    points spread evenly along the axis; with neither, one slice.

    Parameters
    ----------
    lo, hi : (3,) float
        Bounds of the cloud.
    n_points : int
        Points in the cloud.
    n_slices : int, optional
        Number of slices, 1 to ``MAX_SLICES``; takes precedence over the memory limit.
    memory_limit_bytes : int, optional
        Memory a slice may use.
    bytes_per_point : float
        Peak memory needed per point held in a slice (reading plus meshing).
    overlap : float
        Overlap band width, in coordinate units, >= 0.

    Returns
    -------
    SlicePlan

    Raises
    ------
    ConfigError
        Invalid arguments, or a memory limit too small for even the overlap bands.
    """
    _check_plan_args(n_points, n_slices, memory_limit_bytes, bytes_per_point, overlap)
    axis, a, b = _longest_axis(lo, hi)
    length = b - a
    if n_slices is None:
        n_slices = 1
        if memory_limit_bytes is not None and length > 0 and n_points * bytes_per_point > memory_limit_bytes:
            # points per slice ~ n/s (core) + 2 n overlap / length (bands) must fit
            room = memory_limit_bytes / bytes_per_point - 2.0 * n_points * overlap / length
            if room <= 0:
                raise ConfigError.naming(
                    f"$memory_limit of {memory_limit_bytes} bytes is too small: the overlap bands alone "
                    f"(width {overlap:g}) hold about {2.0 * n_points * overlap / length:.0f} points"
                )
            n_slices = math.ceil(n_points / room)
            if n_slices > MAX_SLICES:
                raise ConfigError.naming(
                    f"$memory_limit of {memory_limit_bytes} bytes would need {n_slices} slices "
                    f"(at most {MAX_SLICES})"
                )
    plan = _make_plan(axis, a, b, a + length * (np.arange(1, n_slices) / n_slices), overlap)
    logger.debug("plan: %d slices along axis %d, overlap %g", plan.n_slices, axis, overlap)
    return plan


def _quantile_edges(hist: AxisHistogram, n: int, s: int) -> np.ndarray:
    """Interior edges at the ``i / s`` quantiles, linear within a histogram bin.

    Returns
    -------
    (s - 1,) float64
    """
    counts = hist.counts
    cum = np.cumsum(counts)
    q = n * (np.arange(1, s, dtype=np.float64) / s)
    j = np.searchsorted(cum, q, side="left")  # first bin whose cumulative count reaches q
    j = np.minimum(j, len(counts) - 1)
    before = cum[j] - counts[j]
    frac = (q - before) / np.maximum(counts[j], 1)
    return hist.start + hist.width * (j + np.clip(frac, 0.0, 1.0))


def _widen_cores(a: float, b: float, interior: np.ndarray, min_core: float) -> np.ndarray:
    """Interior edges moved as little as needed for every core to be ``min_core`` wide.

    A forward pass pushes each edge to at least ``min_core`` past the previous one (and
    the low end), a backward pass pulls it to at least ``min_core`` before the next one
    (and the high end); the result is feasible when ``(len(interior) + 1) * min_core``
    fits in ``[a, b]``. Both passes are running maxima / minima of ``edge - j min_core``.

    Parameters
    ----------
    a, b : float
        Low and high end of the axis.
    interior : (s - 1,) float64
        Increasing interior edges.
    min_core : float

    Returns
    -------
    (s - 1,) float64
    """
    if min_core <= 0 or len(interior) == 0:
        return interior
    s = len(interior) + 1
    j = np.arange(1, s, dtype=np.float64)
    step = j * min_core
    forward = np.maximum(np.maximum.accumulate(interior - step), a) + step
    back = np.minimum(np.minimum.accumulate((forward - step)[::-1])[::-1], b - s * min_core) + step
    return back


def _window_max(cdf_x: np.ndarray, cdf_y: np.ndarray, width: float) -> float:
    """Largest estimated count in a window ``[x, x + width]`` starting at a bin edge."""
    return float(np.max(np.interp(cdf_x + width, cdf_x, cdf_y) - cdf_y))


def _count_for_memory(
    hist: AxisHistogram, n: int, a: float, b: float, cap: float, overlap: float, min_core: float, widest: int,
    interior_edges: Callable[[int], np.ndarray], label: str,
) -> int:
    """The fewest slices (at least 2) whose fullest one holds at most ``cap`` points,
    estimated from the histogram.

    Raises
    ------
    ConfigError
        The densest window alone does not fit, or no count up to ``widest`` does;
        ``label`` names the limit in the message (a :meth:`ConfigError.naming` template).
    """
    cdf_x = hist.edges
    cdf_y = np.concatenate([[0.0], np.cumsum(hist.counts, dtype=np.float64)])
    # any window of width 2*overlap (plus the narrowest core) lies inside some slice's extended range
    densest = _window_max(cdf_x, cdf_y, 2.0 * overlap + min_core)
    if densest > cap:
        what = (
            f"an overlap band pair (width {2 * overlap:g})" if min_core == 0 else
            f"the narrowest slice (core {min_core:g} and overlap bands {overlap:g})"
        )
        raise ConfigError.naming(f"{label} is too small: {what} holds about {densest:.0f} points, room is for {cap:.0f}")
    s = max(2, math.ceil(n / cap))
    while True:
        if s > widest:
            raise ConfigError.naming(
                f"{label} would need more than {widest} slices with overlap {overlap:g}"
                + ("" if min_core == 0 else f" and cores at least {min_core:g} wide")
            )
        edges = np.concatenate([[a], interior_edges(s), [b]])
        held = np.interp(edges[1:] + overlap, cdf_x, cdf_y) - np.interp(edges[:-1] - overlap, cdf_x, cdf_y)
        if held.max() <= cap:
            return s
        s += 1


def plan_slices_from_histogram(
    bounds: Bounds,
    *,
    n_slices: int | None = None,
    memory_limit_bytes: int | None = None,
    bytes_per_point: float,
    overlap: float,
    min_core: float = 0.0,
    limit_label: str | None = None,
) -> SlicePlan:
    """Slabs along the longest axis holding about equal numbers of points.

    Core edges are placed at the quantiles of the axis coordinate, interpolated
    linearly within histogram bins, then moved as little as needed to make every core
    at least ``min_core`` wide. Without ``n_slices`` the count is the smallest for
    which the fullest slice (core plus overlap bands, estimated from the histogram)
    fits the memory limit; with neither, one slice.

    Parameters
    ----------
    bounds : Bounds
        From :func:`~hybrid_mesher.streaming.bounds.scan_bounds`.
    n_slices, memory_limit_bytes, bytes_per_point, overlap
        As in :func:`plan_slices`. The plan has fewer than ``n_slices`` slices when
        quantiles coincide (a histogram bin cannot be split finer than it is).
    min_core : float
        Smallest core width, >= 0. Fewer slices than ``n_slices`` are planned when
        the axis is shorter than ``n_slices * min_core``.
    limit_label : str, optional
        How the messages name the memory limit, as a :meth:`ConfigError.naming` template
        (``$memory_limit`` names the option); default
        ``"$memory_limit of {memory_limit_bytes} bytes"``.

    Returns the :class:`SlicePlan`; raises :class:`ConfigError` for invalid arguments, or
    when no slice count up to ``MAX_SLICES`` fits the memory limit.
    """
    n = bounds.n_finite
    _check_plan_args(n, n_slices, memory_limit_bytes, bytes_per_point, overlap)
    if not (math.isfinite(min_core) and min_core >= 0):
        raise ConfigError(f"smallest core width must be a finite number >= 0, got {min_core!r}")
    axis, a, b = _longest_axis(bounds.lo, bounds.hi)
    hist = bounds.histograms[axis]
    if b <= a or hist.width == 0.0 or n == 0:
        return _make_plan(axis, a, b, np.empty(0), overlap)
    # the most slices whose cores can all be min_core wide
    widest = MAX_SLICES if min_core == 0 else int(max(1, min(MAX_SLICES, math.floor((b - a) / min_core))))

    def interior_edges(s: int) -> np.ndarray:
        return _widen_cores(a, b, _quantile_edges(hist, n, s), min_core)

    if n_slices is None:
        n_slices = 1
        if memory_limit_bytes is not None and n * bytes_per_point > memory_limit_bytes:
            label = limit_label or f"$memory_limit of {memory_limit_bytes} bytes"
            n_slices = _count_for_memory(hist, n, a, b, memory_limit_bytes / bytes_per_point, overlap, min_core,
                                         widest, interior_edges, label)
    if n_slices > widest:
        logger.debug("%d slices planned instead of %d: cores must be at least %g wide", widest, n_slices, min_core)
        n_slices = widest
    plan = _make_plan(axis, a, b, interior_edges(n_slices), overlap)
    logger.debug("balanced plan: %d slices along axis %d, overlap %g", plan.n_slices, axis, overlap)
    return plan


# --------------------------------------------------------------------------- the run's plan


def plan_run(bounds: Bounds, overlap: float, n_slices: int | None, limit: int, workers: int,
             slice_memory: int | None = None, min_slices: int = 1) -> tuple[SlicePlan, int]:
    """The slice plan of a streamed run and the number of processes to mesh it with.

    With a slice count given it is the plan (with cores at least ``MIN_CORE_OVERLAPS``
    overlaps wide). With ``slice_memory`` (an executor's workers: bytes one task may
    use) each slice fits in it besides a worker's baseline, and there are at least
    ``min_slices`` when the cloud is long enough. Otherwise the memory limit is shared
    by all processes: each worker's baseline, and ``workers`` slices at the same time;
    when that leaves too little room, fewer workers are used.

    Parameters
    ----------
    bounds : Bounds
    overlap : float
        Overlap band width.
    n_slices : int, optional
        The slice count asked for.
    limit : int
        Bytes all processes of the run may use together.
    workers : int
        Processes asked for.
    slice_memory : int, optional
        Bytes one task of an executor's workers may use (then ``limit`` is not used).
    min_slices : int
        Fewest slices with ``slice_memory`` (when the cloud is long enough).

    Returns
    -------
    plan : SlicePlan
    workers : int
        ``workers``, or fewer when the memory limit has no room for them.

    Raises
    ------
    ConfigError
        No plan fits the memory.
    """
    common = {"bytes_per_point": BYTES_PER_POINT, "overlap": overlap, "min_core": MIN_CORE_OVERLAPS * overlap}
    if n_slices is not None:
        return plan_slices_from_histogram(bounds, n_slices=n_slices, **common), workers
    if slice_memory is not None:
        return _plan_for_workers(bounds, slice_memory, min_slices, common), workers
    if limit <= BASELINE_BYTES:
        raise ConfigError.naming(
            f"$memory_limit of {limit} bytes is too small: the program itself needs about "
            f"{BASELINE_BYTES // 2**20} MiB"
        )
    error: ConfigError | None = None
    for w in range(workers, 0, -1):
        room = limit - BASELINE_BYTES - (w * WORKER_BASELINE_BYTES if w > 1 else 0)
        if room <= 0:
            continue
        share = max(1, room // w)
        # the planner names the limit the user gave, and the room it leaves a slice (the
        # last try, one process, has the most)
        label = (f"$memory_limit of {limit} bytes ({share} left for a slice after the program's own "
                 f"{BASELINE_BYTES // 2**20} MiB)")
        try:
            plan = plan_slices_from_histogram(bounds, memory_limit_bytes=share, limit_label=label, **common)
        except ConfigError as e:
            error = e
            continue
        if w < workers:
            logger.info("%d worker processes: the memory limit has no room for %d", w, workers)
        return plan, w
    assert error is not None
    raise error


def _plan_for_workers(bounds: Bounds, slice_memory: int, min_slices: int, common: dict) -> SlicePlan:
    """The plan whose slices each fit one task of an executor's workers (see :func:`plan_run`)."""
    room = slice_memory - WORKER_BASELINE_BYTES
    if room <= 0:
        raise ConfigError(
            f"the workers' memory limit leaves {slice_memory / 2**20:.0f} MiB per task, less than a worker's "
            f"own {WORKER_BASELINE_BYTES // 2**20} MiB"
        )
    label = (f"the workers' memory limit ({room} bytes per task after a worker's own "
             f"{WORKER_BASELINE_BYTES // 2**20} MiB)")
    plan = plan_slices_from_histogram(bounds, memory_limit_bytes=room, limit_label=label, **common)
    if plan.n_slices < min_slices:
        # a worker's memory may hold the whole cloud: smaller slices, so that every
        # worker has one in each round (the even slices, then the odd ones)
        plan = max(plan, plan_slices_from_histogram(bounds, n_slices=min_slices, **common),
                   key=lambda p: p.n_slices)
    return plan


def run_centre(bounds: Bounds) -> tuple[float, float, float]:
    """The rounded middle of the bounding box for coordinates beyond 1e3 (as the in-core
    run centres them), else 0: subtracted from every slice's points before meshing.

    Returns
    -------
    (3,) tuple of float
    """
    lo, hi = np.asarray(bounds.lo, np.float64), np.asarray(bounds.hi, np.float64)
    if max(np.abs(lo).max(), np.abs(hi).max()) <= 1e3:
        return (0.0, 0.0, 0.0)
    return tuple(float(c) for c in np.round(0.5 * (lo + hi), 0))


def needs_streaming(input_path: str | Path, memory_limit: int | None = None) -> bool:
    """True when meshing the whole file in memory would exceed the memory budget.

    Parameters
    ----------
    input_path : path
        A PLY or LAS/LAZ file (only its header is read).
    memory_limit : int, optional
        Bytes; default :func:`~hybrid_mesher.streaming.plan.default_memory_limit`.
    """
    try:
        n = open_source(input_path).n_vertices
    except InputError:
        return False  # the in-core reader reports the problem
    limit = memory_limit if memory_limit is not None else default_memory_limit()
    return BASELINE_BYTES + n * BYTES_PER_POINT > limit
