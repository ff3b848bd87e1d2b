"""One layer of a scan set: at each spot, only the points of the scan that saw it best.

Where scans overlap, their points interleave at a fraction of the sample spacing and,
through the registration error, lie in two or three layers a fraction of the spacing
apart; :func:`select_best_views` keeps a single layer of the scans' own sampling, which
ball pivoting meshes as cleanly as a single scan.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from .core import estimate_spacing
from .errors import InputError

__all__ = ["COVER_RADIUS", "COVER_MIN_COS", "check_scan_arrays", "facing", "scan_rows", "select_best_views"]

logger = logging.getLogger(__name__)

#: another scan covers a point when it has a point within this many of its own spacings
#: (two: the registration error reaches 1.2 spacings at the 99th percentile on the bunny;
#: with one spacing, 0.5 % of the surface was meshed twice, 0.03 % with two)
COVER_RADIUS = 2.0
#: ... and that point's normal is within 60 degrees of the point's own (the two sides of a
#: thin part never cover each other)
COVER_MIN_COS = 0.5


def scan_rows(scan_index: np.ndarray, n_scans: int) -> list[np.ndarray]:
    """Rows of each scan (any row order)."""
    order = np.argsort(scan_index, kind="stable")
    bounds = np.searchsorted(scan_index[order], np.arange(n_scans + 1))
    return [order[bounds[i] : bounds[i + 1]] for i in range(n_scans)]


def check_scan_arrays(points: np.ndarray, scan_index: np.ndarray, scanners: np.ndarray) -> tuple:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise InputError(f"points contain {int((~np.isfinite(p).all(axis=1)).sum())} rows with NaN or inf coordinates")
    s = np.asarray(scanners, dtype=np.float64).reshape(-1, 4)
    idx = np.asarray(scan_index)
    if idx.shape != (len(p),):
        raise InputError(f"scan_index must have shape ({len(p)},), got {idx.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(s)):
        raise InputError(f"scan_index must lie in [0, {len(s)}) (one scanner row per scan)")
    return p, idx.astype(np.int64), s


def facing(points: np.ndarray, normals: np.ndarray, scanner: np.ndarray) -> np.ndarray:
    """Cosine between each normal and the direction to its scanner.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit normals.
    scanner : (4,) float64
        Position ``(x, y, z, 1)`` or direction ``(x, y, z, 0)``.

    Returns
    -------
    (n,) float64
        ``n . view``: positive where the normal faces the scanner.
    """
    if scanner[3] == 0.0:
        d = scanner[:3] / np.linalg.norm(scanner[:3])
        return normals @ d
    view = scanner[:3] - points
    length = np.linalg.norm(view, axis=1)
    return np.einsum("ij,ij->i", normals, view) / np.where(length > 0, length, 1.0)



def _bbox_overlap(lo_a, hi_a, lo_b, hi_b, margin: float) -> bool:
    return bool(np.all(lo_a <= hi_b + margin) and np.all(lo_b <= hi_a + margin))


def select_best_views(
    points: np.ndarray,
    normals: np.ndarray,
    scan_index: np.ndarray,
    scanners: np.ndarray,
    *,
    cover_radius: float = COVER_RADIUS,
    min_cos: float = COVER_MIN_COS,
) -> np.ndarray:
    """The points that make one layer: at each spot, those of the scan that saw it best.

    A point is left out when another scan *covers* it (has a point within
    ``cover_radius`` of that scan's spacing, with a normal within ``acos(min_cos)`` of
    its own) and saw that spot more squarely: a larger ``|n . view|`` (see
    :func:`facing`), ties going to the scan listed first. Scans with an unknown scanner
    count as seeing everything equally well, so among them the first listed wins.
    The spot a scan sees best is never covered by a better one, so no part of the
    surface is left without points.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit normals, oriented.
    scan_index : (n,) int
    scanners : (k, 4) float64
    cover_radius : float
        In spacings of the covering scan.
    min_cos : float

    Returns
    -------
    (n,) bool
        True for the points kept.
    """
    p, idx, s = check_scan_arrays(points, scan_index, scanners)
    nrm = np.asarray(normals, dtype=np.float64)
    rows = scan_rows(idx, len(s))
    confidence = np.ones(len(p))
    for i, r in enumerate(rows):
        if len(r) and np.isfinite(s[i]).all():
            confidence[r] = np.abs(facing(p[r], nrm[r], s[i]))
    spacing = np.zeros(len(s))
    trees: list[cKDTree | None] = []
    lo = np.zeros((len(s), 3))
    hi = np.zeros((len(s), 3))
    for i, r in enumerate(rows):
        if len(r) < 2 or np.ptp(p[r], axis=0).max() == 0:
            trees.append(None)  # no spacing: such a scan covers nothing
            continue
        spacing[i] = estimate_spacing(p[r])
        trees.append(cKDTree(p[r]))
        lo[i], hi[i] = p[r].min(axis=0), p[r].max(axis=0)
    drop = np.zeros(len(p), dtype=bool)
    for i, r in enumerate(rows):
        if len(r) == 0:
            continue
        for o, tree in enumerate(trees):
            if o == i or tree is None:
                continue
            reach = cover_radius * spacing[o]
            if trees[i] is not None and not _bbox_overlap(lo[i], hi[i], lo[o], hi[o], reach):
                continue
            # a point one scan covers better is left out whatever the others say: only the
            # points still kept are looked up (scans seen many times over cost no more)
            active = r[~drop[r]]
            if len(active) == 0:
                break
            d, j = tree.query(p[active], distance_upper_bound=reach, workers=-1)
            near = np.isfinite(d)
            if not near.any():
                continue
            q = rows[o][j[near]]
            mine = active[near]
            better = (confidence[q] > confidence[mine]) | ((confidence[q] == confidence[mine]) & (o < i))
            agree = np.einsum("ij,ij->i", nrm[mine], nrm[q]) > min_cos
            drop[mine[better & agree]] = True
    keep = ~drop
    logger.info("one layer: %d of %d points (the best-seen scan at each spot)", int(keep.sum()), len(p))
    return keep

