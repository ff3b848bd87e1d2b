"""Read the scans of an E57 file (pye57) with their poses, for meshing as a scan set.

pye57 is an optional extra (``pip install 'hybrid-mesher[e57]'``); without it an E57
input fails with one line saying what to install.

An E57 file holds one or more scans (``data3D``), each in its own frame with a pose
(rotation quaternion ``w, x, y, z`` and translation ``t``) that places it in the file's
common frame: ``p_common = R p + t``. The scanner sits at the origin of its scan's
frame, so its position in the common frame is ``t``: every scan of the file becomes a
scan of a :class:`~hybrid_mesher.scans.ScanSet`, as the scans of a ``.conf`` file do,
with its scanner there for normal orientation.

Each scan's points become vertex rows ``x, y, z`` (float64, in the scan's frame; the
pose is applied by :func:`~hybrid_mesher.scans.read_scans`), plus ``intensity`` (float)
and ``red``, ``green``, ``blue`` (uchar) when the scan has them. Points the file marks
invalid (``cartesianInvalidState`` / ``sphericalInvalidState`` not 0) are left out;
spherical coordinates (range, azimuth, elevation) are converted to Cartesian ones.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError, read_error
from .conf import ScanPose
from .ply_reader import PointCloud, point_arrays, sanitize_vertex

__all__ = ["E57_SUFFIXES", "E57Scan", "is_e57", "read_e57"]

logger = logging.getLogger(__name__)

E57_SUFFIXES = (".e57",)
INSTALL_HINT = "pip install 'hybrid-mesher[e57]'"

#: pye57 point fields kept besides the coordinates: PLY name and type
_ATTRIBUTES = {"intensity": ("intensity", "f4"), "colorRed": ("red", "u1"), "colorGreen": ("green", "u1"),
               "colorBlue": ("blue", "u1")}


def is_e57(path: str | os.PathLike) -> bool:
    """True when ``path`` names an E57 file (by its suffix)."""
    return os.fspath(path).lower().endswith(E57_SUFFIXES)


@dataclass
class E57Scan:
    """One scan of an E57 file.

    Attributes
    ----------
    label : str
        ``FILE#INDEX``, naming the scan in messages and in the output's comments.
    name : str
        The scan's own name in the file (may be empty).
    pose : ScanPose
        Its pose, with ``path`` = ``label``: ``pose.to_common(points)`` is ``R p + t``.
    cloud : PointCloud
        Its points in the scan's own frame (``format`` ``"e57"``).
    """

    label: str
    name: str
    pose: ScanPose
    cloud: PointCloud


def _pye57(name: str) -> Any:
    try:
        import pye57
    except ImportError:
        raise InputError(f"{name}: reading E57 needs pye57: {INSTALL_HINT}") from None
    return pye57


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _pose(header: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(w, x, y, z)`` and ``t`` of a scan, read by name (identity when the scan has no pose)."""
    node = header.node
    if not node.isDefined("pose"):
        return np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    pose = node["pose"]
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t = np.zeros(3)
    if pose.isDefined("rotation"):
        r = pose["rotation"]
        q = np.array([float(r[k].value()) for k in ("w", "x", "y", "z")])
    if pose.isDefined("translation"):
        tr = pose["translation"]
        t = np.array([float(tr[k].value()) for k in ("x", "y", "z")])
    return q, t


def _scan_vertex(data: dict[str, np.ndarray]) -> np.ndarray:
    if "cartesianX" in data:
        xyz = [np.asarray(data[k], np.float64) for k in ("cartesianX", "cartesianY", "cartesianZ")]
    else:
        r, az, el = (np.asarray(data[k], np.float64) for k in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"))
        xyz = [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    fields += [_ATTRIBUTES[k] for k in _ATTRIBUTES if k in data]
    vertex = np.empty(len(xyz[0]), dtype=fields)
    for name, column in zip("xyz", xyz):
        vertex[name] = column
    for key, (name, _) in _ATTRIBUTES.items():
        if key in data:
            vertex[name] = data[key]
    return vertex


def read_e57(path: str | os.PathLike) -> list[E57Scan]:
    """Read every scan of an E57 file, with its pose.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    list of E57Scan
        In file order.

    Raises
    ------
    InputError
        One line naming the file: pye57 missing, file missing or empty, not a readable
        E57 file, no scan, a scan with neither Cartesian nor spherical coordinates, or a
        zero rotation quaternion.
    """
    name = os.fspath(path)
    pye57 = _pye57(name)
    try:
        if os.path.isdir(name):
            raise InputError(f"{name}: is a directory")
        if os.path.getsize(name) == 0:
            raise InputError(f"{name}: file is empty")
    except OSError as e:
        raise read_error(name, e) from None
    scans: list[E57Scan] = []
    try:
        e57 = pye57.E57(name)
    except Exception as e:  # libe57 reports every problem as its own exception type
        raise InputError(f"{name}: not a readable E57 file: {_one_line(e)}") from None
    try:
        count = int(e57.scan_count)
        if count == 0:
            raise InputError(f"{name}: the E57 file holds no scan")
        for index in range(count):
            label = f"{name}#{index}"
            try:
                header = e57.get_header(index)
                fields = set(header.point_fields)
                if not ({"cartesianX", "cartesianY", "cartesianZ"} <= fields
                        or {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= fields):
                    raise InputError(f"{label}: the scan has neither Cartesian nor spherical coordinates")
                data = e57.read_scan(index, intensity=True, colors=True, transform=False, ignore_missing_fields=True)
                q, t = _pose(header)
                scan_name = str(header["name"].value()) if header.node.isDefined("name") else ""
            except InputError:
                raise
            except Exception as e:  # as above
                raise InputError(f"{label}: malformed E57 scan: {_one_line(e)}") from None
            norm = float(np.linalg.norm(q))
            if not np.isfinite(norm) or norm == 0.0 or not np.isfinite(t).all():
                raise InputError(f"{label}: the scan's pose is not a finite rotation and translation")
            vertex = _scan_vertex(data)
            sanitize_vertex(vertex)
            points, _ = point_arrays(vertex)
            # E57 rotates column vectors (R p + t); ScanPose rotates rows (P @ R + t): the
            # conjugate quaternion, scalar last, gives the transposed matrix
            pose = ScanPose(label, t, np.array([-q[1], -q[2], -q[3], q[0]]) / norm, label)
            cloud = PointCloud(points=points, normals=None, vertex=vertex, path=label, format="e57")
            scans.append(E57Scan(label, scan_name, pose, cloud))
            logger.info("%s: scan %r, %d points, scanner at %s", label, scan_name, len(vertex), np.round(t, 4).tolist())
    finally:
        e57.close()
    return scans
