"""The bounds pass of a streamed run: bounds, finite points and per-axis histograms.

One streaming pass over the file gathers what the slice planner
(:mod:`~hybrid_mesher.streaming.plan`) needs: the bounding box of the points with finite
coordinates, how many there are, and a coarse histogram of each coordinate whose bins
depend only on the set of values (not on how the file was chunked).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource

__all__ = ["AxisHistogram", "Bounds", "GrowingHistogram", "HISTOGRAM_BINS", "scan_bounds"]

logger = logging.getLogger(__name__)

#: bins of the per-axis histograms gathered by :func:`scan_bounds`
HISTOGRAM_BINS = 4096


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


class GrowingHistogram:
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
    def floor_width(magnitude: float) -> float:
        """The narrowest bin width for coordinates of this magnitude (a power of two)."""
        # 2**-50 of the magnitude's power of two, so bin indices stay far below 2**53;
        # never below the smallest normal float, so that it is not zero
        # (non-decreasing in the magnitude, which keeps the result order-independent)
        exponent = math.frexp(magnitude)[1] if magnitude > 0 else -1022
        return math.ldexp(1.0, max(exponent - 50, -1022))

    def fits(self, w: float, lo: float, hi: float) -> bool:
        """Whether ``[lo, hi]`` spans at most ``n_bins`` bins of width ``w``."""
        return math.floor(hi / w) - math.floor(lo / w) < self.n_bins

    def add(self, c: np.ndarray) -> None:
        """Count the values ``c`` (``(k,) float64``), coarsening the bins as needed."""
        if len(c) == 0:
            return
        lo = min(self.lo, float(c.min()))
        hi = max(self.hi, float(c.max()))
        w = max(self.width, self.floor_width(max(abs(lo), abs(hi))))
        while not self.fits(w, lo, hi):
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
        """The counts so far, read-only."""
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
    hists = [GrowingHistogram(n_bins) for _ in range(3)]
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
