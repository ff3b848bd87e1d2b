"""Point spacing and the ball it calls for, measured on a sample of the cloud.

Ball pivoting rests a ball on three points whose circumscribed circle is no larger than the
ball. On an evenly spaced lattice every such circle has about the same radius, a little over
half the spacing; on a random sample of a surface (a resampled or merged scan, LiDAR) the
radii of the surface's Delaunay triangles spread widely (for a Poisson sample, ``lambda pi R^2``
follows a Gamma(2) law: 10 % of the triangles need a ball more than 2.4 times the median
nearest-neighbour distance). A ball chosen from the median spacing alone therefore falls
through most of a random cloud.

So the initial ball is measured rather than derived: around each sampled point, the
circumradii of its Delaunay triangles are the distances from the point to the vertices of its
Voronoi cell in the tangent plane (computed from its nearest neighbours), and the initial ball
radius is their 97th percentile (``BALL_QUANTILE``), at least the median spacing. For a
lattice this is the median spacing (as a fixed multiple would give); for a random sample it
is large enough to rest on 97 triangles in 100, and the growing passes reach the rest.

Both the in-core and the streamed path measure the same sampled points with the same
neighbours, so they choose the same diameter.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = [
    "SpacingEstimate",
    "SPACING_SAMPLE",
    "PROFILE_SAMPLE",
    "PROFILE_NEIGHBOURS",
    "BALL_QUANTILE",
    "sample_rows",
    "profile_rows",
    "spacing_from_neighbours",
    "delaunay_radii",
    "estimate_spacing_profile",
    "log_chosen_diameter",
]

logger = logging.getLogger(__name__)

#: points whose nearest-neighbour distance gives the median spacing
SPACING_SAMPLE = 20_000
#: clouds from this size are measured in a thread beside other work, where a caller can
#: (:func:`hybrid_mesher.concurrency.beside`; smaller ones take milliseconds either way)
MEASURED_BESIDE_POINTS = 100_000
#: of those, points whose Voronoi cell is measured (every k-th sampled point)
PROFILE_SAMPLE = 4_000
#: neighbours of a profiled point whose bisectors bound its Voronoi cell
PROFILE_NEIGHBOURS = 16
#: neighbours queried per profiled point: room for repeated points, which are skipped
PROFILE_QUERY = 32
#: the initial ball rests on this fraction of the sampled Delaunay triangles
BALL_QUANTILE = 0.97
#: nearest neighbours of a sampled point are searched within this many rough spacings
NEAREST_REACH = 4.0
#: neighbours of a profiled point are searched within this many rough spacings
#: (the streamed path collects the points that close to a profiled point)
PROFILE_REACH = 8.0


@dataclass(frozen=True)
class SpacingEstimate:
    """What the sampled points say about the cloud's spacing.

    Attributes
    ----------
    spacing : float
        Median distance from a sampled point to its nearest other point.
    ball_radius : float
        ``BALL_QUANTILE`` quantile of the circumradii of the sampled points' Delaunay
        triangles in their tangent planes (``nan`` when none could be measured).
    """

    spacing: float
    ball_radius: float

    @property
    def diameter(self) -> float:
        """Initial ball diameter: twice the larger of the spacing and the ball radius."""
        r = self.ball_radius if np.isfinite(self.ball_radius) else self.spacing
        return 2.0 * max(self.spacing, r)


def sample_rows(n: int, sample: int = SPACING_SAMPLE) -> np.ndarray:
    """Rows (sorted) of the sampled points among ``n`` usable ones: a fixed pseudo-random
    choice, so that a file in scan-line or lattice order is not sampled along one line.

    Returns
    -------
    (min(n, sample),) int64
    """
    if n > sample:
        return np.sort(np.random.default_rng(0).choice(n, sample, replace=False))
    return np.arange(n, dtype=np.int64)


def profile_rows(n_sampled: int, profile: int = PROFILE_SAMPLE) -> np.ndarray:
    """Positions, among the sampled points, of those whose Voronoi cell is measured.

    Returns
    -------
    (min(n_sampled, profile),) int64
    """
    step = max(1, -(-n_sampled // profile))  # ceil
    return np.arange(0, n_sampled, step, dtype=np.int64)


def spacing_from_neighbours(distances: np.ndarray) -> float:
    """Median nearest non-zero distance.

    Parameters
    ----------
    distances : (m, k) float64
        Sorted distances from sampled points to their nearest points (themselves and repeated
        points at 0, ``inf`` where fewer were found).

    Returns
    -------
    float
        ``inf`` when no sampled point has a neighbour at a non-zero distance.
    """
    d = np.where(distances > 0, distances, np.inf).min(axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else float("inf")


def delaunay_radii(centres: np.ndarray, neighbours: np.ndarray, valid: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Circumradii of the Delaunay triangles around each centre, in its tangent plane.

    The tangent plane is the PCA plane of the neighbours. The centre's Voronoi cell is the
    intersection of the half-planes bounded by the bisectors towards its neighbours; each
    vertex of the cell is the circumcentre of one Delaunay triangle at the centre, and its
    distance to the centre that triangle's circumradius. A vertex farther than the farthest
    neighbour is not certain (a point beyond could cut it off) and is left out, which also
    drops the unbounded cells of points on a scan's border.

    Parameters
    ----------
    centres : (m, 3) float64
    neighbours : (m, k, 3) float64
        Distinct neighbours of each centre (the centre itself and repeated points excluded).
    valid : (m, k) bool
        Which neighbour slots hold a point.
    chunk : int
        Centres handled at once (bounds the (chunk, k^2/2, k) temporaries).

    Returns
    -------
    (r,) float64
        All certain circumradii, centre by centre.
    """
    m, k = valid.shape
    ii, jj = np.triu_indices(k, 1)
    out = []
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        q = neighbours[lo:hi] - centres[lo:hi, None, :]
        ok = valid[lo:hi]
        q = np.where(ok[:, :, None], q, 0.0)
        cov = np.einsum("mki,mkj->mij", q, q)
        _, vec = np.linalg.eigh(cov)
        u, v = vec[:, :, 2], vec[:, :, 1]  # the two largest axes span the tangent plane
        x = np.einsum("mki,mi->mk", q, u)
        y = np.einsum("mki,mi->mk", q, v)
        b = 0.5 * (x * x + y * y)  # bisector towards neighbour l: x_l X + y_l Y = b_l
        reach = np.sqrt(2.0 * b.max(axis=1))  # distance to the farthest neighbour
        xi, yi, bi = x[:, ii], y[:, ii], b[:, ii]
        xj, yj, bj = x[:, jj], y[:, jj], b[:, jj]
        det = xi * yj - xj * yi
        pair_ok = ok[:, ii] & ok[:, jj] & (np.abs(det) > 1e-12 * (b[:, ii] + b[:, jj]))
        det = np.where(pair_ok, det, 1.0)
        vx = (bi * yj - bj * yi) / det
        vy = (xi * bj - xj * bi) / det
        # a cell vertex lies on the inner side of every bisector
        slack = vx[:, :, None] * x[:, None, :] + vy[:, :, None] * y[:, None, :] - b[:, None, :]
        tol = 1e-9 * b.max(axis=1)[:, None, None]
        inside = (slack <= tol).all(axis=2) & pair_ok
        rho = np.hypot(vx, vy)
        inside &= rho <= reach[:, None]
        out.append(rho[inside])
    return np.concatenate(out) if out else np.zeros(0)


def profile_from_neighbours(centres: np.ndarray, points: np.ndarray, index: np.ndarray, distances: np.ndarray) -> float:
    """Ball radius (the ``BALL_QUANTILE`` quantile of :func:`delaunay_radii`) from a k-d tree
    query of the profiled centres.

    Parameters
    ----------
    centres : (m, 3) float64
    points : (p, 3) float64
        The points the query searched.
    index : (m, q) int64
        Their rows in ``points`` (``p`` where none was found), nearest first.
    distances : (m, q) float64
        The distances (``inf`` where none was found).

    Returns
    -------
    float
        ``nan`` when no circumradius could be measured.
    """
    distinct = np.isfinite(distances) & (distances > 0)
    # keep the first PROFILE_NEIGHBOURS distinct neighbours of each centre
    rank = np.cumsum(distinct, axis=1)
    take = distinct & (rank <= PROFILE_NEIGHBOURS)
    k = PROFILE_NEIGHBOURS
    slot = np.where(take, rank - 1, k)  # column in the compact layout (k: dropped)
    rows = np.repeat(np.arange(len(centres)), take.sum(axis=1))
    nb = np.zeros((len(centres), k + 1, 3))
    valid = np.zeros((len(centres), k + 1), bool)
    nb[rows, slot[take]] = points[index[take]]
    valid[rows, slot[take]] = True
    radii = delaunay_radii(centres, nb[:, :k], valid[:, :k])
    if len(radii) == 0:
        return float("nan")
    return float(np.quantile(radii, BALL_QUANTILE))


def rough_spacing(sampled: np.ndarray, n_usable: int) -> float:
    """A first guess of the spacing from the sampled points alone: their median
    nearest-neighbour distance, scaled by ``sqrt(m / n)`` (at least about half the true one).

    Raises
    ------
    InputError
        Fewer than two distinct sampled points (the message without the file name).
    """
    from scipy.spatial import cKDTree

    distinct = np.unique(sampled, axis=0)
    if len(distinct) < 2:
        raise InputError(f"too few usable points: {len(distinct)} (at least 3 are needed)")
    d, _ = cKDTree(distinct).query(distinct, k=2, workers=-1)
    return float(np.median(d[:, 1]) * np.sqrt(len(distinct) / max(n_usable, 1)))


def estimate_spacing_profile(points: np.ndarray, tree=None, sample: int = SPACING_SAMPLE) -> SpacingEstimate:
    """Median spacing and initial ball radius of an in-memory cloud.

    Parameters
    ----------
    points : (n, 3) float64
        Finite points (repeated points are skipped as neighbours).
    tree : scipy.spatial.cKDTree, optional
        A tree over ``points``, when the caller has one.
    sample : int
        Points whose nearest neighbour is measured (a fixed choice, see :func:`sample_rows`).

    Returns
    -------
    SpacingEstimate

    Raises
    ------
    InputError
        All points identical.
    """
    from scipy.spatial import cKDTree

    chosen = sample_rows(len(points), sample)
    centres = points[chosen]
    # (an unbalanced tree builds in half the time and answers these few queries as fast)
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False) if tree is None else tree
    rough = rough_spacing(centres, len(points))
    # the reaches of the streamed path, which only collects the points that near a sampled one
    d, _ = tree.query(centres, k=min(8, len(points)), distance_upper_bound=NEAREST_REACH * rough, workers=-1)
    spacing = spacing_from_neighbours(d.reshape(len(centres), -1))
    if not np.isfinite(spacing):
        spacing = rough
    reach = PROFILE_REACH * rough
    prof = centres[profile_rows(len(centres))]
    q = min(PROFILE_QUERY, len(points))
    dq, iq = tree.query(prof, k=q, distance_upper_bound=reach, workers=-1)
    radius = profile_from_neighbours(prof, points, iq.reshape(len(prof), -1), dq.reshape(len(prof), -1))
    return SpacingEstimate(spacing, radius)


def log_chosen_diameter(measured: SpacingEstimate) -> None:
    """The one log line saying which initial diameter the spacing gave."""
    logger.info(
        "ball diameter %.6g chosen from the point spacing %.6g and the Delaunay radius %.6g",
        measured.diameter, measured.spacing, measured.ball_radius,
    )
