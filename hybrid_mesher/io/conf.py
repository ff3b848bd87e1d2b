"""Read Stanford ``.conf`` alignment files: one rigid pose per range scan.

A ``.conf`` file (the format of Stanford's scanalyze, used by the Stanford 3D Scanning
Repository) lists the scans of one object and where each one sits in the common frame::

    camera tx ty tz qx qy qz qw
    bmesh bun000.ply 0 0 0 0 0 0 1
    bmesh bun045.ply -0.0520211 -0.000383981 -0.0109223 0.00548449 -0.294635 -0.0038555 0.955586

``bmesh FILE tx ty tz qx qy qz qw`` names a scan (relative paths are resolved against the
folder of the ``.conf`` file) and its pose: a translation ``t`` and a rotation quaternion
``(x, y, z, w)``. With ``R`` the rotation matrix of the quaternion, a point ``p`` of the scan
is at ``R^T p + t`` in the common frame; with points as rows, ``P @ R + t``. (The other
reading, ``R p + t``, leaves the bunny scans 16-130 mm apart instead of within their
0.5 mm sample spacing.) The ``camera`` line (the viewer's pose), blank lines and lines
starting with ``#`` are ignored.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, check_regular_input, read_error
from .ply_reader import COORDINATE_LIMIT

__all__ = ["ScanPose", "is_conf", "read_conf", "quaternion_matrix"]

logger = logging.getLogger(__name__)

_BMESH_FIELDS = 9  # bmesh FILE tx ty tz qx qy qz qw


def is_conf(path: str | os.PathLike) -> bool:
    """True when ``path`` names a Stanford alignment file (``.conf`` extension)."""
    return os.fspath(path).lower().endswith(".conf")


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion given as ``(x, y, z, w)``.

    Parameters
    ----------
    q : (4,) float
        Quaternion, scalar last; normalised here.

    Returns
    -------
    (3, 3) float64
        ``R`` such that ``R @ v`` rotates the column vector ``v`` (the matrix of
        ``scipy.spatial.transform.Rotation.from_quat(q).as_matrix()``).

    Raises
    ------
    ValueError
        ``q`` is zero or not finite.
    """
    x, y, z, w = (float(c) for c in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"quaternion {tuple(q)} has no direction")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class ScanPose:
    """One ``bmesh`` line: a scan file and its rigid pose in the common frame.

    Attributes
    ----------
    path : str
        The scan file, resolved against the ``.conf`` file's folder.
    translation : (3,) float64
        ``t``: where the origin of the scan's frame lies in the common frame.
    quaternion : (4,) float64
        Rotation as ``(x, y, z, w)``, unit length.
    source : str
        Where the pose was read, ``"bun.conf:3"``; empty for poses made in code.
    """

    path: str
    translation: np.ndarray
    quaternion: np.ndarray
    source: str = field(default="", compare=False)

    @property
    def rotation(self) -> np.ndarray:
        """``R`` (3, 3): common-frame points are ``P @ R + t`` for scan points ``P`` as rows."""
        return quaternion_matrix(self.quaternion)

    def to_common(self, points: np.ndarray) -> np.ndarray:
        """Scan-frame points (n, 3) in the common frame: ``points @ R + t``."""
        return np.asarray(points, dtype=np.float64) @ self.rotation + self.translation

    def rotate(self, vectors: np.ndarray) -> np.ndarray:
        """Scan-frame directions (n, 3) (normals, view axes) in the common frame: ``vectors @ R``."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation


def _number(conf: str, line_no: int, token: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise InputError(f"{conf}: line {line_no}: '{token}' is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"{conf}: line {line_no}: '{token}' is not a finite number")
    return value


def read_conf(path: str | os.PathLike, warn: bool = True) -> list[ScanPose]:
    """Read the scans and poses of a Stanford ``.conf`` alignment file.

    Parameters
    ----------
    path : str or path-like
        The ``.conf`` file.
    warn : bool
        Log the warnings about the file (False for a second reading of it).

    Returns
    -------
    list of ScanPose
        One per ``bmesh`` line, in file order. The scan files are not opened here.

    Raises
    ------
    InputError
        One line naming the file (and the line number for a bad line): missing or
        unreadable file, a ``bmesh`` line without exactly a file name and seven
        numbers, a non-numeric or non-finite value, a zero quaternion, an unknown
        keyword, or no ``bmesh`` line at all.
    """
    conf = os.fspath(path)
    check_regular_input(conf)
    try:
        with open(conf, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{conf}: not a text file") from None
    except OSError as e:
        raise read_error(conf, e) from None

    folder = os.path.dirname(conf)
    poses: list[ScanPose] = []
    for line_no, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        keyword = tokens[0]
        if keyword == "camera":
            continue  # the viewer's pose, not a scan's
        if keyword != "bmesh":
            raise InputError(f"{conf}: line {line_no}: unknown keyword '{keyword}' (expected bmesh or camera)")
        if len(tokens) != _BMESH_FIELDS:
            raise InputError(
                f"{conf}: line {line_no}: expected 'bmesh FILE tx ty tz qx qy qz qw', got {len(tokens)} fields"
            )
        values = np.array([_number(conf, line_no, t) for t in tokens[2:]])
        if np.abs(values[:3]).max() > COORDINATE_LIMIT:
            raise InputError(
                f"{conf}: line {line_no}: translation beyond +-{COORDINATE_LIMIT:.0e} (no scan is that far away)"
            )
        quaternion = values[3:]
        # scaled to its largest component first: the squares of huge components overflow
        scale = float(np.abs(quaternion).max())
        if scale == 0.0:
            raise InputError(f"{conf}: line {line_no}: the rotation quaternion is zero")
        quaternion = quaternion / scale
        norm = float(np.linalg.norm(quaternion))
        if warn and abs(norm * scale - 1.0) > 1e-3:
            logger.warning("%s: line %d: quaternion of length %.6g normalised", conf, line_no, norm * scale)
        scan_path = tokens[1] if os.path.isabs(tokens[1]) else os.path.join(folder, tokens[1])
        poses.append(ScanPose(scan_path, values[:3].copy(), quaternion / norm, f"{conf}:{line_no}"))
    if not poses:
        raise InputError(f"{conf}: no 'bmesh' line: the file lists no scans")
    logger.info("%s: %d scans", conf, len(poses))
    return poses
