"""Passes over the file that look at a sample of its points: the point spacing.

The streamed run measures what the in-core run measures on the whole cloud (the
spacing, and the sample on which the orientation rule is decided) on the same rows,
chosen among the finite points in file order, without holding the cloud.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np
from scipy.spatial import cKDTree

from ..core import first_occurrences
from ..errors import InputError
from ..io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource, xyz
from ..spacing import (
    NEAREST_REACH,
    PROFILE_QUERY,
    PROFILE_REACH,
    SPACING_SAMPLE,
    SpacingEstimate,
    profile_from_neighbours,
    profile_rows,
    rough_spacing,
    sample_rows,
    spacing_from_neighbours,
)

__all__ = ["SPACING_SAMPLE", "estimate_spacing_streaming", "finite_chunks", "read_sample"]

logger = logging.getLogger(__name__)


def finite_chunks(source: PlyVertexSource, chunk_points: int) -> Iterator[tuple[int, np.ndarray]]:
    """The points with finite coordinates, a chunk at a time.

    Yields
    ------
    rank : int
        Rank of the chunk's first point among the finite ones (as the in-core path
        numbers them).
    points : (k, 3) float64
    """
    rank = 0
    for _, chunk in source.iter_chunks(chunk_points):
        pts = xyz(chunk)
        pts = pts[np.isfinite(pts).all(axis=1)]
        yield rank, pts
        rank += len(pts)


def read_sample(source: PlyVertexSource, chosen: np.ndarray, chunk_points: int) -> np.ndarray:
    """The finite points of the given ranks, in one pass.

    Parameters
    ----------
    source : PlyVertexSource
    chosen : (m,) int64
        Increasing ranks among the finite points.
    chunk_points : int

    Returns
    -------
    (m, 3) float64
    """
    parts = []
    for rank, pts in finite_chunks(source, chunk_points):
        lo, hi = np.searchsorted(chosen, [rank, rank + len(pts)])
        parts.append(pts[chosen[lo:hi] - rank])
    return np.concatenate(parts)


def _near(source: PlyVertexSource, chunk_points: int, centre_tree: cKDTree, profile_tree: cKDTree,
          rough: float) -> tuple[np.ndarray, np.ndarray]:
    """Points within the reaches of a sampled and of a profiled point (one pass)."""
    found, found_profile = [], []
    for _, pts in finite_chunks(source, chunk_points):
        dist, _ = centre_tree.query(pts, k=1, distance_upper_bound=NEAREST_REACH * rough, workers=-1)
        found.append(pts[dist <= NEAREST_REACH * rough])
        dist, _ = profile_tree.query(pts, k=1, distance_upper_bound=PROFILE_REACH * rough, workers=-1)
        found_profile.append(pts[dist <= PROFILE_REACH * rough])
    return np.concatenate(found), np.concatenate(found_profile)


def _distinct_neighbourhood(source: PlyVertexSource, chunk_points: int, centres: np.ndarray,
                            profiled: np.ndarray, rough: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The distinct points near the sampled and near the profiled points, and the rough
    spacing they were collected with.

    Returns
    -------
    local : (a, 3) float64
    local_profile : (b, 3) float64
    rough : float
    """
    centre_tree = cKDTree(centres)
    profile_tree = cKDTree(profiled)
    local, local_profile = _near(source, chunk_points, centre_tree, profile_tree, rough)
    first = first_occurrences(local, np.arange(len(local)))
    if len(first) < len(local):
        # repeated points (exact duplicates are meshed once): the nearest distinct point,
        # and the density of distinct points; each centre's copies are all within reach
        copies = cKDTree(local).query_ball_point(centres, r=0.0, return_length=True, workers=-1)
        share = float(np.mean(1.0 / np.maximum(copies, 1)))  # distinct points per finite row
        if share < 0.5:
            # the rough spacing took the copies for density: measure again, farther
            rough = rough / np.sqrt(share)
            local, local_profile = _near(source, chunk_points, centre_tree, profile_tree, rough)
            first = first_occurrences(local, np.arange(len(local)))
        local = local[first]
        local_profile = local_profile[first_occurrences(local_profile, np.arange(len(local_profile)))]
    return local, local_profile, rough


def estimate_spacing_streaming(
    source: PlyVertexSource,
    n_finite: int,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    sample: int = SPACING_SAMPLE,
) -> SpacingEstimate:
    """Median spacing and initial ball radius of sampled points, as
    :func:`hybrid_mesher.spacing.estimate_spacing_profile` measures them, without holding
    the cloud.

    The same points are sampled (the same pseudo-random choice among the finite rows in
    file order), so for a file without duplicate points both give the same values. A
    first pass reads the sampled points; the median distance among them, scaled by
    ``sqrt(m / n)``, is a rough spacing (at least about half the true one). A second
    pass collects every point within 4 rough spacings of a sampled point, and within
    ``PROFILE_REACH`` rough spacings of a profiled one, and the neighbours of the sampled
    points are found among those at full density.

    Parameters
    ----------
    source : PlyVertexSource
    n_finite : int
        Points with finite coordinates in the file.
    chunk_points : int
        Rows per read.
    sample : int
        Points whose nearest neighbour is measured.

    Returns
    -------
    SpacingEstimate
    """
    centres = read_sample(source, sample_rows(n_finite, sample), chunk_points)
    try:
        rough = rough_spacing(centres, n_finite)
    except InputError as exc:  # as in core, where duplicates are dropped first
        raise InputError(f"{source.name}: {exc}") from None
    profiled = centres[profile_rows(len(centres))]
    local, local_profile, rough = _distinct_neighbourhood(source, chunk_points, centres, profiled, rough)
    reach = NEAREST_REACH * rough
    profile_reach = PROFILE_REACH * rough
    kk = min(8, len(local))
    d, _ = cKDTree(local).query(centres, k=kk, distance_upper_bound=reach, workers=-1)
    # a neighbour beyond the reach counts as far (it is above the median anyway)
    spacing = spacing_from_neighbours(d.reshape(len(centres), -1))
    if not np.isfinite(spacing):
        spacing = rough
    del local, d
    q = min(PROFILE_QUERY, len(local_profile))
    dq, iq = cKDTree(local_profile).query(profiled, k=q, distance_upper_bound=profile_reach, workers=-1)
    radius = profile_from_neighbours(profiled, local_profile, iq.reshape(len(profiled), -1),
                                     dq.reshape(len(profiled), -1))
    return SpacingEstimate(spacing, radius)
