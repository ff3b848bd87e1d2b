"""Reading a scan set: several range scans of one object, each placed in the common frame.

The scans come as point cloud files already in one frame, Stanford ``.conf`` alignment
files (:mod:`hybrid_mesher.io.conf`) or E57 files (:mod:`hybrid_mesher.io.e57`).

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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, InputError
from .conf import ScanPose, is_conf, read_conf
from .e57 import is_e57, read_e57
from .inputs import read_input
from .ply_reader import COORDINATE_PROPERTIES, NORMAL_PROPERTIES

__all__ = ["SCANNER_MODES", "Scan", "ScanSet", "as_inputs", "read_scans"]

logger = logging.getLogger(__name__)

#: where each scan's scanner is: ``"auto"`` (``"+z"`` for scans from a ``.conf`` file,
#: unknown for plain PLY files), ``"+z"`` (far out on the scan frame's +z axis),
#: ``"origin"`` (at the scan frame's origin) or ``"none"`` (unknown)
SCANNER_MODES = ("auto", "+z", "origin", "none")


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


def as_inputs(inputs: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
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


def _entries(sources: list[str]) -> tuple[list[tuple[str, ScanPose | None]], list, set[int]]:
    """Every scan of the inputs, read: (path or label, pose) pairs, their clouds, and the
    entries whose scanner is at their frame's origin (E57)."""
    entries: list[tuple[str, ScanPose | None]] = []
    clouds: list = []
    e57_scans: set[int] = set()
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
    return entries, clouds, e57_scans


def _placed_vertices(path: str, pose: ScanPose | None, cloud, dtype: np.dtype, has_normals: bool) -> tuple[np.ndarray, int]:
    """A scan's finite vertex rows in ``dtype``, moved into the common frame by ``pose``,
    and how many rows were left out."""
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
        for j, name in enumerate(COORDINATE_PROPERTIES):
            v[name] = xyz[:, j]
        if has_normals:
            nrm = pose.rotate(cloud.normals[finite])
            for j, name in enumerate(NORMAL_PROPERTIES):
                v[name] = nrm[:, j]
    return v, dropped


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
    sources = as_inputs(inputs)
    entries, clouds, e57_scans = _entries(sources)
    dtype = _common_dtype([c.vertex for c in clouds], any(p is not None for _, p in entries))
    has_normals = all(n in dtype.names for n in NORMAL_PROPERTIES)
    parts, scans, start = [], [], 0
    for k, ((path, pose), cloud) in enumerate(zip(entries, clouds)):
        v, dropped = _placed_vertices(path, pose, cloud, dtype, has_normals)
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

