"""Spatial slices for the out-of-core path: planning, ownership, and bucketing to temp files.

The cloud is cut into slabs along its longest axis. Slice ``i`` *owns* the points of
its core ``[edges[i], edges[i+1])`` (the last core is closed), and holds as well the
points of an overlap band of width ``overlap`` on both sides, so that meshing near a
core boundary sees the neighbours' points. Planning is pure arithmetic on bounds (and
optionally a coarse histogram); bucketing is one streaming pass that appends each
point to the file of every slice whose extended range contains it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import psutil

from .errors import ConfigError, InputError, OutputError
from .io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource

__all__ = [
    "AxisHistogram",
    "Bounds",
    "SlicePlan",
    "SliceFile",
    "SliceData",
    "DEFAULT_MEMORY_SHARE",
    "HISTOGRAM_BINS",
    "MAX_SLICES",
    "parse_size",
    "default_memory_limit",
    "plan_slices",
    "plan_slices_from_histogram",
    "scan_bounds",
    "slice_workspace",
    "bucket_points",
    "load_slice",
    "record_dtype",
]

logger = logging.getLogger(__name__)

#: share of the currently available memory used when no memory limit is given
DEFAULT_MEMORY_SHARE = 0.5
#: bins of the per-axis histograms gathered by :func:`scan_bounds`
HISTOGRAM_BINS = 4096
#: upper bound on the number of slices a plan may have
MAX_SLICES = 10_000


# --------------------------------------------------------------------------- sizes

_UNITS = {
    "": 1, "b": 1,
    "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
    "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40,
    "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40,
}
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-zA-Z]*)\s*$")


def parse_size(text: str | int, *, option: str = "--memory-limit") -> int:
    """Parse a memory size such as ``"512MB"``, ``"1.5GiB"`` or ``"1000000"``.

    Units are case-insensitive: ``B``; decimal ``KB``, ``MB``, ``GB``, ``TB``
    (powers of 1000); binary ``KiB``, ``MiB``, ``GiB``, ``TiB`` and the one-letter
    ``K``, ``M``, ``G``, ``T`` (powers of 1024). A bare number is in bytes.

    Parameters
    ----------
    text : str or int
        The size; an int is taken as bytes.
    option : str
        Name used in error messages.

    Returns
    -------
    int
        Size in bytes, rounded to the nearest byte, at least 1.

    Raises
    ------
    ConfigError
        Unparseable text, unknown unit, or a size that is zero.
    """
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        if text < 1:
            raise ConfigError(f"{option} must be positive, got {text}")
        return int(text)
    m = _SIZE_RE.match(str(text))
    if not m:
        raise ConfigError(
            f"{option}: cannot read {text!r} as a size; expected a number with an optional unit, "
            "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"
        )
    value, unit = float(m.group(1)), m.group(2).lower()
    if unit not in _UNITS:
        raise ConfigError(
            f"{option}: unknown unit {m.group(2)!r} in {text!r}; use B, KB, MB, GB, TB, KiB, MiB, GiB or TiB"
        )
    size = round(value * _UNITS[unit])
    if size < 1:
        raise ConfigError(f"{option} must be positive, got {text!r}")
    return int(size)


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
        """Slices whose extended range holds each coordinate: a contiguous run ``first..last``.

        Parameters
        ----------
        coord : (k,) float
            Coordinates along ``axis``.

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
        raise ConfigError(f"--slices must be between 1 and {MAX_SLICES}, got {n_slices}")
    if memory_limit_bytes is not None and memory_limit_bytes < 1:
        raise ConfigError(f"--memory-limit must be positive, got {memory_limit_bytes}")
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
                raise ConfigError(
                    f"--memory-limit of {memory_limit_bytes} bytes is too small: the overlap bands alone "
                    f"(width {overlap:g}) hold about {2.0 * n_points * overlap / length:.0f} points"
                )
            n_slices = math.ceil(n_points / room)
            if n_slices > MAX_SLICES:
                raise ConfigError(
                    f"--memory-limit of {memory_limit_bytes} bytes would need {n_slices} slices "
                    f"(at most {MAX_SLICES})"
                )
    plan = _make_plan(axis, a, b, a + length * (np.arange(1, n_slices) / n_slices), overlap)
    logger.debug("plan: %d slices along axis %d, overlap %g", plan.n_slices, axis, overlap)
    return plan


@dataclass(frozen=True, eq=False)
class AxisHistogram:
    """Counts of a coordinate in equal bins over ``[start, start + width * len(counts)]``.

    Attributes
    ----------
    start : float
    width : float
        Bin width, a power of two.
    counts : (n_bins,) int64
        Points per bin; the last bin is closed.
    """

    start: float
    width: float
    counts: np.ndarray

    @property
    def edges(self) -> np.ndarray:
        """(n_bins + 1,) float64 bin boundaries."""
        return self.start + self.width * np.arange(len(self.counts) + 1)


class _GrowingHistogram:
    """Histogram of one coordinate over a grid that coarsens as the range grows.

    Bins are ``[k w, (k + 1) w)`` for integers ``k``, with ``w`` a power of two:
    dividing by ``w`` is exact, and doubling ``w`` merges bins ``k`` into ``k // 2``
    exactly. ``w`` is the smallest power of two (not below a floor set by the
    coordinates' magnitude) for which the data's bins fit in ``n_bins``, and the
    first bin is the one of the minimum. So the result depends only on the set of
    values, not on how they were chunked or ordered, and the data spans more than
    ``(n_bins - 1) / 2`` bins whenever ``w`` is above its floor. Counts are exact.
    """

    def __init__(self, n_bins: int) -> None:
        if n_bins < 4:
            raise ValueError("n_bins must be at least 4")
        self.n_bins = n_bins
        self.counts = np.zeros(n_bins, dtype=np.int64)
        self.origin = 0  # bin index k of counts[0]
        self.width = 0.0  # 0 until the first value
        self.lo = math.inf
        self.hi = -math.inf

    @staticmethod
    def _floor_width(magnitude: float) -> float:
        # 2**-50 of the magnitude's power of two, so bin indices stay far below 2**53;
        # never below the smallest normal float, so that it is not zero
        # (non-decreasing in the magnitude, which keeps the result order-independent)
        exponent = math.frexp(magnitude)[1] if magnitude > 0 else -1022
        return math.ldexp(1.0, max(exponent - 50, -1022))

    def _fits(self, w: float, lo: float, hi: float) -> bool:
        return math.floor(hi / w) - math.floor(lo / w) < self.n_bins

    def add(self, c: np.ndarray) -> None:
        if len(c) == 0:
            return
        lo = min(self.lo, float(c.min()))
        hi = max(self.hi, float(c.max()))
        w = max(self.width, self._floor_width(max(abs(lo), abs(hi))))
        while not self._fits(w, lo, hi):
            w *= 2.0
        origin = math.floor(lo / w)
        if self.width and (w != self.width or origin != self.origin):
            # re-bin the counts so far: coarser bins are floor-divisions of the finer ones
            # exponent difference (w / width may overflow); |k| < 2**52, so a shift of 62
            # already gives floor(k / 2**shift) for any larger one
            shift = min(math.frexp(w)[1] - math.frexp(self.width)[1], 62)
            nz = np.flatnonzero(self.counts)
            k = ((self.origin + nz) >> shift) - origin
            counts = np.zeros(self.n_bins, dtype=np.int64)
            np.add.at(counts, k, self.counts[nz])
            self.counts = counts
        self.width, self.origin, self.lo, self.hi = w, origin, lo, hi
        k = np.floor(c / w).astype(np.int64) - origin
        self.counts += np.bincount(np.clip(k, 0, self.n_bins - 1), minlength=self.n_bins)

    def freeze(self) -> AxisHistogram:
        counts = self.counts.copy()
        counts.flags.writeable = False
        return AxisHistogram(float(self.origin * self.width), float(self.width), counts)


@dataclass(frozen=True, eq=False)
class Bounds:
    """Result of the bounds pass.

    Attributes
    ----------
    lo, hi : (3,) float64
        Per-axis minimum and maximum over the finite points.
    n_points : int
        Rows in the vertex element.
    n_finite : int
        Points whose three coordinates are finite (the ones used).
    n_nonfinite : int
        Points skipped for a NaN or infinite coordinate.
    histograms : tuple of 3 AxisHistogram
        Coarse distribution of each coordinate over the finite points.
    bad_normals : int
        Finite points whose input normal is zero or not finite (0 without normals).
    """

    lo: np.ndarray
    hi: np.ndarray
    n_points: int
    n_finite: int
    n_nonfinite: int
    histograms: tuple[AxisHistogram, AxisHistogram, AxisHistogram]
    bad_normals: int = 0


def scan_bounds(source: PlyVertexSource, chunk_points: int = DEFAULT_CHUNK_POINTS,
                *, n_bins: int = HISTOGRAM_BINS) -> Bounds:
    """One streaming pass: bounds, finite-point count and per-axis histograms.

    Parameters
    ----------
    source : PlyVertexSource
    chunk_points : int
        Rows read at a time.
    n_bins : int
        Bins per histogram (at least 4).

    Returns
    -------
    Bounds

    Raises
    ------
    InputError
        The file is malformed or truncated, or has no point with finite coordinates.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    n_finite = 0
    hists = [_GrowingHistogram(n_bins) for _ in range(3)]
    bad_normals = 0
    for _, chunk in source.iter_chunks(chunk_points):
        ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
        rows = None if ok.all() else np.flatnonzero(ok)
        k = len(chunk) if rows is None else len(rows)
        if k == 0:
            continue
        n_finite += k
        if source.has_normals:
            # as the reconstruction judges them: a unit vector cannot be made of these
            with np.errstate(over="ignore", invalid="ignore"):
                length = np.sqrt(sum(chunk[c].astype(np.float64) ** 2 for c in ("nx", "ny", "nz")))
            bad_normals += int(np.count_nonzero(ok & ~(np.isfinite(length) & (length > 1e-12))))
        for j, name in enumerate("xyz"):  # one axis at a time keeps temporaries small
            c = chunk[name].astype(np.float64)
            if rows is not None:
                c = c[rows]
            lo[j] = min(lo[j], c.min())
            hi[j] = max(hi[j], c.max())
            hists[j].add(c)
    n_nonfinite = source.n_vertices - n_finite
    if n_finite == 0:
        raise InputError(f"{source.name}: no vertex with finite x, y, z ({source.n_vertices} vertices)")
    if n_nonfinite:
        logger.warning("%s: skipping %d vertices with non-finite coordinates", source.name, n_nonfinite)
    return Bounds(lo, hi, source.n_vertices, n_finite, n_nonfinite, tuple(h.freeze() for h in hists), bad_normals)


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


def plan_slices_from_histogram(
    bounds: Bounds,
    *,
    n_slices: int | None = None,
    memory_limit_bytes: int | None = None,
    bytes_per_point: float,
    overlap: float,
    min_core: float = 0.0,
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
        From :func:`scan_bounds`.
    n_slices : int, optional
        Number of slices; takes precedence over the memory limit. The plan has fewer
        when quantiles coincide (a histogram bin cannot be split finer than it is).
    memory_limit_bytes : int, optional
        Memory a slice may use.
    bytes_per_point : float
        Peak memory needed per point held in a slice.
    overlap : float
        Overlap band width, >= 0.
    min_core : float
        Smallest core width, >= 0. Fewer slices than ``n_slices`` are planned when
        the axis is shorter than ``n_slices * min_core``.

    Returns
    -------
    SlicePlan

    Raises
    ------
    ConfigError
        Invalid arguments, or no slice count up to ``MAX_SLICES`` fits the memory limit.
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
            cap = memory_limit_bytes / bytes_per_point
            cdf_x = hist.edges
            cdf_y = np.concatenate([[0.0], np.cumsum(hist.counts, dtype=np.float64)])
            # any window of width 2*overlap (plus the narrowest core) lies inside some slice's extended range
            densest = _window_max(cdf_x, cdf_y, 2.0 * overlap + min_core)
            if densest > cap:
                what = (
                    f"an overlap band pair (width {2 * overlap:g})" if min_core == 0 else
                    f"the narrowest slice (core {min_core:g} and overlap bands {overlap:g})"
                )
                raise ConfigError(
                    f"--memory-limit of {memory_limit_bytes} bytes is too small: {what} "
                    f"holds about {densest:.0f} points, room is for {cap:.0f}"
                )
            s = max(2, math.ceil(n / cap))
            while True:
                if s > widest:
                    raise ConfigError(
                        f"--memory-limit of {memory_limit_bytes} bytes would need more than "
                        f"{widest} slices with overlap {overlap:g}"
                        + ("" if min_core == 0 else f" and cores at least {min_core:g} wide")
                    )
                edges = np.concatenate([[a], interior_edges(s), [b]])
                held = np.interp(edges[1:] + overlap, cdf_x, cdf_y) - np.interp(edges[:-1] - overlap, cdf_x, cdf_y)
                if held.max() <= cap:
                    break
                s += 1
            n_slices = s
    if n_slices > widest:
        logger.debug("%d slices planned instead of %d: cores must be at least %g wide", widest, n_slices, min_core)
        n_slices = widest
    plan = _make_plan(axis, a, b, interior_edges(n_slices), overlap)
    logger.debug("balanced plan: %d slices along axis %d, overlap %g", plan.n_slices, axis, overlap)
    return plan


# --------------------------------------------------------------------------- bucketing


def record_dtype(has_normals: bool) -> np.dtype:
    """Dtype of one point record in a slice file (packed, little-endian).

    Fields: ``index`` int64 (row in the input's vertex element), ``xyz`` 3 float64,
    ``normal`` 3 float32 (only when the input has normals), ``core`` uint8 (1 when the
    slice's core owns the point, 0 for an overlap copy).
    """
    fields: list[tuple] = [("index", "<i8"), ("xyz", "<f8", (3,))]
    if has_normals:
        fields.append(("normal", "<f4", (3,)))
    fields.append(("core", "u1"))
    return np.dtype(fields)


@dataclass(frozen=True)
class SliceFile:
    """One slice's bucket on disk.

    Attributes
    ----------
    index : int
        Slice index in the plan.
    path : pathlib.Path
    n_points : int
        Records in the file (core points plus overlap copies).
    n_core : int
        Records owned by this slice's core.
    has_normals : bool
    """

    index: int
    path: Path
    n_points: int
    n_core: int
    has_normals: bool


class SliceData(NamedTuple):
    """Points of one slice, in increasing order of ``global_index``.

    Attributes
    ----------
    global_index : (k,) int64
        Row of each point in the input's vertex element.
    points : (k, 3) float64
    normals : (k, 3) float32 or None
    in_core : (k,) bool
        True for points this slice owns, False for overlap copies owned by a neighbour.
    """

    global_index: np.ndarray
    points: np.ndarray
    normals: np.ndarray | None
    in_core: np.ndarray


@contextlib.contextmanager
def slice_workspace(parent: str | os.PathLike[str] | None = None) -> Iterator[Path]:
    """A temporary folder for slice files, removed on exit, error or KeyboardInterrupt.

    Folders of earlier runs that ended without removing theirs (killed) are removed
    first: a live run holds a lock on its folder's ``lock`` file.

    Parameters
    ----------
    parent : path, optional
        Folder to create it in (e.g. the output's folder, to stay on the same disk);
        the system temp folder when ``None``.

    Yields
    ------
    pathlib.Path
    """
    from .io.ply_writer import hold_lock, remove_abandoned

    prefix = ".hybrid_mesher-slices-"
    # workspaces of runs that were killed (SIGKILL, power loss) are removed by the next one
    remove_abandoned(parent if parent is not None else tempfile.gettempdir(), prefix)
    with tempfile.TemporaryDirectory(prefix=prefix, dir=parent) as d:
        # locked while this run lives, so that a later run tells it from an abandoned one
        fd = os.open(os.path.join(d, "lock"), os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            hold_lock(fd)
            yield Path(d)
        finally:
            os.close(fd)


def bucket_points(
    source: PlyVertexSource,
    plan: SlicePlan,
    tmpdir: str | os.PathLike[str],
    chunk_points: int = DEFAULT_CHUNK_POINTS,
) -> list[SliceFile]:
    """One streaming pass writing every finite point to the file of each slice that holds it.

    Parameters
    ----------
    source : PlyVertexSource
    plan : SlicePlan
    tmpdir : path
        Existing folder for the slice files (see :func:`slice_workspace`).
    chunk_points : int
        Rows read at a time; memory is about ``chunk_points`` times a record size
        times the average number of slices a point belongs to.

    Returns
    -------
    list of SliceFile
        One per slice, in slice order; records in each file are in input order.

    Raises
    ------
    InputError
        The file is malformed or truncated.
    OutputError
        A slice file cannot be written (full disk, unwritable folder).
    """
    tmpdir = Path(tmpdir)
    paths = [tmpdir / f"slice_{i:05d}.bin" for i in range(plan.n_slices)]
    try:
        for p in paths:
            p.write_bytes(b"")  # truncate leftovers; every slice gets a file, even if empty
        return _bucket(source, plan, paths, chunk_points)
    except OSError as e:
        raise OutputError(f"{e.filename or tmpdir}: cannot write slice file: {e.strerror or e}") from None


def _bucket(source: PlyVertexSource, plan: SlicePlan, paths: list[Path], chunk_points: int) -> list[SliceFile]:
    s = plan.n_slices
    dt = record_dtype(source.has_normals)
    n_records = np.zeros(s, dtype=np.int64)
    n_core = np.zeros(s, dtype=np.int64)
    slice_dtype = np.uint16 if s <= np.iinfo(np.uint16).max else np.int64  # uint16 sorts by radix
    axis_name = "xyz"[plan.axis]
    # Temporaries are kept to a few bytes per point: records are built per slice from
    # the chunk's own fields rather than from full (k, 3) copies.
    for start, chunk in source.iter_chunks(chunk_points):
        ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
        rows = None if ok.all() else np.flatnonzero(ok)  # chunk rows of the finite points
        del ok
        c = chunk[axis_name].astype(np.float64)
        if rows is not None:
            if len(rows) == 0:
                continue
            c = c[rows]
        owner = plan.slice_of(c)
        first, last = plan.slices_touching(c)
        del c
        # one (point, slice) pair per membership, in point order; a stable sort by slice
        # then gives each slice its points in input order
        reps = last - first + 1
        del last
        pair_point = np.repeat(np.arange(len(reps), dtype=np.int32), reps)
        pair_slice = np.repeat(first.astype(slice_dtype), reps)
        pos = np.cumsum(reps) - reps  # each point's first pair
        for d in range(1, int(reps.max())):
            more = reps > d
            pair_slice[pos[more] + d] += d
        del first, reps, pos
        order = np.argsort(pair_slice, kind="stable")
        pair_slice = pair_slice[order]
        pair_point = pair_point[order]
        del order
        bounds = np.searchsorted(pair_slice, np.arange(s + 1))
        del pair_slice
        for i in range(s):
            a, b = bounds[i], bounds[i + 1]
            if a == b:
                continue
            pts = pair_point[a:b]
            src = pts if rows is None else rows[pts]
            rec = np.empty(b - a, dtype=dt)
            rec["index"] = start + src
            for j, name in enumerate("xyz"):
                rec["xyz"][:, j] = chunk[name][src]
            if source.has_normals:
                for j, name in enumerate(("nx", "ny", "nz")):
                    rec["normal"][:, j] = chunk[name][src]
            rec["core"] = owner[pts] == i
            with open(paths[i], "ab") as f:
                f.write(rec.view(np.uint8))  # (not tofile: a full disk is then ENOSPC, not a byte count)
            n_records[i] += b - a
            n_core[i] += int(np.count_nonzero(rec["core"]))
    files = [SliceFile(i, paths[i], int(n_records[i]), int(n_core[i]), source.has_normals) for i in range(s)]
    logger.debug("bucketed %d records into %d slices", int(n_records.sum()), s)
    return files


def load_slice(slice_file: SliceFile) -> SliceData:
    """Read one slice file back.

    Parameters
    ----------
    slice_file : SliceFile

    Returns
    -------
    SliceData
        ``(global_index, points, normals, in_core)``; of repeated points (exact
        duplicates, which are meshed once) only the first in input order.

    Raises
    ------
    OutputError
        The file does not hold the records written to it.
    """
    rec = np.fromfile(slice_file.path, dtype=record_dtype(slice_file.has_normals))
    if len(rec) != slice_file.n_points:
        raise OutputError(
            f"{slice_file.path}: slice file holds {len(rec)} records, expected {slice_file.n_points}"
        )
    gidx = np.ascontiguousarray(rec["index"], dtype=np.int64)
    pts = np.ascontiguousarray(rec["xyz"], dtype=np.float64)
    nrm = np.ascontiguousarray(rec["normal"], dtype=np.float32) if slice_file.has_normals else None
    core = rec["core"].astype(bool)
    # as in core, repeated points are dropped before the normals and the pivot see them
    # (every copy of a point falls in the same slices, and records are in input order)
    from .core import first_occurrences

    first = first_occurrences(pts, np.arange(len(pts)))
    if len(first) < len(pts):
        gidx, pts, core = gidx[first], pts[first], core[first]
        nrm = None if nrm is None else nrm[first]
    return SliceData(gidx, pts, nrm, core)
