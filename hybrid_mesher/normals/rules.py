"""Which orientation rule a cloud gets (open or closed surface, height field), and the
entry points that estimate oriented normals with it."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..config import ORIENT_MODES
from ..errors import ConfigError, literal
from .neighbours import Neighbours, as_points, check_k, pca_core, pca_normals
from .signs import as_viewpoint, orient_core, orient_normals_towards, prescribed_signs

logger = logging.getLogger(__name__)

#: orientation rules: ``auto`` chooses ``up`` or ``outward`` (see the module's docstring)
ORIENT_RULES = ORIENT_MODES


#: a cloud whose propagated normals face one way by at least this (see
#: :func:`surface_balance`) is an open surface: closed ones measure 0.02 or less (the
#: bunny, the Happy Buddha, the dragon, Armadillo, Lucy, Igea), open scans 0.3 or more
#: (aerial tiles, a terrestrial forest scan, range maps)
OPEN_BALANCE = 0.15
#: ``auto`` decides on at most this many points (a fixed pseudo-random sample), so that an
#: in-core run and a streamed one, which never holds the whole cloud, decide alike. The
#: balance hardly depends on the sample's size: on 200,000 and on 50,000 points, 0.32 and
#: 0.40 on the Lone Star tile, 0.72 and 0.77 on Autzen, 0.015 and 0.014 on a 1 M random
#: bunny, 0.000 and 0.001 on a 2 M sphere; 50,000 take a quarter of the time
AUTO_SAMPLE = 50_000


def surface_balance(normals: np.ndarray, pieces: np.ndarray, area: np.ndarray | None = None) -> float:
    """How much consistently oriented normals face one way: the length of each piece's
    area-weighted normal sum, added over the pieces, per unit area.

    For a closed surface it is about 0 (the integral of the normal over a closed surface
    vanishes), for an open sheet the mean of ``|n . a|`` over it, ``a`` the direction it
    faces on balance (1 for a plane, about 0.9 for terrain); its sign within each piece
    does not matter.

    Parameters
    ----------
    normals : (n, 3) float64
        Unit normals, consistently signed within each piece.
    pieces : (n,) int
        Piece of each point.
    area : (n,) float64, optional
        Surface area each point stands for (any common scale); equal when not given,
        which suits evenly sampled clouds only.

    Returns
    -------
    float
        In ``[0, 1]``; 0 for no points.
    """
    n = len(normals)
    if n == 0:
        return 0.0
    w = np.ones(n) if area is None else np.asarray(area, np.float64)
    label = np.unique(np.asarray(pieces), return_inverse=True)[1].ravel()
    total = np.column_stack([np.bincount(label, normals[:, c] * w) for c in range(3)])
    return float(np.linalg.norm(total, axis=1).sum() / max(w.sum(), 1e-300))


#: the area a point stands for is capped at this many times the median: a far outlier
#: (whose neighbours are the surface, far away) would otherwise outweigh the whole cloud
AREA_CAP_MEDIANS = 16.0


def _point_area(nb: Neighbours) -> np.ndarray:
    """(n,) float64, leaf order: the squared distance to the farthest of a point's
    neighbours, in proportion to the surface area it stands for (its k neighbours
    cover a disc of that radius), so that dense parts do not outweigh sparse ones;
    at most ``AREA_CAP_MEDIANS`` times the median."""
    d = nb.points[nb.index[:, -1]] - nb.points
    area = np.einsum("ij,ij->i", d, d)
    if len(area):
        np.minimum(area, AREA_CAP_MEDIANS * np.median(area), out=area)
    return area


def _balance_of(nb: Neighbours, unoriented: np.ndarray, workers: int) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`surface_balance` of the outward orientation, with its signs and pieces (leaf order)."""
    sign, label = orient_core(nb, unoriented, workers)
    return surface_balance(unoriented * sign[:, None], label, _point_area(nb)), sign, label


def _rule_of(balance: float) -> str:
    return "up" if balance >= OPEN_BALANCE else "outward"


def choose_orientation(points: np.ndarray, k: int = 16, *, workers: int = -1) -> tuple[str, float]:
    """The rule ``auto`` applies to a cloud: ``"up"`` for an open surface, ``"outward"``
    for a closed one.

    Normals are estimated and propagated over the whole of ``points`` (give a sample of a
    large cloud: :func:`estimate_oriented_normals` decides on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)``), and the cloud is open when
    their :func:`surface_balance` is at least ``OPEN_BALANCE``.

    Parameters
    ----------
    points : (n, 3) float64
    k : int
        Neighbours for PCA and the orientation graph.
    workers : int
        Threads; -1 uses all cores.

    Returns
    -------
    rule : str
        ``"up"`` or ``"outward"``.
    balance : float
        The measured :func:`surface_balance`.

    Raises as :func:`~.neighbours.pca_normals`.
    """
    rule, balance, _ = _orientation_and_steep_share(points, k, workers)
    return rule, balance


def _orientation_and_steep_share(points: np.ndarray, k: int, workers: int) -> tuple[str, float, float]:
    """:func:`choose_orientation` and, from the same PCA normals, :func:`steep_share`."""
    p = as_points(points)
    k = check_k(k)
    if len(p) < 3:
        return "outward", 0.0, 1.0
    nb = Neighbours(p, k, workers)
    unoriented = pca_core(nb, workers)
    balance = _balance_of(nb, unoriented, workers)[0]
    return _rule_of(balance), balance, _steep_share_of(unoriented)


def _steep_share_of(normals: np.ndarray) -> float:
    return float(np.mean(np.abs(normals[:, 2]) < STEEP_NZ))


#: an open cloud (the ``up`` rule) is meshed as a height field seen from above when its
#: height range is at most this fraction of its horizontal extent (aerial tiles measure
#: 0.06-0.1, a terrestrial forest plot 0.44; single range maps and scans of an object 0.65
#: or more: they are open, but seen from the side rather than from above) ...
HEIGHT_FIELD_RATIO = 0.5
#: ... and at most this share of its points have a steep normal (``|n_z|`` below
#: ``STEEP_NZ``, within about 17 degrees of horizontal): surfaces seen from the side, as
#: walls indoors or the trunks and crowns of a terrestrial forest scan (41 % of its points),
#: against 0.4-3.3 % for aerial tiles (facades, the edges of roofs and crowns)
HEIGHT_FIELD_STEEP_SHARE = 0.15
STEEP_NZ = 0.3
#: the horizontal extent is measured between these quantiles of x and y, so that a few
#: outliers do not widen it; the height range is the whole one (outliers in z only make
#: a cloud less of a height field)
_EXTENT_QUANTILES = (0.005, 0.995)


def _decision_sample(points: np.ndarray) -> np.ndarray:
    from ..spacing import sample_rows

    p = np.asarray(points)
    return p[sample_rows(len(p), AUTO_SAMPLE)] if len(p) > AUTO_SAMPLE else p


def height_ratio(points: np.ndarray) -> float:
    """Height range over horizontal extent: ``(z range) / max(x range, y range)``, the
    horizontal ranges between the ``_EXTENT_QUANTILES`` of x and y, measured on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` (as ``auto`` decides).

    Parameters
    ----------
    points : (n, 3) float64

    Returns
    -------
    float
        ``inf`` for a cloud without horizontal extent.
    """
    p = _decision_sample(points)
    if len(p) == 0:
        return float("inf")
    lo, hi = np.quantile(p[:, :2], _EXTENT_QUANTILES, axis=0)
    horizontal = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    height = float(p[:, 2].max() - p[:, 2].min())
    return height / horizontal if horizontal > 0 else float("inf")


def steep_share(points: np.ndarray, k: int = 16, *, workers: int = -1) -> float:
    """Share of the points whose PCA normal is steep (``|n_z| < STEEP_NZ``), on the rows
    ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` (their own neighbourhoods)."""
    p = _decision_sample(points)
    if len(p) < 3:
        return 1.0
    return _steep_share_of(pca_normals(p, min(k, len(p) - 1), workers=workers))


def is_height_field(points: np.ndarray, k: int = 16, *, workers: int = -1, steep: float | None = None) -> bool:
    """Whether an open cloud is meshed as a height field seen from above: its
    :func:`height_ratio` is at most ``HEIGHT_FIELD_RATIO`` and its :func:`steep_share` at
    most ``HEIGHT_FIELD_STEEP_SHARE`` (both measured on the same fixed sample of rows, so
    that an in-core and a streamed run decide alike). ``steep``: that share, when already
    measured (see :attr:`OrientedNormals.steep_share`)."""
    ratio = height_ratio(points)
    if ratio > HEIGHT_FIELD_RATIO:
        logger.debug("height over width %.3f: not a height field", ratio)
        return False
    if steep is None:
        steep = steep_share(points, k, workers=workers)
    logger.debug("height over width %.3f, steep normals %.3f", ratio, steep)
    return steep <= HEIGHT_FIELD_STEEP_SHARE


def check_orient(orient: str, viewpoint: np.ndarray | None) -> str:
    """The rule that ``orient`` and ``viewpoint`` ask for together (``auto`` stays ``auto``).

    Raises
    ------
    ConfigError
        An unknown rule, ``viewpoint`` without a viewpoint, or a viewpoint with ``up`` or
        ``outward``.
    """
    if orient not in ORIENT_RULES:
        raise ConfigError.naming(f"$orient must be one of {', '.join(ORIENT_RULES)}, got {literal(repr(orient))}")
    if viewpoint is not None:
        if orient not in ("auto", "viewpoint"):
            raise ConfigError.naming(f"$orient {literal(orient)} contradicts $viewpoint (which orients towards the viewpoint)")
        return "viewpoint"
    if orient == "viewpoint":
        raise ConfigError.naming("$orient viewpoint needs $viewpoint X,Y,Z")
    return orient


@dataclass(frozen=True)
class OrientedNormals:
    """Output of :func:`estimate_oriented_normals`.

    Attributes
    ----------
    normals : (n, 3) float64
        Unit normals.
    pieces : (n,) int64
        A label per point (any integers; equal within a piece): the connected parts of
        the neighbour graph within which the orientation is consistent (with a
        viewpoint, each point is its own piece).
    rule : str
        The rule applied: ``"up"``, ``"outward"`` or ``"viewpoint"``.
    balance : float or None
        The :func:`surface_balance` ``auto`` decided on; None when the rule was given.
    steep_share : float or None
        The :func:`steep_share` of the points, when ``auto`` measured it on the way (from
        the same PCA normals); None otherwise.
    """

    normals: np.ndarray
    pieces: np.ndarray
    rule: str
    balance: float | None = None
    steep_share: float | None = None


def estimate_oriented_normals(
    points: np.ndarray,
    k: int = 16,
    *,
    orient: str = "auto",
    viewpoint: np.ndarray | None = None,
    workers: int = -1,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> OrientedNormals:
    """Oriented unit normals: PCA, then an orientation rule, and which rule it was.

    Parameters
    ----------
    points : (n, 3) float64
        Point coordinates.
    k : int
        Neighbours besides the point itself, for both PCA and the orientation graph.
    orient : {"auto", "up", "outward", "viewpoint"}
        ``outward`` and ``up`` propagate one orientation over the neighbour graph (see
        :func:`orient_normals_mst` and :func:`orient_normals_up`); ``viewpoint`` (implied
        by ``viewpoint``) faces every normal towards it; ``auto`` is ``up`` for an open
        surface and ``outward`` for a closed one (:func:`choose_orientation`, on the
        sampled rows ``hybrid_mesher.spacing.sample_rows(n, AUTO_SAMPLE)`` of a large
        cloud).
    viewpoint : (3,) float64, optional
        Scanner position, in the coordinates of ``points``.
    workers : int
        Threads; -1 uses all cores.
    reference : ((f,) int, (f, 3) float64), optional
        Rows whose orientation is already decided and a normal giving each one's side;
        see :func:`orient_normals_mst`. Used by the ``outward`` rule only.

    Returns
    -------
    OrientedNormals

    Raises
    ------
    InputError
        ``points`` is not (n, 3) or has non-finite coordinates.
    ConfigError
        ``k`` is not a positive integer, ``viewpoint`` is not three finite numbers, or
        ``orient`` is unknown or contradicts ``viewpoint``.
    """
    p = as_points(points)
    k = check_k(k)
    eye = None if viewpoint is None else as_viewpoint(viewpoint)
    rule = check_orient(orient, eye)
    if len(p) == 0:
        return OrientedNormals(np.zeros((0, 3)), np.zeros(0, np.int64), "outward" if rule == "auto" else rule)
    t0 = time.perf_counter()
    nb = Neighbours(p, k, workers)  # one neighbour table serves PCA and orientation
    t1 = time.perf_counter()
    unoriented = pca_core(nb, workers)
    t2 = time.perf_counter()
    balance = steep = None
    if rule == "viewpoint":
        out = orient_normals_towards(p, nb.scatter(unoriented), eye)
        pieces = np.arange(len(p), dtype=np.int64)
    else:
        out, pieces, rule, balance, steep = _propagated(p, k, nb, unoriented, workers, rule, reference)
    logger.debug(
        "normals of %d points: neighbours %.2f s, PCA %.2f s, orientation (%s) %.2f s",
        len(p),
        t1 - t0,
        t2 - t1,
        rule,
        time.perf_counter() - t2,
    )
    return OrientedNormals(out, pieces, rule, balance, steep)


def _propagated(p, k: int, nb: Neighbours, unoriented, workers: int, rule: str, reference):
    """The PCA normals ``unoriented`` (in the neighbour table's order) oriented over the
    neighbour graph by ``rule`` (``auto`` decided here): (normals (n, 3), pieces (n,), the
    rule applied, the balance and steep share ``auto`` measured, else None)."""
    fixed = None
    if reference is not None:
        leaf = np.empty(len(p), np.int64)
        leaf[nb.perm] = np.arange(len(p))
        fixed = prescribed_signs(unoriented, leaf[np.asarray(reference[0], np.int64)], reference[1])
    balance = steep = done = None
    if rule == "auto":
        rule, balance, steep, measured = _auto_rule(p, k, nb, unoriented, workers)
        done = measured if fixed is None else None
    if rule == "outward" and done is not None:
        sign, label = done
    else:
        sign, label = orient_core(nb, unoriented, workers, fixed, rule)
    return nb.scatter(unoriented * sign[:, None]), nb.scatter(label), rule, balance, steep


def _auto_rule(p, k: int, nb: Neighbours, unoriented, workers: int):
    """The rule ``auto`` chooses: (rule, balance, steep share, the outward orientation
    (signs, labels) when it was measured on the whole cloud, else None)."""
    measured = None
    if len(p) <= AUTO_SAMPLE:
        # the whole cloud is the sample: its outward orientation is measured, and kept if chosen
        balance, sign, label = _balance_of(nb, unoriented, workers)
        measured = (sign, label)
        steep = _steep_share_of(unoriented)
    else:
        from ..spacing import sample_rows

        _, balance, steep = _orientation_and_steep_share(p[sample_rows(len(p), AUTO_SAMPLE)], k, workers)
    rule = _rule_of(balance)
    logger.debug("surface balance %.3f: orientation %s", balance, rule)
    return rule, balance, steep, measured


def estimate_normals(
    points: np.ndarray,
    k: int = 16,
    *,
    viewpoint: np.ndarray | None = None,
    orient: str = "auto",
    workers: int = -1,
    return_pieces: bool = False,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Oriented unit normals: PCA, then orientation by a rule (see :func:`estimate_oriented_normals`).

    Parameters
    ----------
    points, k, viewpoint, orient, workers, reference
        As in :func:`estimate_oriented_normals`.
    return_pieces : bool
        Also return the piece of each point: the connected parts of the neighbour graph
        within which the orientation is consistent (with a viewpoint, each point is its
        own piece).

    Returns
    -------
    normals : (n, 3) float64
        Unit normals.
    pieces : (n,) int64
        Only with ``return_pieces``: a label per point (any integers; equal within a piece).

    Raises as :func:`estimate_oriented_normals`.
    """
    result = estimate_oriented_normals(
        points, k, orient=orient, viewpoint=viewpoint, workers=workers, reference=reference
    )
    return (result.normals, result.pieces) if return_pieces else result.normals
