"""Which normals a run meshes with: the one policy every path (in core, sliced, scan set) applies.

A run either uses the input's normals (normalised; turned towards a viewpoint when one is
given) or estimates them (PCA, then an orientation rule: see :mod:`hybrid_mesher.normals`);
a scan set may instead orient per-scan PCA normals towards each scan's scanner
(:func:`scanner_normals`). A height field is meshed with every normal +z
(:func:`meshing_normals`). What decides all this is a :class:`NormalsPolicy`, made from the
:class:`~hybrid_mesher.config.Settings` of the run, or :meth:`NormalsPolicy.as_given` for
a stage whose normals were already resolved by the run (a slice, a scan set's one layer).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .config import Settings
from .errors import InputError

__all__ = [
    "NormalsPolicy",
    "ResolvedNormals",
    "unusable_normals",
    "resolve_normals",
    "meshing_normals",
    "scanner_normals",
    "resolve_scan_normals",
]

logger = logging.getLogger(__name__)

#: the dtype of the normals a run meshes with: only the signs of their dot products with
#: triangle normals decide anything, and float32 halves their memory (and the normals a
#: PLY output carries are float32 anyway)
MESHING_NORMALS = np.float32


@dataclass(frozen=True)
class NormalsPolicy:
    """How the normals of a run are chosen.

    Attributes
    ----------
    mode : {"auto", "input", "estimate"}
        Use the input's normals when usable (``"auto"``), always (``"input"``: an error
        when they are missing or unusable), or never.
    orient : str
        The orientation rule for estimated normals (see :mod:`hybrid_mesher.normals`).
    viewpoint : (3,) tuple of float or None
        Every normal is turned to face it, in the input's coordinates.
    neighbors : int
        Neighbours of the PCA (and of the height-field test).
    height_field : bool or None
        Mesh as a height field seen from above: always, never, or (``None``) when the
        estimated normals follow the ``up`` rule and the cloud is one.
    """

    mode: str = "auto"
    orient: str = "auto"
    viewpoint: tuple[float, float, float] | None = None
    neighbors: int = 16
    height_field: bool | None = None

    @classmethod
    def from_settings(cls, settings: Settings) -> NormalsPolicy:
        """The policy ``settings`` ask for."""
        return cls(settings.normals, settings.orient, settings.viewpoint, settings.normal_neighbors,
                   settings.height_field)

    @classmethod
    def as_given(cls, settings: Settings) -> NormalsPolicy:
        """Normals already resolved by the run (oriented, a viewpoint applied): used as
        given; only ``settings``' neighbours and height-field decision still apply."""
        return cls("auto", "auto", None, settings.normal_neighbors, settings.height_field)

    def uses_input(self, has_normals: bool, what: str = "the input has") -> bool:
        """Whether the input's normals (if usable) are meshed with.

        Raises
        ------
        InputError
            ``mode == "input"`` and ``has_normals`` is false (``what``: the input, and its verb).
        """
        if self.mode == "input" and not has_normals:
            raise InputError.naming(f"$normals input was given but {what} no normals (nx, ny, nz)")
        return has_normals and self.mode != "estimate"

    def input_usable(self, bad: int, where: str) -> bool:
        """Whether input normals of which ``bad`` are zero or not finite can be used;
        when not, all normals are estimated (with a warning naming ``where``).

        Raises
        ------
        InputError
            ``mode == "input"`` and ``bad > 0``.
        """
        if not bad:
            return True
        problem = f"{bad} input normals are zero or not finite"
        if self.mode == "input":
            raise InputError.naming(f"$normals input was given but {problem}", where)
        logger.warning("%s: %s; estimating all normals", where, problem)
        return False


class ResolvedNormals(NamedTuple):
    """The normals a run meshes with (see :func:`resolve_normals`).

    Attributes
    ----------
    normals : (n, 3) float32
        C-contiguous unit normals, the run's own array.
    source : str
        ``"input"``, ``"estimated"`` or ``"scanner"``.
    orientation : str
        ``"input"`` (given normals as given), ``"viewpoint"``, ``"scanner"``, ``"up"`` or ``"outward"``.
    steep_share : float or None
        :func:`~hybrid_mesher.normals.steep_share` of the points, when measured on the way.
    """

    normals: np.ndarray
    source: str
    orientation: str
    steep_share: float | None = None


def unusable_normals(normals: np.ndarray) -> np.ndarray:
    """Which input normals cannot be used: zero (length at most 1e-12) or not finite.

    Parameters
    ----------
    normals : (n, 3) float32 or float64

    Returns
    -------
    (n,) bool
    """
    with np.errstate(over="ignore", invalid="ignore"):
        length = np.sqrt(np.einsum("ij,ij->i", normals, normals, dtype=np.float64))
    return ~(np.isfinite(length) & (length > 1e-12))


def _viewpoint(policy: NormalsPolicy, centre: np.ndarray | None) -> np.ndarray | None:
    """The policy's viewpoint in the coordinates of points less ``centre``."""
    if policy.viewpoint is None:
        return None
    eye = np.asarray(policy.viewpoint, np.float64)
    return eye - centre if centre is not None else eye


def resolve_normals(
    points: np.ndarray, normals: np.ndarray | None, policy: NormalsPolicy, centre: np.ndarray | None = None
) -> ResolvedNormals:
    """The normals to mesh ``points`` with, where they came from and which way they face.

    Parameters
    ----------
    points : (n, 3) float64
        The points, less ``centre``.
    normals : (n, 3) float32, optional
        The run's own copy of the input normals (normalised in place when used), or
        ``None`` to estimate them.
    policy : NormalsPolicy
        Its viewpoint is in the input's coordinates.
    centre : (3,) float64, optional
        What was subtracted from the input's coordinates to make ``points``; the
        viewpoint is moved alike.

    Returns
    -------
    ResolvedNormals

    Raises
    ------
    InputError
        ``policy.mode == "input"`` and no normals given.
    """
    policy.uses_input(normals is not None)
    eye = _viewpoint(policy, centre)
    if normals is not None and policy.mode in ("auto", "input"):
        with np.errstate(over="ignore", invalid="ignore"):
            length = np.sqrt(np.einsum("ij,ij->i", normals, normals, dtype=np.float64))
        good = np.isfinite(length) & (length > 1e-12)
        if good.all():
            normals /= length[:, None]
            if eye is None:
                return ResolvedNormals(np.ascontiguousarray(normals, dtype=MESHING_NORMALS), "input", "input")
            from . import normals as normals_module

            turned = normals_module.orient_normals_towards(points, normals, eye)
            return ResolvedNormals(np.ascontiguousarray(turned, dtype=MESHING_NORMALS), "input", "viewpoint")
        logger.warning("%d input normals are zero or not finite; estimating all normals", int((~good).sum()))
    from . import normals as normals_module  # (and scipy.spatial: only when estimating)

    estimated = normals_module.estimate_oriented_normals(points, k=policy.neighbors, orient=policy.orient, viewpoint=eye)
    if estimated.balance is not None:
        logger.info("normals face %s (surface balance %.2f)", estimated.rule, estimated.balance)
    out = np.ascontiguousarray(estimated.normals, dtype=MESHING_NORMALS)
    return ResolvedNormals(out, "estimated", estimated.rule, estimated.steep_share)


def meshing_normals(points: np.ndarray, resolved: ResolvedNormals, policy: NormalsPolicy) -> tuple[np.ndarray, bool]:
    """The normals the ball, the hole filler and the insertion agree with, and whether
    the cloud is meshed as a height field.

    A height field is meshed as seen from above: with every normal +z, a triangle is made
    only where its normal has z > 0 (the ball rests on top of the surface), a point is
    located straight below or above its face, and canopies become sheets over the ground
    rather than closed blobs half of which face down. (Asked for, or decided under the up
    rule; a streamed slice is told.)

    Returns
    -------
    normals : (n, 3) float32
        ``resolved.normals``, or all +z.
    height_field : bool
    """
    if not (policy.height_field or (policy.height_field is None and resolved.orientation == "up")):
        return resolved.normals, False
    from . import normals as normals_module

    height_field = policy.height_field or normals_module.is_height_field(
        points, policy.neighbors, steep=resolved.steep_share
    )
    if not height_field:
        return resolved.normals, False
    up = np.zeros_like(resolved.normals)
    up[:, 2] = 1.0
    logger.info("meshed as a height field seen from above (every face facing up)")
    return up, True


def scanner_normals(
    points: np.ndarray,
    scan_index: np.ndarray,
    scanners: np.ndarray,
    k: int = 16,
    *,
    workers: int = -1,
) -> np.ndarray:
    """Unit normals from each scan's own points, each facing the scanner that saw it.

    PCA runs per scan, so registration error between scans cannot tilt a normal; a range
    scan only sees the side of the surface facing its scanner, so turning every normal
    towards its scanner orients it. (On the bunny scans, against the zippered mesh: 70
    wrong of 362,272, against 1,148 for PCA over the merged cloud turned the same way, and
    75 for graph propagation over the merged cloud.)

    Parameters
    ----------
    points : (n, 3) float64
    scan_index : (n,) int
        Scan of each point.
    scanners : (k, 4) float64
        Scanner of each scan (see :func:`~hybrid_mesher.views.facing`); every row must be known.
    k : int
        Neighbours for PCA.
    workers : int
        Threads; -1 uses all cores.

    Returns
    -------
    (n, 3) float64

    Raises
    ------
    InputError
        Bad shapes, non-finite points, or a scan whose scanner is unknown.
    """
    from .normals import pca_normals
    from .views import check_scan_arrays, facing, scan_rows

    p, idx, s = check_scan_arrays(points, scan_index, scanners)
    out = np.zeros_like(p)
    for i, rows in enumerate(scan_rows(idx, len(s))):
        if len(rows) == 0:
            continue
        if not np.isfinite(s[i]).all():
            raise InputError(f"scan {i} has no known scanner to orient its normals towards")
        n = pca_normals(p[rows], k, workers=workers)
        flip = facing(p[rows], n, s[i]) < 0
        n[flip] = -n[flip]
        out[rows] = n
    return out


def resolve_scan_normals(
    points: np.ndarray,
    normals: np.ndarray | None,
    scan_index: np.ndarray,
    scanners: np.ndarray,
    policy: NormalsPolicy,
) -> ResolvedNormals:
    """The normals of a scan set: the given ones (as :func:`resolve_normals`); otherwise
    PCA per scan facing the policy's viewpoint when given, else facing each scan's own
    scanner when all are known and no rule is asked for, else estimated over the merged
    cloud.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float64 or None
        Not changed.
    scan_index : (n,) int
    scanners : (k, 4) float64
    policy : NormalsPolicy

    Returns
    -------
    ResolvedNormals
    """
    policy.uses_input(normals is not None, "the scans have")
    if normals is not None and policy.mode in ("auto", "input"):
        n = np.asarray(normals, dtype=np.float64)
        length = np.linalg.norm(n, axis=1)
        if (np.isfinite(length) & (length > 1e-12)).all():
            n = n / length[:, None]
            if policy.viewpoint is None:
                return ResolvedNormals(n, "input", "input")
            from .normals import orient_normals_towards

            return ResolvedNormals(orient_normals_towards(points, n, _viewpoint(policy, None)), "input", "viewpoint")
        logger.warning("some input normals are zero or not finite; estimating all normals")
    k = policy.neighbors
    if policy.viewpoint is not None:
        # an explicit viewpoint applies to every scan
        eye = np.append(np.asarray(policy.viewpoint, np.float64), 1.0)
        return ResolvedNormals(scanner_normals(points, scan_index, np.tile(eye, (len(scanners), 1)), k),
                               "estimated", "viewpoint")
    if len(scanners) and np.isfinite(scanners).all() and policy.orient == "auto":
        return ResolvedNormals(scanner_normals(points, scan_index, scanners, k), "scanner", "scanner")
    # no scanners, or an explicit rule (--orient up or outward) overrides them
    from .normals import estimate_oriented_normals

    estimated = estimate_oriented_normals(points, k, orient=policy.orient)
    return ResolvedNormals(estimated.normals, "estimated", estimated.rule)
