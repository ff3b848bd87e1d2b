"""In-core reconstruction: normals, ball-pivoting passes with growing diameter, Delaunay hole filling."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .config import Settings
from .errors import ConfigError, InputError

__all__ = ["PassStats", "ReconstructionStats", "ReconstructionResult", "reconstruct", "estimate_spacing"]

logger = logging.getLogger(__name__)

#: progress callback: (stage name, done, total)
ProgressCallback = Callable[[str, int, int], None]


@dataclass
class PassStats:
    """One ball-pivoting pass."""

    diameter: float
    triangles_added: int
    seeds: int
    #: points this pass gave their first face
    points_reached: int = 0


@dataclass
class ReconstructionStats:
    """What one reconstruction did."""

    points: int = 0
    points_used: int = 0
    normals_source: str = ""
    #: which way the normals face: "up", "outward" or "viewpoint" (estimated normals, see
    #: :mod:`hybrid_mesher.normals`), "input" (given normals, as given)
    orientation: str = ""
    #: meshed as a height field (every face facing up): an open cloud much wider than
    #: high, see :func:`hybrid_mesher.normals.is_height_field`
    height_field: bool = False
    diameter: float = 0.0
    passes: list[PassStats] = field(default_factory=list)
    holes_found: int = 0
    holes_filled: int = 0
    points_added_by_filling: int = 0
    points_inserted: int = 0
    triangles: int = 0
    normals_time_s: float = 0.0
    pivot_time_s: float = 0.0
    fill_time_s: float = 0.0


@dataclass(frozen=True)
class ReconstructionResult:
    """Output of :func:`reconstruct`.

    Attributes
    ----------
    faces : (m, 3) int32
        Triangles as indices into the input points, counter-clockwise seen from the
        side the normals point to.
    normals : (n, 3) float64
        Unit normals used (given and normalised, or estimated and oriented); a new
        array, NaN in the rows not meshed (non-finite or repeated points).
    stats : ReconstructionStats
    """

    faces: np.ndarray
    normals: np.ndarray
    stats: ReconstructionStats


def first_occurrences(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The rows of ``idx`` whose point did not occur earlier in ``idx``, in order.

    Duplicates share their x: one sort of x finds the few runs of equal x, and only those
    rows are compared on all three coordinates (several times faster than
    ``np.unique(axis=0)`` on clouds with few duplicates)."""
    if len(idx) < 2:
        return idx
    x = points[idx, 0]
    order = np.argsort(x)  # need not be stable: the rows of each run are sorted below
    xs = x[order]
    same_x = xs[1:] == xs[:-1]
    if not same_x.any():
        return idx
    in_run = np.zeros(len(idx), bool)
    in_run[1:] |= same_x
    in_run[:-1] |= same_x
    cand = np.sort(order[in_run])  # positions in idx, in input order
    p = points[idx[cand]]
    sub = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))  # stable: the first occurrence leads a run
    q = p[sub]
    repeat = np.zeros(len(cand), bool)
    repeat[1:] = (q[1:] == q[:-1]).all(axis=1)
    keep = np.ones(len(idx), bool)
    keep[cand[sub[repeat]]] = False
    return idx[keep]


def estimate_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of a (sub)sample of the points.

    Parameters
    ----------
    points : (n, 3) float64
    sample : int
        At most this many points are queried (chosen deterministically).

    Returns
    -------
    float
        The median distance from a point to its nearest other point.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    if len(points) > sample:
        idx = np.random.default_rng(seed).choice(len(points), sample, replace=False)
        query = points[np.sort(idx)]
    else:
        query = points
    d, _ = tree.query(query, k=2, workers=-1)
    nn = d[:, 1]
    nn = nn[nn > 0]
    if len(nn) == 0:
        raise InputError("all points are identical")
    return float(np.median(nn))


#: a first ball wider than this many diagonals of the cloud's bounding box is refused:
#: all the cloud is in one cell of the pivot's grid, and every pivot visits every point
MAX_DIAMETER_DIAGONALS = 4.0


def check_diameter(diameter: float | None, diagonal: float) -> None:
    """Refuse a given ball diameter far beyond the cloud's size (``diagonal``: of its
    bounding box), before the long and useless run it would make.

    Raises
    ------
    ConfigError
    """
    if diameter is not None and diagonal > 0 and diameter > MAX_DIAMETER_DIAGONALS * diagonal:
        raise ConfigError(
            f"--diameter {diameter:g} is more than {MAX_DIAMETER_DIAGONALS:g} times the size of the cloud "
            f"(bounding box diagonal {diagonal:.6g})"
        )


def no_triangle_message(diameters: list[float]) -> str:
    """The problem of a run that made no triangle (it fails: an empty mesh is no output)."""
    if not diameters:
        return "no triangle could be made"
    span = f"{diameters[0]:.6g}" if len(diameters) == 1 else f"{diameters[0]:.6g} to {diameters[-1]:.6g}"
    return f"no triangle could be made with ball diameters {span} (see --diameter)"


def _own_float64(a: np.ndarray, rows: np.ndarray | None = None, copy: bool = True) -> np.ndarray:
    """A new C-contiguous float64 copy of ``a`` (n, 3), or of its ``rows`` only; without
    ``copy``, ``a`` itself when it already is a writeable C-contiguous float64 array."""
    if rows is None:
        if not copy and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
            return a
        return np.array(a, dtype=np.float64, order="C")  # np.array copies, even float64 input
    return np.take(a, rows, axis=0).astype(np.float64, copy=False)


def _as_float(a: np.ndarray) -> np.ndarray:
    """``a`` itself when float32 or float64 (both convert to float64 exactly), else as float64."""
    a = np.asarray(a)
    return a if a.dtype == np.float32 or a.dtype == np.float64 else np.asarray(a, dtype=np.float64)


def _prepare_normals(
    points: np.ndarray, normals: np.ndarray | None, settings: Settings, centre: np.ndarray | None = None
) -> tuple[np.ndarray, str, str, float | None]:
    """The normals to pivot with, where they came from and which way they face.

    Parameters
    ----------
    points : (n, 3) float64
        The points, less ``centre``.
    normals : (n, 3) float64, optional
        The reconstruction's own copy of the input normals (normalised in place when
        used), or ``None`` to estimate them.
    settings : Settings
        ``settings.viewpoint`` is in the input's coordinates.
    centre : (3,) float64, optional
        What was subtracted from the input's coordinates to make ``points``; the
        viewpoint is moved alike.

    Returns
    -------
    normals : (n, 3) float64
        C-contiguous unit normals, not shared with anything outside the reconstruction.
    source : str
        ``"input"`` or ``"estimated"``.
    orientation : str
        ``"input"`` (given normals as given), ``"viewpoint"``, ``"up"`` or ``"outward"``.
    steep_share : float or None
        :func:`~hybrid_mesher.normals.steep_share` of the points, when measured on the way.
    """
    if settings.normals == "input" and normals is None:
        raise InputError("--normals input was given but the input has no normals (nx, ny, nz)")
    eye = None
    if settings.viewpoint is not None:
        eye = np.asarray(settings.viewpoint, np.float64)
        if centre is not None:
            eye = eye - centre
    use_given = normals is not None and settings.normals in ("auto", "input")
    if use_given:
        length = np.linalg.norm(normals, axis=1)
        good = np.isfinite(length) & (length > 1e-12)
        if good.all():
            normals /= length[:, None]
            if eye is None:
                return normals, "input", "input", None
            from . import normals as normals_module

            return normals_module.orient_normals_towards(points, normals, eye), "input", "viewpoint", None
        logger.warning("%d input normals are zero or not finite; estimating all normals", int((~good).sum()))
    from . import normals as normals_module  # (and scipy.spatial: only when estimating)

    estimated = normals_module.estimate_oriented_normals(
        points, k=settings.normal_neighbors, orient=settings.orient, viewpoint=eye
    )
    if estimated.balance is not None:
        logger.info("normals face %s (surface balance %.2f)", estimated.rule, estimated.balance)
    return estimated.normals, "estimated", estimated.rule, estimated.steep_share


#: with the default ``max_hole``, holes wider than this many radii of the largest ball stay
#: open (point-free openings of the object: a scan's base or border), see
#: :func:`~hybrid_mesher.holes.fill_holes`; the limit grows with a larger ``max_hole``
HOLE_WIDTH_BALLS = 1.0


def hole_width_limit(settings: Settings, largest_diameter: float) -> float:
    """Widest hole filled: ``HOLE_WIDTH_BALLS`` radii of the largest ball for the default
    ``max_hole``, in proportion for another (a user asking for longer loops asks for wider
    holes too)."""
    return HOLE_WIDTH_BALLS * 0.5 * largest_diameter * settings.max_hole / Settings.max_hole


#: unreached points are inserted into the surface when at most this many initial ball
#: diameters away from it along their normal (about half the spacing of a lattice)
INSERT_DISTANCE = 0.25


def _take_fragments(faces: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Take the small fragments (:mod:`hybrid_mesher.fragments`) out of the mesh.

    They go before hole filling: a fragment lying in a hole (often a lone triangle the
    noise turned over) would keep the hole's patch out, while its points are inserted
    afterwards anyway.

    Parameters
    ----------
    faces : (m, 3) int
        Overwritten (the caller's own array: a large mesh is not copied to drop a few rows).
    n_points : int

    Returns
    -------
    faces : (m - k, 3) int
        The mesh without them.
    fragments : (k, 3) int
        Their faces.
    """
    from .fragments import fragment_faces
    from .topology import keep_rows_in_place

    in_fragment = fragment_faces(faces, n_points)
    fragments = faces[in_fragment]
    if len(fragments):
        faces = keep_rows_in_place(faces, ~in_fragment)
    return faces, fragments


def _insert_unreached(
    points: np.ndarray, normals: np.ndarray, faces: np.ndarray, max_distance: float, fragments: np.ndarray,
    unreached: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Insert the points no face uses into the faces they lie on, those of the fragments
    taken out (:func:`_take_fragments`) among them.

    Parameters
    ----------
    points, normals : (n, 3) float64
    faces : (m, 3) int
    max_distance : float
        Largest distance from a point to its face along the point's normal.
    fragments : (k, 3) int
        The fragments' faces: those whose points all stay out of the surface are added back.
    unreached : (n,) bool or None
        The points no face uses, when known (else found here).

    Returns
    -------
    faces : (m', 3) int32
        ``faces`` with the faces split by the inserted points (two more per point).
    inserted : int
    """
    from .topology import faces_touching, vertex_mask

    if unreached is None:
        unreached = ~vertex_mask(len(points), faces)
    candidates = np.flatnonzero(unreached)
    inserted = 0
    went_in = candidates[:0]
    if len(candidates):
        from .insertion import INSERTED, insert_points

        result = insert_points(points, normals, faces, candidates, max_distance=max_distance, candidates_unused=True)
        faces, went_in = result.faces, candidates[result.status == INSERTED]
        inserted = len(went_in)
    if len(fragments):
        # a fragment face whose points all stayed out of the surface is kept (a hole's
        # patch or an insertion may have put some of them into it)
        now_used = ~unreached
        now_used[went_in] = True
        kept = ~faces_touching(now_used, fragments)
        logger.debug("%d fragment faces dissolved, %d kept", int((~kept).sum()), int(kept.sum()))
        if kept.any():
            faces = np.concatenate([faces, fragments[kept].astype(faces.dtype)])
    return faces, inserted


def faces_up(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the faces (m, 3) whose normal has z > 0."""
    f = np.asarray(faces, np.int64)
    a, b, c = points[f[:, 0]], points[f[:, 1]], points[f[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) > 0


def _facing_up(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The faces (m, 3) whose normal has z > 0: a hole patch's triangles face the average of
    the faces around the hole, and a few of them may still face down."""
    up = faces_up(points, faces)
    return faces if up.all() else faces[up]


def reconstruct(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    diameter: float | None = None,
    *,
    settings: Settings | None = None,
    progress: ProgressCallback | None = None,
    initial_faces: np.ndarray | None = None,
    workers: int = 1,
    copy: bool = True,
) -> ReconstructionResult:
    """Mesh a point cloud: ball pivoting with growing balls, then Delaunay hole filling.

    Parameters
    ----------
    points : (n, 3) float
        Point coordinates. Rows with non-finite coordinates are left out of the mesh
        (no face references them). Only read: the work is done on a float64 copy.
    normals : (n, 3) float, optional
        Per-point normals; estimated (PCA + orientation) when absent or when
        ``settings.normals == "estimate"``. Only read, as ``points``.
    diameter : float, optional
        Initial ball diameter; overrides ``settings.diameter``. Chosen from the point
        spacing when neither gives one.
    settings : Settings, optional
        All other options (growth, maximum diameter, hole size, ...).
    progress : callable(stage, done, total), optional
        Called after each stage.
    initial_faces : (f, 3) int, optional
        Triangles already decided (used to continue a mesh across a slice seam).
    workers : int
        Threads pivoting the regions of a large cloud at the same time; the output does
        not depend on it.
    copy : bool
        False: ``points`` and ``normals``, when writeable C-contiguous float64 arrays,
        are worked on directly instead of copied (their contents are undefined after the
        call, and the result's normals may be ``normals`` itself): for callers that do
        not need them afterwards, one copy of the cloud less.

    Returns
    -------
    ReconstructionResult

    Raises
    ------
    InputError
        Fewer than 3 usable points, or all points identical or collinear.
    """
    settings = settings or Settings()
    if diameter is not None:
        settings = replace(settings, diameter=float(diameter))
    # The caller's arrays are only read (float32 ones too: their checks below come out
    # as in float64); the work is done on one float64 copy of each, made here.
    pts = _as_float(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {pts.shape}")
    n_total = len(pts)
    stats = ReconstructionStats(points=n_total)
    finite = np.isfinite(pts).all(axis=1)
    # exact duplicates are meshed once: only the first occurrence takes part
    keep_idx = first_occurrences(pts, np.flatnonzero(finite))
    del finite
    if len(keep_idx) < 3:
        raise InputError(f"too few usable points: {len(keep_idx)} (at least 3 are needed)")
    every = len(keep_idx) == n_total
    rows = None if every else keep_idx  # the rows meshed; None: all of them
    # our own copy: the pivot reorders it in place, and no caller's array is ever changed
    local = _own_float64(pts, rows, copy)
    del pts
    # centring keeps full precision for projected coordinates with large offsets
    # (max(max, -min): |local| without an (n, 3) temporary)
    centre = np.round(local.mean(axis=0), 0) if max(local.max(), -local.min()) > 1e3 else np.zeros(3)
    if centre.any():
        local -= centre
    extent = local.max(axis=0) - local.min(axis=0)
    if extent.max() == 0.0:
        raise InputError("all points are identical")
    s = np.linalg.svd(local - local.mean(axis=0), compute_uv=False)
    if s[1] <= 1e-12 * s[0]:
        raise InputError("all points are collinear")
    check_diameter(settings.diameter, float(np.linalg.norm(extent)))

    t0 = time.perf_counter()
    given = None
    if normals is not None and settings.normals in ("auto", "input"):
        given = _own_float64(_as_float(normals), rows, copy)  # normalised in place
    local_normals, stats.normals_source, stats.orientation, steep = _prepare_normals(local, given, settings, centre)
    del given
    # reordered in place by the pivot: float64 and C-contiguous (already so, then no copy)
    local_normals = np.ascontiguousarray(local_normals, dtype=np.float64)
    stats.normals_time_s = time.perf_counter() - t0
    if progress:
        progress("normals", 1, 1)
    # The normals the ball, the hole filler and the insertion agree with. A height field
    # is meshed as seen from above: with every normal +z, a triangle is made only where its
    # normal has z > 0 (the ball rests on top of the surface), a point is located straight
    # below or above its face, and canopies become sheets over the ground rather than
    # closed blobs half of which face down. (Asked for, or decided under the up rule; a
    # streamed slice is told.)
    pivot_normals = local_normals
    if settings.height_field or (settings.height_field is None and stats.orientation == "up"):
        from . import normals as normals_module

        stats.height_field = settings.height_field or normals_module.is_height_field(
            local, settings.normal_neighbors, steep=steep
        )
        if stats.height_field:
            pivot_normals = np.zeros_like(local_normals)
            pivot_normals[:, 2] = 1.0
            logger.info("meshed as a height field seen from above (every face facing up)")

    if settings.diameter is None:
        from .spacing import estimate_spacing_profile, log_chosen_diameter

        measured = estimate_spacing_profile(local)
        d0 = measured.diameter
        settings.with_chosen_diameter(d0)  # (checks it against --max-diameter)
        log_chosen_diameter(measured)
    else:
        d0 = settings.diameter
    stats.diameter = d0
    diameters = settings.diameters(d0)

    init_local = None
    if initial_faces is not None and len(initial_faces):
        remap = np.full(n_total, -1, np.int64)
        remap[keep_idx] = np.arange(len(keep_idx))
        init_local = remap[np.asarray(initial_faces, np.int64)]
        init_local = init_local[(init_local >= 0).all(axis=1)]
        del remap
    del keep_idx  # not held through the pivot when every row is meshed
    # imported only now (numba with it): a caller may be loading it in the background
    # meanwhile (see files.mesh_file), and the checks above need not wait for it
    from .pivot import ball_pivot

    t0 = time.perf_counter()
    on_pass = (lambda done, total: progress("pivot", done, total)) if progress else None
    pivoted = ball_pivot(
        local,
        pivot_normals,
        diameters,
        initial_faces=init_local,
        rotate_ball=settings.rotate_ball,
        on_pass=on_pass,
        region_points=settings.region_points,
        workers=workers,
        in_place=True,  # both arrays are this function's own (sorted by cell, then restored)
    )
    stats.pivot_time_s = time.perf_counter() - t0
    stats.passes = [PassStats(p.diameter, p.triangles_added, p.seeds, p.points_reached) for p in pivoted.passes]
    faces_local = pivoted.faces
    pivoted_boundary = pivoted.boundary_edges
    boundary_vertices = pivoted.boundary_vertices
    del pivoted

    t0 = time.perf_counter()
    unreached = None  # (n,) bool: the points no face uses, once known
    fragments = faces_local[:0]
    if settings.insert_unreached and len(faces_local):
        faces_local, fragments = _take_fragments(faces_local, len(local))
    # a closed surface has no hole to fill: skip the boundary search over all edges
    if settings.max_hole > 0 and pivoted_boundary != 0:
        from .holes import fill_holes  # (and scipy.spatial: only when there are holes)

        unreached = np.ones(len(local), bool)
        unreached[faces_local.ravel()] = False
        # points no ball reached are inserted afterwards anyway: small loops need not take them
        # (which keeps nearly every loop on the compiled path)
        filled = fill_holes(
            local, pivot_normals, faces_local, max_hole_edges=settings.max_hole, unreached=unreached,
            insert_later=settings.insert_unreached, max_width=hole_width_limit(settings, diameters[-1]),
            boundary_vertices=boundary_vertices,
        )
        faces_local = np.asarray(filled.faces)
        unreached = filled.unreached
        if stats.height_field:
            kept = len(faces_local)
            faces_local = _facing_up(local, faces_local)
            if len(faces_local) < kept:
                unreached = None  # (faces were dropped: found again)
        stats.holes_found = filled.holes_found
        stats.holes_filled = filled.holes_filled
        stats.points_added_by_filling = filled.points_added
    stats.fill_time_s = time.perf_counter() - t0
    if progress:
        progress("holes", 1, 1)
    if settings.insert_unreached and (len(faces_local) or len(fragments)):
        faces_local, stats.points_inserted = _insert_unreached(
            local, pivot_normals, faces_local, INSERT_DISTANCE * d0, fragments, unreached
        )
    del fragments, unreached
    del local

    if every:
        faces = faces_local.astype(np.int32, copy=False)  # every point kept: indices unchanged
    else:
        faces = rows.astype(np.int32)[faces_local]
    if every:
        out_normals = local_normals  # a new array (normalised or estimated), not the caller's
    else:
        out_normals = np.full((n_total, 3), np.nan)
        out_normals[rows] = local_normals
    stats.triangles = len(faces)
    # a flag per point (np.bincount would first copy the indices as int64: 8 bytes each)
    used = np.zeros(n_total, bool)
    used[faces.ravel()] = True
    stats.points_used = int(np.count_nonzero(used))
    del used
    logger.info("%d triangles, %d of %d points used", stats.triangles, stats.points_used, n_total)
    return ReconstructionResult(faces=faces, normals=out_normals, stats=stats)
