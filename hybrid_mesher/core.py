"""In-core reconstruction, as stages: prepare the points, resolve the normals, choose the
ball diameters, pivot, fill the holes, insert the points left out.

:func:`reconstruct` composes the stages for one cloud; a streamed slice
(:func:`hybrid_mesher.streaming.tasks.mesh_slice`) and a scan set's one layer
(:func:`hybrid_mesher.scans.reconstruct_scans`) compose the same ones (see
``docs/architecture.md``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .config import Settings
from .errors import ConfigError, InputError, ReconstructionError
from .normals_policy import MESHING_NORMALS, NormalsPolicy, ResolvedNormals, meshing_normals, resolve_normals
from .concurrency import beside
from .spacing import MEASURED_BESIDE_POINTS, SpacingEstimate, estimate_spacing_profile, log_chosen_diameter
from .stats import PassStats, ProgressCallback

__all__ = [
    "PassStats",
    "PreparedPoints",
    "ReconstructionStats",
    "ReconstructionResult",
    "check_diameter",
    "choose_diameters",
    "close_holes",
    "estimate_spacing",
    "insert_unreached",
    "mesh_points",
    "take_fragments",
    "pivot_surface",
    "prepare_points",
    "reconstruct",
]

logger = logging.getLogger(__name__)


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
    normals : (n, 3) float32
        Unit normals used (given and normalised, or estimated and oriented); a new
        array, NaN in the rows not meshed (non-finite or repeated points).
    stats : ReconstructionStats
    """

    faces: np.ndarray
    normals: np.ndarray
    stats: ReconstructionStats


def first_occurrences(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The rows of ``idx`` whose point did not occur earlier in ``idx``, in order.

    Duplicates share a 64-bit hash of their coordinates' bits: one sort of the hashes
    finds the few rows that share theirs, and only those are compared on all three
    coordinates (several times faster than ``np.unique(axis=0)`` on clouds with few
    duplicates, and than a sort on x alone where x takes few values, as in LiDAR).

    Parameters
    ----------
    points : (n, 3) float
        Finite coordinates at the rows ``idx``.
    idx : (k,) int
    """
    if len(idx) < 2:
        return idx
    p = points[idx].astype(np.float64, copy=False)  # (a copy: the fancy index makes one)
    p += 0.0  # (-0.0 becomes 0.0: equal coordinates, equal bits)
    bits = p.view(np.uint64)
    key = bits[:, 0] * _ROW_HASH[0]
    key ^= bits[:, 1] * _ROW_HASH[1]
    key ^= bits[:, 2] * _ROW_HASH[2]
    del p, bits
    order = np.argsort(key)  # need not be stable: the rows of each run are sorted below
    ks = key[order]
    same_key = ks[1:] == ks[:-1]
    if not same_key.any():
        return idx
    in_run = np.zeros(len(idx), bool)
    in_run[1:] |= same_key
    in_run[:-1] |= same_key
    cand = np.sort(order[in_run])  # positions in idx, in input order
    p = points[idx[cand]]
    sub = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))  # stable: the first occurrence leads a run
    q = p[sub]
    repeat = np.zeros(len(cand), bool)
    repeat[1:] = (q[1:] == q[:-1]).all(axis=1)
    keep = np.ones(len(idx), bool)
    keep[cand[sub[repeat]]] = False
    return idx[keep]


#: odd multipliers mixing the bits of x, y and z into one key (wrapping uint64 products);
#: the first is ``hashing.HASH_MULTIPLIER``, written out: that module loads numba
_ROW_HASH = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9))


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
        raise ConfigError.naming(
            f"$diameter {diameter:g} is more than {MAX_DIAMETER_DIAGONALS:g} times the size of the cloud "
            f"(bounding box diagonal {diagonal:.6g})"
        )


def no_triangle_error(path: str, diameters: list[float]) -> ReconstructionError:
    """The error of a run on ``path`` that made no triangle (it fails: an empty mesh is no output)."""
    if not diameters:
        return ReconstructionError.of(path, "no triangle could be made")
    span = f"{diameters[0]:.6g}" if len(diameters) == 1 else f"{diameters[0]:.6g} to {diameters[-1]:.6g}"
    return ReconstructionError.naming(f"no triangle could be made with ball diameters {span} (see $diameter)", path)


def _own_copy(a: np.ndarray, dtype, rows: np.ndarray | None = None, copy: bool = True) -> np.ndarray:
    """A new C-contiguous copy of ``a`` (n, 3) in ``dtype``, or of its ``rows`` only; without
    ``copy``, ``a`` itself when it already is a writeable C-contiguous array of ``dtype``.
    (float64 for the points; float32 for the normals, see
    :data:`~hybrid_mesher.normals_policy.MESHING_NORMALS`.)"""
    if rows is None:
        if not copy and a.dtype == dtype and a.flags.c_contiguous and a.flags.writeable:
            return a
        return np.array(a, dtype=dtype, order="C")  # np.array copies, even input of that dtype
    return np.take(a, rows, axis=0).astype(dtype, copy=False)


def _as_float(a: np.ndarray) -> np.ndarray:
    """``a`` itself when float32 or float64 (both convert to float64 exactly), else as float64."""
    a = np.asarray(a)
    return a if a.dtype == np.float32 or a.dtype == np.float64 else np.asarray(a, dtype=np.float64)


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


def take_fragments(faces: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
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


def insert_unreached(
    points: np.ndarray, normals: np.ndarray, faces: np.ndarray, max_distance: float, fragments: np.ndarray,
    unreached: np.ndarray | None = None, overwrite_faces: bool = False,
) -> tuple[np.ndarray, int]:
    """Insert the points no face uses into the faces they lie on, those of the fragments
    taken out (:func:`take_fragments`) among them.

    Parameters
    ----------
    points : (n, 3) float64
    normals : (n, 3) float32
    faces : (m, 3) int
    max_distance : float
        Largest distance from a point to its face along the point's normal.
    fragments : (k, 3) int
        The fragments' faces: those whose points all stay out of the surface are added back.
    unreached : (n,) bool or None
        The points no face uses, when known (else found here).
    overwrite_faces : bool
        The caller gives ``faces`` up: the output may be written over them and after them
        (see :func:`~hybrid_mesher.topology.append_rows`).

    Returns
    -------
    faces : (m', 3) int32
        ``faces`` with the faces split by the inserted points (two more per point).
    inserted : int
    """
    from .topology import append_rows, faces_touching, vertex_mask

    if unreached is None:
        unreached = ~vertex_mask(len(points), faces)
    candidates = np.flatnonzero(unreached)
    inserted = 0
    went_in = candidates[:0]
    if len(candidates):
        from .insertion import INSERTED, insert_points

        result = insert_points(points, normals, faces, candidates, max_distance=max_distance, candidates_unused=True,
                               overwrite_faces=overwrite_faces)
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
            faces = append_rows(faces, fragments[kept], in_place=overwrite_faces)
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




# --------------------------------------------------------------------------- stages


@dataclass
class PreparedPoints:
    """The points a reconstruction meshes (see :func:`prepare_points`).

    Attributes
    ----------
    points : (k, 3) float64
        The reconstruction's own C-contiguous copy of the usable rows (finite, first
        occurrences), less ``centre``; the pivot reorders it in place.
    normals : (k, 3) float64 or None
        Its own copy of the given normals of those rows (taken by :func:`resolve_normals`).
    rows : (k,) int64 or None
        The input rows meshed, increasing; ``None``: every row.
    n_input : int
        Rows of the input.
    centre : (3,) float64
        Subtracted from the input's coordinates (0 unless they are large).
    diagonal : float
        Of the points' bounding box.
    """

    points: np.ndarray
    normals: np.ndarray | None
    rows: np.ndarray | None
    n_input: int
    centre: np.ndarray
    diagonal: float

    def take_normals(self) -> np.ndarray | None:
        """The given normals, no longer held here (they become the run's normals)."""
        normals, self.normals = self.normals, None
        return normals

    def local_faces(self, faces: np.ndarray | None) -> np.ndarray | None:
        """Input faces (f, 3) as rows of :attr:`points`, those on a row not meshed left out."""
        if faces is None or not len(faces):
            return None
        if self.rows is None:
            local = np.array(faces, np.int64)
        else:
            remap = np.full(self.n_input, -1, np.int64)
            remap[self.rows] = np.arange(len(self.rows))
            local = remap[np.asarray(faces, np.int64)]
        return local[(local >= 0).all(axis=1)]

    def input_faces(self, faces: np.ndarray) -> np.ndarray:
        """Faces (m, 3) over :attr:`points` as input rows, int32."""
        if self.rows is None:
            return faces.astype(np.int32, copy=False)  # every point kept: indices unchanged
        return self.rows.astype(np.int32)[faces]

    def input_normals(self, normals: np.ndarray) -> np.ndarray:
        """Normals (k, 3) of :attr:`points` as (n, 3) over the input rows, NaN in the others."""
        if self.rows is None:
            return normals
        out = np.full((self.n_input, 3), np.nan)
        out[self.rows] = normals
        return out


def prepare_points(points: np.ndarray, normals: np.ndarray | None = None, *, copy: bool = True) -> PreparedPoints:
    """The first stage: the usable points, in the reconstruction's own float64 copy.

    Rows with a non-finite coordinate are left out, exact duplicates are meshed once (the
    first occurrence), and coordinates far from the origin are centred (which keeps full
    precision for projected coordinates with large offsets).

    Parameters
    ----------
    points : (n, 3) float
        Only read (float32 too: the checks come out as in float64).
    normals : (n, 3) float, optional
        Given normals to copy alike (``None``: none given, or not to be used).
    copy : bool
        False: writeable C-contiguous float64 points and float32 normals are worked on
        directly.

    Returns
    -------
    PreparedPoints

    Raises
    ------
    InputError
        Bad shape, fewer than 3 usable points, or all points identical or collinear.
    """
    pts = _as_float(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {pts.shape}")
    n_total = len(pts)
    finite = np.isfinite(pts).all(axis=1)
    keep_idx = first_occurrences(pts, np.flatnonzero(finite))
    del finite
    if len(keep_idx) < 3:
        raise InputError(f"too few usable points: {len(keep_idx)} (at least 3 are needed)")
    rows = None if len(keep_idx) == n_total else keep_idx
    del keep_idx  # (not held through the pivot when every row is meshed)
    local = _own_copy(pts, np.float64, rows, copy)
    del pts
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
    given = None if normals is None else _own_copy(_as_float(normals), MESHING_NORMALS, rows, copy)  # normalised in place
    return PreparedPoints(local, given, rows, n_total, centre, float(np.linalg.norm(extent)))


def choose_diameters(points: np.ndarray, settings: Settings, measured: SpacingEstimate | None = None) -> list[float]:
    """The ball diameters of the passes: from ``settings.diameter``, else from the spacing
    (``measured``: :func:`~hybrid_mesher.spacing.estimate_spacing_profile` of ``points``,
    when the caller has it).

    Raises
    ------
    ConfigError
        A chosen diameter above ``settings.max_diameter``.
    """
    if settings.diameter is not None:
        return settings.diameters(settings.diameter)
    if measured is None:
        measured = estimate_spacing_profile(points)
    settings.with_chosen_diameter(measured.diameter)  # (checks it against --max-diameter)
    log_chosen_diameter(measured)
    return settings.diameters(measured.diameter)


def pivot_surface(
    points: np.ndarray,
    normals: np.ndarray,
    diameters: list[float],
    settings: Settings,
    *,
    initial_faces: np.ndarray | None = None,
    rotate_ball: bool | None = None,
    workers: int = 1,
    progress: ProgressCallback | None = None,
) -> Any:
    """The pivoting stage: :func:`~hybrid_mesher.pivot.ball_pivot` with the passes of
    ``diameters``, on arrays the caller owns (reordered, then restored, in place).

    ``rotate_ball`` (default ``settings.rotate_ball``) is the caller's to decide: normals
    oriented towards scanners do not want it.

    Returns
    -------
    hybrid_mesher.pivot.PivotResult
    """
    # imported only now (numba with it): a caller may be loading it in the background
    # meanwhile (see files.mesh_file), and the checks before need not wait for it
    from .pivot import ball_pivot

    on_pass = (lambda done, total: progress("pivot", done, total)) if progress else None
    return ball_pivot(
        points, normals, diameters, initial_faces=initial_faces,
        rotate_ball=settings.rotate_ball if rotate_ball is None else rotate_ball,
        on_pass=on_pass, region_points=settings.region_points, workers=workers, in_place=True,
    )


def close_holes(
    points: np.ndarray,
    normals: np.ndarray,
    faces: np.ndarray,
    settings: Settings,
    largest_diameter: float,
    *,
    unreached: np.ndarray,
    insert_later: bool,
    boundary_vertices: np.ndarray | None = None,
    removable: np.ndarray | None = None,
    overwrite_faces: bool = False,
) -> Any:
    """The hole-filling stage: :func:`~hybrid_mesher.holes.fill_holes` with the loops and
    widths ``settings`` allow (see :func:`hole_width_limit`); ``overwrite_faces``: the
    caller gives ``faces`` up (the output may be written over them).

    Returns
    -------
    hybrid_mesher.holes.HoleFillResult
    """
    from .holes import fill_holes  # (and scipy.spatial: only when there are holes)

    return fill_holes(
        points, normals, faces, max_hole_edges=settings.max_hole, unreached=unreached, removable=removable,
        insert_later=insert_later, max_width=hole_width_limit(settings, largest_diameter),
        boundary_vertices=boundary_vertices, overwrite_faces=overwrite_faces,
    )


def _pivot_and_fill(
    prepared: PreparedPoints, along: np.ndarray, diameters: list[float], settings: Settings, stats: ReconstructionStats,
    *, rotate_ball: bool | None, initial_faces: np.ndarray | None, workers: int, progress: ProgressCallback | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Pivot, take the small fragments out (when the points left out are inserted), then
    fill the holes (of a surface that has any); fills ``stats``. Returns the faces over
    ``prepared.points``, the fragments' faces and the points no face uses (``None``: not known)."""
    local = prepared.points
    t0 = time.perf_counter()
    pivoted = pivot_surface(local, along, diameters, settings, initial_faces=prepared.local_faces(initial_faces),
                            rotate_ball=rotate_ball, workers=workers, progress=progress)
    stats.pivot_time_s = time.perf_counter() - t0
    stats.passes = list(pivoted.passes)
    faces, n_boundary, boundary_vertices = pivoted.faces, pivoted.boundary_edges, pivoted.boundary_vertices
    del pivoted
    t0 = time.perf_counter()
    unreached = None
    fragments = faces[:0]
    if settings.insert_unreached and len(faces):
        # out before hole filling (a fragment in a hole would keep its patch out); their
        # points are inserted afterwards
        faces, fragments = take_fragments(faces, len(local))
    # a closed surface has no hole to fill: skip the boundary search over all edges
    if settings.max_hole > 0 and n_boundary != 0:
        unreached = np.ones(len(local), bool)
        unreached[faces.ravel()] = False
        # points no ball reached are inserted afterwards anyway: small loops need not take
        # them (which keeps nearly every loop on the compiled path)
        # (the faces are the pivot's: the output may go over them and the room after them)
        filled = close_holes(local, along, faces, settings, diameters[-1], unreached=unreached,
                             insert_later=settings.insert_unreached, boundary_vertices=boundary_vertices,
                             overwrite_faces=True)
        faces, unreached = np.asarray(filled.faces), filled.unreached
        if stats.height_field:
            kept = len(faces)
            faces = _facing_up(local, faces)
            if len(faces) < kept:
                unreached = None  # (faces were dropped: found again)
        stats.holes_found, stats.holes_filled = filled.holes_found, filled.holes_filled
        stats.points_added_by_filling = filled.points_added
    stats.fill_time_s = time.perf_counter() - t0
    if progress:
        progress("holes", 1, 1)
    return faces, fragments, unreached


def mesh_points(
    prepared: PreparedPoints,
    settings: Settings,
    policy: NormalsPolicy,
    *,
    rotate_ball: bool | None = None,
    initial_faces: np.ndarray | None = None,
    workers: int = 1,
    progress: ProgressCallback | None = None,
) -> ReconstructionResult:
    """The stages after :func:`prepare_points`: resolve the normals (``policy``), choose the
    diameters, pivot, fill the holes, insert the points left out.

    Parameters
    ----------
    prepared : PreparedPoints
        Its arrays are worked on (their contents are undefined afterwards).
    settings : Settings
    policy : NormalsPolicy
    rotate_ball : bool, optional
        Overrides ``settings.rotate_ball``.
    initial_faces : (f, 3) int, optional
        Input faces already decided.
    workers : int
    progress : callable(stage, done, total), optional

    Returns
    -------
    ReconstructionResult
    """
    stats = ReconstructionStats(points=prepared.n_input)
    t0 = time.perf_counter()
    spaced = settings.diameter is None and workers > 1 and len(prepared.points) >= MEASURED_BESIDE_POINTS
    with beside(spaced, estimate_spacing_profile, prepared.points) as measured:  # (orienting uses one core)
        resolved = resolve_normals(prepared.points, prepared.take_normals(), policy, prepared.centre)
        stats.normals_source, stats.orientation = resolved.source, resolved.orientation
        stats.normals_time_s = time.perf_counter() - t0
        if progress:
            progress("normals", 1, 1)
        along, stats.height_field = meshing_normals(prepared.points, resolved, policy)
        diameters = choose_diameters(prepared.points, settings, measured() if spaced else None)
    stats.diameter = diameters[0]
    faces, fragments, unreached = _pivot_and_fill(prepared, along, diameters, settings, stats, rotate_ball=rotate_ball,
                                                  initial_faces=initial_faces, workers=workers, progress=progress)
    if settings.insert_unreached and (len(faces) or len(fragments)):
        faces, stats.points_inserted = insert_unreached(
            prepared.points, along, faces, INSERT_DISTANCE * diameters[0], fragments, unreached, overwrite_faces=True
        )
    del fragments, unreached, along
    return _result(prepared, faces, resolved, stats)


def _result(prepared: PreparedPoints, faces: np.ndarray, resolved: ResolvedNormals,
            stats: ReconstructionStats) -> ReconstructionResult:
    """The last stage: faces and normals over the input rows, and the counts."""
    prepared.points = None  # (the reconstruction's copy is not held with the result)
    faces = prepared.input_faces(faces)
    out_normals = prepared.input_normals(resolved.normals)  # a new array, not the caller's
    stats.triangles = len(faces)
    # a flag per point (np.bincount would first copy the indices as int64: 8 bytes each)
    used = np.zeros(prepared.n_input, bool)
    used[faces.ravel()] = True
    stats.points_used = int(np.count_nonzero(used))
    del used
    logger.info("%d triangles, %d of %d points used", stats.triangles, stats.points_used, prepared.n_input)
    return ReconstructionResult(faces=faces, normals=out_normals, stats=stats)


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
        False: ``points`` and ``normals``, when writeable C-contiguous arrays of float64
        and float32, are worked on directly instead of copied (their contents are undefined after the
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
    policy = NormalsPolicy.from_settings(settings)
    prepared = prepare_points(points, normals if policy.mode != "estimate" else None, copy=copy)
    check_diameter(settings.diameter, prepared.diagonal)
    return mesh_points(prepared, settings, policy, initial_faces=initial_faces, workers=workers, progress=progress)
