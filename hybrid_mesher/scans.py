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
:func:`~hybrid_mesher.files.mesh_file`. The reading is in :mod:`hybrid_mesher.io.scan_set`,
the scanner normals in :mod:`hybrid_mesher.normals_policy`, the view selection in
:mod:`hybrid_mesher.views`; their names are importable from here too.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import core
from .config import Settings
from .core import ReconstructionStats, estimate_spacing
from .errors import InputError
from .files import MeshFileStats, check_output_path, header_comments, measured_run, output_vertices, said_of
from .insertion import insert_points
from .io.conf import is_conf, read_conf
from .io.ply_writer import PlyMeshWriter
from .io.scan_set import SCANNER_MODES, Scan, ScanSet, as_inputs, read_scans
from .normals_policy import NormalsPolicy, resolve_scan_normals, scanner_normals, unusable_normals
from .stats import ProgressCallback, RunTimer
from .views import check_scan_arrays, facing, scan_rows, select_best_views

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

COVER_MIN_COS = 0.5
#: points farther than this many scan spacings from the one-layer surface are not inserted
#: (the bunny's registration error is 0.2 spacings at the median, 0.6 at the 90th percentile)
INSERT_DISTANCE = 1.0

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
    p, idx, s = check_scan_arrays(points, scan_index, scanners)
    stats = ScanReconstructionStats(scans=len(s), points=len(p))
    if len(p) < 3:
        raise InputError(f"too few usable points: {len(p)} (at least 3 are needed)")
    t0 = time.perf_counter()
    nrm, stats.normals_source, stats.orientation, _ = resolve_scan_normals(
        p, normals, idx, s, NormalsPolicy.from_settings(settings)
    )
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
    faces = _mesh_one_layer(p, nrm, np.flatnonzero(keep), settings, stats, progress)
    stats.reconstruct_time_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    faces = _insert_rest(p, nrm, idx, len(s), faces, np.flatnonzero(~keep), stats)
    stats.insert_time_s = time.perf_counter() - t0
    if progress:
        progress("insert", 1, 1)
    stats.triangles = len(faces)
    logger.info(
        "%d triangles: %d one-layer points meshed, %d points inserted, %d left out",
        len(faces), stats.points_one_layer, stats.points_inserted, sum(stats.not_inserted.values()),
    )
    return ScanReconstruction(np.asarray(faces, dtype=np.int32), nrm, stats)


def _mesh_one_layer(p: np.ndarray, nrm: np.ndarray, kept: np.ndarray, settings: Settings,
                    stats: ScanReconstructionStats, progress: ProgressCallback | None) -> np.ndarray:
    """The one layer through the in-core stages, with the normals resolved for the whole
    set; returns its faces (m, 3) int64 as rows of ``p``."""
    prepared = core.prepare_points(p[kept], nrm[kept])
    core.check_diameter(settings.diameter, prepared.diagonal)
    layer = core.mesh_points(prepared, settings, NormalsPolicy.as_given(settings), progress=progress,
                             rotate_ball=settings.rotate_ball and stats.normals_source != "scanner")
    stats.reconstruction = layer.stats
    return kept[np.asarray(layer.faces, dtype=np.int64)]


def _insert_rest(p: np.ndarray, nrm: np.ndarray, idx: np.ndarray, n_scans: int, faces: np.ndarray,
                 rest: np.ndarray, stats: ScanReconstructionStats) -> np.ndarray:
    """The insertion stage of a scan set: the points the one layer left out go into the
    surface within :data:`INSERT_DISTANCE` scan spacings; fills ``stats``."""
    spacings = [estimate_spacing(p[r]) for r in scan_rows(idx, n_scans) if _spaced(p[r])]
    if not (len(rest) and len(faces) and spacings):
        return faces
    spacing = float(np.median(spacings))
    inserted = insert_points(p, nrm, faces, rest, max_distance=INSERT_DISTANCE * spacing)
    counts = inserted.counts()
    stats.points_inserted = counts.pop("inserted")
    stats.not_inserted = {k: v for k, v in counts.items() if v}
    return inserted.faces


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
    NormalsPolicy.from_settings(settings).input_usable(int(np.count_nonzero(bad)), names)
    return None


def _check_output(sources: list[str], out_path: str) -> None:
    """The output must be writable and none of the inputs or the scans they list."""
    for source in sources:
        check_output_path(source, out_path)
        if is_conf(source) and os.path.isfile(source):
            for pose in read_conf(source, warn=False):  # (read_scans warns)
                check_output_path(pose.path, out_path)


def _reconstruct_set(scan_set: ScanSet, normals: np.ndarray | None, name: str, settings: Settings,
                     progress: ProgressCallback | None) -> ScanReconstruction:
    """:func:`reconstruct_scans` of the set, its errors said of ``name``; a run that made
    no triangle fails."""
    with said_of(name):
        result = reconstruct_scans(scan_set.points, scan_set.scan_index, scan_set.scanners, normals,
                                   settings=settings, progress=progress)
    if len(result.faces) == 0:
        passes = result.stats.reconstruction.passes
        raise core.no_triangle_error(name, [float(p.diameter) for p in passes])
    return result


def _write_scan_mesh(scan_set: ScanSet, result: ScanReconstruction, out_path: str, ascii: bool,
                     stats: MeshScansStats) -> None:
    """Every finite point, scan after scan, then the faces; a comment line per scan."""
    out_vertex, stats.normals_added = output_vertices(scan_set.vertex, result.normals)
    comments = header_comments(*(f"scan {os.path.basename(s.path)} {len(s)} points" for s in scan_set.scans))
    with PlyMeshWriter(out_path, out_vertex.dtype, len(out_vertex), ascii=ascii, comments=comments) as w:
        w.write_vertices(out_vertex)
        w.write_faces(result.faces)
    stats.vertices_written = len(out_vertex)


def _record_scans(stats: MeshScansStats, timer: RunTimer, result: ScanReconstruction) -> None:
    """The reconstruction's time and the scan set's statistics, in ``stats``."""
    stats.reconstruct_time_s = timer.phases.get("reconstruct", 0.0)
    stats.triangles = int(len(result.faces))
    stats.points_used = int(len(np.unique(result.faces))) if len(result.faces) else 0
    rstats = result.stats
    stats.scan_reconstruction = asdict(rstats)
    stats.reconstruction = asdict(rstats.reconstruction)
    stats.diameters = [float(p.diameter) for p in rstats.reconstruction.passes]
    stats.holes_filled = int(rstats.reconstruction.holes_filled)
    stats.normals_source, stats.orientation = rstats.normals_source, rstats.orientation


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
    sources = as_inputs(input_paths)
    out_path = os.fspath(output_path)
    _check_output(sources, out_path)
    stats = MeshScansStats(input=" ".join(sources), output=out_path, inputs=sources)
    with measured_run(stats) as timer:
        with timer.phase("read"):
            scan_set = read_scans(sources, scanner=scanner)
        stats.scan_files = [s.path for s in scan_set.scans]
        stats.scans = len(scan_set.scans)
        stats.points_dropped = scan_set.points_dropped
        stats.points = len(scan_set) + stats.points_dropped
        stats.points_used = len(scan_set)
        normals = _usable_scan_normals(scan_set, settings)
        with timer.phase("reconstruct"):
            result = _reconstruct_set(scan_set, normals, sources[0], settings, progress)
        with timer.phase("write"):
            _write_scan_mesh(scan_set, result, out_path, ascii, stats)
    _record_scans(stats, timer, result)
    logger.info(
        "%s: %d scans, %d vertices, %d triangles (read %.2f s, reconstruct %.2f s, write %.2f s)", out_path,
        stats.scans, stats.vertices_written, stats.triangles, stats.io_time_s["read"], stats.reconstruct_time_s,
        stats.io_time_s["write"],
    )
    return stats
