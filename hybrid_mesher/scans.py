"""Scan sets: several range scans of one object, placed in a common frame and meshed as one surface.

Real scans come as several range images, each in its scanner's frame, plus an alignment
(a Stanford ``.conf`` file, see :mod:`hybrid_mesher.io.conf`). Where scans overlap, their
points interleave at a fraction of the sample spacing and, through the registration error,
lie in two or three layers a fraction of the spacing apart. A ball sized for one scan
rolls over the outer layer and leaves the inner points out; a ball sized for the merged
density falls between the layers and joins them with tunnels. Both make a poor mesh
(on the Stanford bunny's 10 scans: 1.48 or 1.87 faces per point, 18,000 or 95,000
boundary edges, 1,800 or 16,000 handles).

Scan sets are therefore meshed in three steps:

1. **Normals** (:func:`scanner_normals`): PCA over each scan's own points, each normal turned
   towards the scanner that saw the point. A range scan sees only the side facing its
   scanner, so this orientation is right wherever PCA is (99.98 % of the bunny's points),
   and unlike graph propagation it cannot flip a whole region.
2. **One layer** (:func:`select_best_views`): where several scans cover the same spot, only
   the scan that saw it most squarely (largest ``|n . view|``) keeps its points there. The
   result is a single layer of the scans' own sampling, which ball pivoting
   (:func:`~hybrid_mesher.core.reconstruct`) meshes as cleanly as a single scan.
3. **All points** (:func:`~hybrid_mesher.insertion.insert_points`): the points left out are inserted into the
   surface they lie on, each splitting the triangle (or the edge) under it as seen along
   its own normal, followed by Delaunay edge flips in its tangent plane. Splits and flips
   keep the mesh edge-manifold and consistently oriented, and each inserted point adds
   two triangles, so the mesh keeps about two faces per point.

:func:`read_scans` reads and places the scans, :func:`reconstruct_scans` does the three
steps on arrays, and :func:`mesh_scans` goes file to file like
:func:`~hybrid_mesher.files.mesh_file`.

Scanner positions
-----------------
Each scan's scanner is stored as a homogeneous 4-vector in the common frame: ``(x, y, z, 1)``
for a position, ``(x, y, z, 0)`` for a direction towards a scanner far away. The Stanford
range scans are in a frame centred on the object (the turntable) and were taken looking
down its ``-z`` axis: the scanner is far out on the scan frame's ``+z`` axis, so its
direction in the common frame is ``(0, 0, 1) @ R``. (The scan frame's origin, ``t``, lies
inside the object: orienting towards it turns 78-97 % of the bunny's normals inwards.)
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

from . import __version__
from .config import Settings
from .core import ReconstructionStats, estimate_spacing, reconstruct
from .errors import ConfigError, InputError, ReconstructionError
from .files import MeshFileStats, _output_vertices, check_output_path, unusable_normals
from .io.conf import ScanPose, is_conf, read_conf
from .io.e57 import is_e57, read_e57
from .io.inputs import read_input
from .io.ply_reader import COORDINATE_PROPERTIES, NORMAL_PROPERTIES
from .io.ply_writer import PlyMeshWriter
from .normals import estimate_oriented_normals, orient_normals_towards, pca_normals
from .insertion import insert_points
from .stats import PeakMemoryMonitor, RunTimer

__all__ = [
    "SCANNER_MODES",
    "is_conf",
    "facing",
    "Scan",
    "ScanSet",
    "read_scans",
    "scanner_normals",
    "select_best_views",
    "ScanReconstructionStats",
    "ScanReconstruction",
    "reconstruct_scans",
    "MeshScansStats",
    "mesh_scans",
]

logger = logging.getLogger(__name__)

#: progress callback: (stage name, done, total)
ProgressCallback = Callable[[str, int, int], None]

#: where each scan's scanner is: ``"auto"`` (``"+z"`` for scans from a ``.conf`` file,
#: unknown for plain PLY files), ``"+z"`` (far out on the scan frame's +z axis),
#: ``"origin"`` (at the scan frame's origin) or ``"none"`` (unknown)
SCANNER_MODES = ("auto", "+z", "origin", "none")

#: another scan covers a point when it has a point within this many of its own spacings
#: (two: the registration error reaches 1.2 spacings at the 99th percentile on the bunny;
#: with one spacing, 0.5 % of the surface was meshed twice, 0.03 % with two)
COVER_RADIUS = 2.0
#: ... and that point's normal is within 60 degrees of the point's own (the two sides of a
#: thin part never cover each other)
COVER_MIN_COS = 0.5
#: points farther than this many scan spacings from the one-layer surface are not inserted
#: (the bunny's registration error is 0.2 spacings at the median, 0.6 at the 90th percentile)
INSERT_DISTANCE = 1.0



# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Scan:
    """One scan of a :class:`ScanSet`.

    Attributes
    ----------
    path : str
        The PLY file.
    start, stop : int
        Its rows ``start:stop`` in the set's arrays.
    pose : ScanPose or None
        Its pose from a ``.conf`` file; ``None`` for a PLY file given directly (already in
        the common frame).
    scanner : (4,) float64
        Scanner position ``(x, y, z, 1)`` or direction ``(x, y, z, 0)`` in the common frame;
        all NaN when unknown.
    points_dropped : int
        Rows with a non-finite coordinate, left out.
    """

    path: str
    start: int
    stop: int
    pose: ScanPose | None
    scanner: np.ndarray
    points_dropped: int = 0

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class ScanSet:
    """Several scans in one common frame.

    Attributes
    ----------
    points : (n, 3) float64
        All finite points, scan after scan, in the common frame.
    normals : (n, 3) float64 or None
        The files' ``nx, ny, nz`` turned into the common frame, when every scan has them.
    vertex : (n,) structured ndarray
        The vertex properties all scans share (in the first scan's order), coordinates and
        normals in the common frame, for writing.
    scan_index : (n,) int32
        Scan of each point.
    scans : list of Scan
    sources : list of str
        The inputs as given (``.conf`` and PLY paths).
    """

    points: np.ndarray
    normals: np.ndarray | None
    vertex: np.ndarray
    scan_index: np.ndarray
    scans: list[Scan]
    sources: list[str]

    def __len__(self) -> int:
        return len(self.points)

    @property
    def scanners(self) -> np.ndarray:
        """(k, 4) float64: every scan's scanner (NaN rows where unknown)."""
        return np.array([s.scanner for s in self.scans], dtype=np.float64).reshape(-1, 4)

    @property
    def points_dropped(self) -> int:
        """Input rows left out because of a non-finite coordinate."""
        return sum(s.points_dropped for s in self.scans)


def _as_inputs(inputs: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    if isinstance(inputs, (str, os.PathLike)):
        return [os.fspath(inputs)]
    out = [os.fspath(p) for p in inputs]
    if not out:
        raise InputError("no input files")
    return out


def _scanner(mode: str, pose: ScanPose | None) -> np.ndarray:
    if mode == "auto":
        mode = "+z" if pose is not None else "none"
    if mode == "none":
        return np.full(4, np.nan)
    if mode == "+z":
        axis = np.array([0.0, 0.0, 1.0])
        return np.append(pose.rotate(axis) if pose is not None else axis, 0.0)
    # "origin": the scan frame's origin, t in the common frame
    return np.append(pose.translation if pose is not None else np.zeros(3), 1.0)


def _common_dtype(vertices: list[np.ndarray], moved: bool) -> np.dtype:
    """Vertex properties present in every scan, each with a type that holds all of them."""
    names = [n for n in vertices[0].dtype.names if all(n in v.dtype.names for v in vertices[1:])]
    dropped = sorted({n for v in vertices for n in v.dtype.names} - set(names))
    if dropped:
        logger.info("vertex properties not in every scan are not carried over: %s", ", ".join(dropped))
    fields = []
    for name in names:
        dt = np.result_type(*[v.dtype[name] for v in vertices])
        if moved and name in COORDINATE_PROPERTIES + NORMAL_PROPERTIES and dt.kind != "f":
            dt = np.dtype(np.float64)  # integer coordinates cannot hold transformed values
        fields.append((name, dt))
    return np.dtype(fields)


def read_scans(
    inputs: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    scanner: str = "auto",
) -> ScanSet:
    """Read a scan set and place every scan in the common frame.

    Parameters
    ----------
    inputs : path or sequence of paths
        PLY or LAS/LAZ point clouds (already in the common frame), Stanford ``.conf``
        files (each expands into the scans it lists, in its order, each moved by its
        pose ``P @ R + t``) and E57 files (each expands into its scans, each moved by
        its pose, see :mod:`hybrid_mesher.io.e57`). Inputs are taken in the order given.
    scanner : {"auto", "+z", "origin", "none"}
        Where each scan's scanner is (see :data:`SCANNER_MODES`); ``"auto"`` puts the
        scanners of ``.conf`` scans far out on their frame's ``+z`` axis (the Stanford
        convention), those of E57 scans at their frame's origin (where the E57 standard
        puts the scanner) and leaves those of plain point cloud files unknown.

    Returns
    -------
    ScanSet
        Rows with a non-finite coordinate are left out (and counted per scan).

    Raises
    ------
    InputError
        A file cannot be read (the message names it; for a scan listed in a ``.conf``
        file, also the ``.conf`` line), a ``.conf`` file is malformed, or no scan has a
        point.
    ConfigError
        ``scanner`` is not one of :data:`SCANNER_MODES`.
    """
    if scanner not in SCANNER_MODES:
        raise ConfigError(f"scanner must be one of {', '.join(SCANNER_MODES)}, got {scanner!r}")
    sources = _as_inputs(inputs)
    entries: list[tuple[str, ScanPose | None]] = []
    clouds = []
    e57_scans: set[int] = set()  # entries whose scanner is at their frame's origin (E57)
    for source in sources:
        if is_conf(source):
            entries.extend((pose.path, pose) for pose in read_conf(source))
            clouds.extend([None] * (len(entries) - len(clouds)))
        elif is_e57(source):
            for scan in read_e57(source):
                e57_scans.add(len(entries))
                entries.append((scan.label, scan.pose))
                clouds.append(scan.cloud)
        else:
            entries.append((source, None))
            clouds.append(None)

    for k, (path, pose) in enumerate(entries):
        if clouds[k] is not None:
            continue
        try:
            clouds[k] = read_input(path)
        except InputError as e:
            if pose is None:
                raise
            conf, line = pose.source.rsplit(":", 1)
            raise InputError(f"{conf}: line {line}: {e}") from None
    vertices = [c.vertex for c in clouds]
    dtype = _common_dtype(vertices, any(p is not None for _, p in entries))
    has_normals = all(n in dtype.names for n in NORMAL_PROPERTIES)

    parts, scans, start = [], [], 0
    for k, ((path, pose), cloud) in enumerate(zip(entries, clouds)):
        finite = np.isfinite(cloud.points).all(axis=1)
        dropped = int(len(finite) - np.count_nonzero(finite))
        if dropped:
            logger.warning("%s: %d points with non-finite coordinates are not meshed and not written", path, dropped)
        v = np.empty(int(np.count_nonzero(finite)), dtype=dtype)
        src = cloud.vertex[finite]
        for name in dtype.names:
            v[name] = src[name]
        if pose is not None:
            xyz = pose.to_common(cloud.points[finite])
            for k, name in enumerate(COORDINATE_PROPERTIES):
                v[name] = xyz[:, k]
            if has_normals:
                nrm = pose.rotate(cloud.normals[finite])
                for k, name in enumerate(NORMAL_PROPERTIES):
                    v[name] = nrm[:, k]
        parts.append(v)
        mode = "origin" if scanner == "auto" and k in e57_scans else scanner  # E57: the scanner is at t
        scans.append(Scan(path, start, start + len(v), pose, _scanner(mode, pose), dropped))
        start += len(v)
    del clouds
    vertex = np.concatenate(parts) if len(parts) > 1 else parts[0]
    if len(vertex) == 0:
        raise InputError(f"{sources[0]}: the scans have no usable points")
    # the coordinates meshed are exactly those written
    points = np.column_stack([vertex[n].astype(np.float64) for n in COORDINATE_PROPERTIES])
    normals = np.column_stack([vertex[n].astype(np.float64) for n in NORMAL_PROPERTIES]) if has_normals else None
    scan_index = np.repeat(np.arange(len(scans), dtype=np.int32), [len(s) for s in scans])
    logger.info("%d scans, %d points in the common frame", len(scans), len(points))
    return ScanSet(points, normals, vertex, scan_index, scans, sources)


# --------------------------------------------------------------------------- normals


def _scan_ranges(scan_index: np.ndarray, n_scans: int) -> list[np.ndarray]:
    """Rows of each scan (any row order)."""
    order = np.argsort(scan_index, kind="stable")
    bounds = np.searchsorted(scan_index[order], np.arange(n_scans + 1))
    return [order[bounds[i] : bounds[i + 1]] for i in range(n_scans)]


def _check_scan_arrays(points: np.ndarray, scan_index: np.ndarray, scanners: np.ndarray) -> tuple:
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
        Scanner of each scan (see :func:`facing`); every row must be known.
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
    p, idx, s = _check_scan_arrays(points, scan_index, scanners)
    out = np.zeros_like(p)
    for i, rows in enumerate(_scan_ranges(idx, len(s))):
        if len(rows) == 0:
            continue
        if not np.isfinite(s[i]).all():
            raise InputError(f"scan {i} has no known scanner to orient its normals towards")
        n = pca_normals(p[rows], k, workers=workers)
        flip = facing(p[rows], n, s[i]) < 0
        n[flip] = -n[flip]
        out[rows] = n
    return out


# --------------------------------------------------------------------------- one layer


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
    p, idx, s = _check_scan_arrays(points, scan_index, scanners)
    nrm = np.asarray(normals, dtype=np.float64)
    rows = _scan_ranges(idx, len(s))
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


# --------------------------------------------------------------------------- arrays in, arrays out


@dataclass
class ScanReconstructionStats:
    """What one :func:`reconstruct_scans` did.

    Attributes
    ----------
    scans, points : int
    normals_source : str
        ``"scanner"`` (per-scan PCA facing each scanner), ``"input"`` or ``"estimated"``
        (over the merged cloud).
    orientation : str
        Which way the normals face: ``"scanner"``, ``"viewpoint"``, ``"input"`` (as
        given), or the rule applied to normals estimated over the merged cloud (``"up"``
        or ``"outward"``, see :mod:`hybrid_mesher.normals`).
    points_one_layer : int
        Points kept by :func:`select_best_views` and meshed by ball pivoting.
    points_inserted : int
        Other points inserted into that mesh.
    not_inserted : dict of str to int
        Points left out, by reason (see :class:`~hybrid_mesher.insertion.InsertResult`).
    triangles : int
    normals_time_s, selection_time_s, reconstruct_time_s, insert_time_s : float
        Wall seconds per step.
    reconstruction : ReconstructionStats
        The ball pivoting and hole filling of the one-layer points.
    """

    scans: int = 0
    points: int = 0
    normals_source: str = ""
    orientation: str = ""
    points_one_layer: int = 0
    points_inserted: int = 0
    not_inserted: dict[str, int] = field(default_factory=dict)
    triangles: int = 0
    normals_time_s: float = 0.0
    selection_time_s: float = 0.0
    reconstruct_time_s: float = 0.0
    insert_time_s: float = 0.0
    reconstruction: ReconstructionStats = field(default_factory=ReconstructionStats)


@dataclass(frozen=True)
class ScanReconstruction:
    """Output of :func:`reconstruct_scans`.

    Attributes
    ----------
    faces : (m, 3) int32
        Triangles over all points, counter-clockwise seen from the normal side.
    normals : (n, 3) float64
        The unit normals used.
    stats : ScanReconstructionStats
    """

    faces: np.ndarray
    normals: np.ndarray
    stats: ScanReconstructionStats


def _scan_set_normals(
    points: np.ndarray,
    normals: np.ndarray | None,
    scan_index: np.ndarray,
    scanners: np.ndarray,
    settings: Settings,
) -> tuple[np.ndarray, str, str]:
    """Normals of a scan set, where they came from and which way they face (see
    :class:`ScanReconstructionStats`)."""
    if settings.normals == "input" and normals is None:
        raise InputError("--normals input was given but the scans have no normals (nx, ny, nz)")
    if normals is not None and settings.normals in ("auto", "input"):
        n = np.asarray(normals, dtype=np.float64)
        length = np.linalg.norm(n, axis=1)
        if (np.isfinite(length) & (length > 1e-12)).all():
            n = n / length[:, None]
            if settings.viewpoint is None:
                return n, "input", "input"
            return orient_normals_towards(points, n, np.asarray(settings.viewpoint, np.float64)), "input", "viewpoint"
        logger.warning("some input normals are zero or not finite; estimating all normals")
    k = settings.normal_neighbors
    if settings.viewpoint is not None:
        # an explicit viewpoint applies to every scan
        eye = np.append(np.asarray(settings.viewpoint, np.float64), 1.0)
        return scanner_normals(points, scan_index, np.tile(eye, (len(scanners), 1)), k), "estimated", "viewpoint"
    if len(scanners) and np.isfinite(scanners).all() and settings.orient == "auto":
        return scanner_normals(points, scan_index, scanners, k), "scanner", "scanner"
    # no scanners, or an explicit rule (--orient up or outward) overrides them
    estimated = estimate_oriented_normals(points, k, orient=settings.orient)
    return estimated.normals, "estimated", estimated.rule


def reconstruct_scans(
    points: np.ndarray,
    scan_index: np.ndarray,
    scanners: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    settings: Settings | None = None,
    progress: ProgressCallback | None = None,
) -> ScanReconstruction:
    """Mesh several overlapping scans as one surface through all their points.

    Normals: the given ones (unless ``settings.normals == "estimate"``); otherwise PCA per
    scan facing ``settings.viewpoint`` when given, else facing each scan's own scanner
    when all are known (:func:`scanner_normals`), else estimated over the merged cloud
    and oriented by propagation. Then :func:`select_best_views` keeps one layer,
    :func:`~hybrid_mesher.core.reconstruct` meshes it (ball pivoting and hole filling
    with ``settings``; the ball diameter defaults to twice that layer's spacing), and
    :func:`~hybrid_mesher.insertion.insert_points` adds the other points.

    With normals facing the scanners the rotated ball (``settings.rotate_ball``) is not
    used: it exists for unreliable normals, and on thin parts it pivots onto the far side
    and grows inside-out regions (10,236 faces of the bunny's one-layer mesh, against 16
    without it).

    Parameters
    ----------
    points : (n, 3) float64
        All points in the common frame, finite.
    scan_index : (n,) int
        Scan of each point.
    scanners : (k, 4) float64
        Scanner of each scan: ``(x, y, z, 1)`` position, ``(x, y, z, 0)`` direction, or NaN.
    normals : (n, 3) float64, optional
    settings : Settings, optional
    progress : callable(stage, done, total), optional

    Returns
    -------
    ScanReconstruction

    Raises
    ------
    InputError
        Bad arrays, too few usable points, or ``--normals input`` without normals.
    """
    settings = settings or Settings()
    p, idx, s = _check_scan_arrays(points, scan_index, scanners)
    stats = ScanReconstructionStats(scans=len(s), points=len(p))
    if len(p) < 3:
        raise InputError(f"too few usable points: {len(p)} (at least 3 are needed)")

    t0 = time.perf_counter()
    nrm, stats.normals_source, stats.orientation = _scan_set_normals(p, normals, idx, s, settings)
    stats.normals_time_s = time.perf_counter() - t0
    if progress:
        progress("normals", 1, 1)

    t0 = time.perf_counter()
    keep = select_best_views(p, nrm, idx, s)
    stats.selection_time_s = time.perf_counter() - t0
    stats.points_one_layer = int(keep.sum())
    if progress:
        progress("selection", 1, 1)

    t0 = time.perf_counter()
    kept = np.flatnonzero(keep)
    layer_settings = replace(
        settings,
        normals="auto",
        viewpoint=None,
        orient="auto",
        rotate_ball=settings.rotate_ball and stats.normals_source != "scanner",
    )
    layer = reconstruct(p[kept], nrm[kept], settings=layer_settings, progress=progress)
    stats.reconstruct_time_s = time.perf_counter() - t0
    stats.reconstruction = layer.stats
    faces = kept[np.asarray(layer.faces, dtype=np.int64)]

    t0 = time.perf_counter()
    rest = np.flatnonzero(~keep)
    spacings = [estimate_spacing(p[r]) for r in _scan_ranges(idx, len(s)) if _spaced(p[r])]
    if len(rest) and len(faces) and spacings:
        spacing = float(np.median(spacings))
        inserted = insert_points(p, nrm, faces, rest, max_distance=INSERT_DISTANCE * spacing)
        faces = inserted.faces
        counts = inserted.counts()
        stats.points_inserted = counts.pop("inserted")
        stats.not_inserted = {k: v for k, v in counts.items() if v}
    stats.insert_time_s = time.perf_counter() - t0
    if progress:
        progress("insert", 1, 1)
    stats.triangles = len(faces)
    logger.info(
        "%d triangles: %d one-layer points meshed, %d points inserted, %d left out",
        len(faces),
        stats.points_one_layer,
        stats.points_inserted,
        sum(stats.not_inserted.values()),
    )
    return ScanReconstruction(np.asarray(faces, dtype=np.int32), nrm, stats)


def _spaced(points: np.ndarray) -> bool:
    return len(points) >= 2 and np.ptp(points, axis=0).max() > 0


# --------------------------------------------------------------------------- file to file


@dataclass
class MeshScansStats(MeshFileStats):
    """What one :func:`mesh_scans` run did: :class:`~hybrid_mesher.files.MeshFileStats` plus the scans.

    ``input`` holds the inputs joined by spaces; ``points`` counts the rows of all
    scans, ``points_dropped`` those with a non-finite coordinate (the others are all
    written) and ``points_used`` those in at least one triangle.

    Attributes
    ----------
    inputs : list of str
        The inputs as given.
    scan_files : list of str
        Every scan read, in order.
    scans : int
    scan_reconstruction : dict
        The :class:`ScanReconstructionStats` as a dict.
    """

    inputs: list[str] = field(default_factory=list)
    scan_files: list[str] = field(default_factory=list)
    scans: int = 0
    scan_reconstruction: dict[str, Any] = field(default_factory=dict)


def _usable_scan_normals(scan_set: ScanSet, settings: Settings) -> np.ndarray | None:
    """The scans' normals to mesh with: ``None`` when some are zero or not finite (all
    are then estimated, with one warning naming the scans that hold them), as
    :func:`~hybrid_mesher.files.mesh_file` does for one file.

    Raises
    ------
    InputError
        ``--normals input`` and some normals unusable.
    """
    normals = scan_set.normals
    if normals is None or settings.normals == "estimate":
        return normals
    bad = unusable_normals(normals)
    if not bad.any():
        return normals
    counts = np.bincount(scan_set.scan_index[bad], minlength=len(scan_set.scans))
    held = [(scan_set.scans[i].path, int(counts[i])) for i in np.flatnonzero(counts)]
    names = held[0][0] if len(held) == 1 else ", ".join(f"{path} ({c})" for path, c in held[:3])
    if len(held) > 3:
        names += f" and {len(held) - 3} more scans"
    problem = f"{int(np.count_nonzero(bad))} input normals are zero or not finite"
    if settings.normals == "input":
        raise InputError(f"{names}: --normals input was given but {problem}")
    logger.warning("%s: %s; estimating all normals", names, problem)
    return None


def mesh_scans(
    input_paths: str | os.PathLike | Sequence[str | os.PathLike],
    output_path: str | os.PathLike,
    settings: Settings | None = None,
    *,
    ascii: bool = False,
    progress: ProgressCallback | None = None,
    scanner: str = "auto",
) -> MeshScansStats:
    """Mesh a scan set (several PLY files, or ``.conf`` alignment files) into one PLY mesh, in core.

    The scans are read and placed in the common frame by :func:`read_scans` and meshed
    together by :func:`reconstruct_scans`. The output follows
    :func:`~hybrid_mesher.files.mesh_file`: the vertex element holds every finite point,
    scan after scan in input order, with the vertex properties all scans share
    (coordinates and normals in the common frame), plus float32 ``nx, ny, nz`` when the
    scans had no normals; then the faces, counter-clockwise seen from the normal side.
    It is written through a temporary file and appears only when complete. The same
    inputs and options always give the same output bytes.

    Parameters
    ----------
    input_paths : path or sequence of paths
        PLY point clouds already in one frame, and/or Stanford ``.conf`` files.
    output_path : str or path-like
        PLY mesh to write; must not be one of the inputs or scans.
    settings : Settings, optional
        Reconstruction options; defaults to ``Settings()``.
    ascii : bool
        Write ASCII PLY instead of binary little-endian.
    progress : callable(stage, done, total), optional
        Called after each stage.
    scanner : {"auto", "+z", "origin", "none"}
        Where the scanners are (see :func:`read_scans`).

    Returns
    -------
    MeshScansStats

    Raises
    ------
    InputError
        An input cannot be read, or the scans have too few usable points.
    ReconstructionError
        Meshing failed on valid input.
    OutputError
        The output cannot be written, or is one of the inputs.
    ConfigError
        Contradictory settings, or an unknown ``scanner``.

    All messages are one line; input and reconstruction errors start with the file
    concerned, output errors with the output path.
    """
    settings = settings if settings is not None else Settings()
    sources = _as_inputs(input_paths)
    out_path = os.fspath(output_path)
    for source in sources:
        check_output_path(source, out_path)
        if is_conf(source) and os.path.isfile(source):
            for pose in read_conf(source, warn=False):  # (read_scans warns)
                check_output_path(pose.path, out_path)
    stats = MeshScansStats(input=" ".join(sources), output=out_path, inputs=sources)
    timer = RunTimer()
    with PeakMemoryMonitor() as monitor:
        with timer.phase("read"):
            scan_set = read_scans(sources, scanner=scanner)
        stats.scan_files = [s.path for s in scan_set.scans]
        stats.scans = len(scan_set.scans)
        stats.points_dropped = scan_set.points_dropped
        stats.points = len(scan_set) + stats.points_dropped
        stats.points_used = len(scan_set)

        normals = _usable_scan_normals(scan_set, settings)
        with timer.phase("reconstruct"):
            try:
                result = reconstruct_scans(
                    scan_set.points,
                    scan_set.scan_index,
                    scan_set.scanners,
                    normals,
                    settings=settings,
                    progress=progress,
                )
            except (InputError, ReconstructionError) as e:
                msg = str(e)
                name = sources[0]
                raise type(e)(msg if msg.startswith(f"{name}:") else f"{name}: {msg}") from None
        if len(result.faces) == 0:
            from .core import no_triangle_message

            passes = getattr(getattr(result, "stats", None), "passes", [])
            raise ReconstructionError(f"{sources[0]}: {no_triangle_message([float(p.diameter) for p in passes])}")

        with timer.phase("write"):
            out_vertex, stats.normals_added = _output_vertices(scan_set.vertex, result.normals)
            comments = [f"generated by hybrid_mesher {__version__}"]
            comments += [f"scan {os.path.basename(s.path)} {len(s)} points" for s in scan_set.scans]
            with PlyMeshWriter(out_path, out_vertex.dtype, len(out_vertex), ascii=ascii, comments=comments) as w:
                w.write_vertices(out_vertex)
                w.write_faces(result.faces)
    stats.record(timer, monitor)
    stats.reconstruct_time_s = timer.phases.get("reconstruct", 0.0)
    stats.vertices_written = len(out_vertex)
    stats.triangles = int(len(result.faces))
    stats.points_used = int(len(np.unique(result.faces))) if len(result.faces) else 0
    rstats = result.stats
    stats.scan_reconstruction = asdict(rstats)
    stats.reconstruction = asdict(rstats.reconstruction)
    stats.diameters = [float(p.diameter) for p in rstats.reconstruction.passes]
    stats.holes_filled = int(rstats.reconstruction.holes_filled)
    stats.normals_source, stats.orientation = rstats.normals_source, rstats.orientation
    logger.info(
        "%s: %d scans, %d vertices, %d triangles (read %.2f s, reconstruct %.2f s, write %.2f s)",
        out_path,
        stats.scans,
        stats.vertices_written,
        stats.triangles,
        stats.io_time_s["read"],
        stats.reconstruct_time_s,
        stats.io_time_s["write"],
    )
    return stats
