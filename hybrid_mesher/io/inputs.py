"""Input formats by file suffix: PLY, LAS/LAZ and E57, read whole or chunk by chunk.

``.las`` and ``.laz`` go to :mod:`hybrid_mesher.io.las`, ``.e57`` is a scan set (see
:mod:`hybrid_mesher.io.e57` and :func:`hybrid_mesher.scans.read_scans`), every other
name to the PLY readers. All readers return the same thing: vertex rows in a
structured array with ``x``, ``y``, ``z`` and the other properties to carry over.
"""

from __future__ import annotations

import os
from typing import Any

from ..errors import InputError
from .e57 import is_e57
from .filters import FilteredSource, PointFilter
from .las import is_las
from .ply_reader import PointCloud, read_cloud

__all__ = ["read_input", "open_source", "is_las", "is_e57", "is_scan_set_file"]


def is_scan_set_file(path: str | os.PathLike) -> bool:
    """True when one file holds a whole scan set (``.conf`` alignment, E57)."""
    from .conf import is_conf

    return is_conf(path) or is_e57(path)


def read_input(path: str | os.PathLike) -> PointCloud:
    """Read a point cloud file whole: PLY (:func:`~hybrid_mesher.io.ply_reader.read_cloud`)
    or LAS/LAZ (:func:`~hybrid_mesher.io.las.read_las`).

    Raises
    ------
    InputError
        As the reader for the format; for an E57 file, that it is a scan set.
    """
    if is_las(path):
        from .las import read_las

        return read_las(path)
    if is_e57(path):
        raise InputError(f"{os.fspath(path)}: an E57 file is meshed as a scan set (hybrid_mesher.scans.mesh_scans)")
    return read_cloud(path)


def open_source(path: str | os.PathLike, point_filter: PointFilter | None = None) -> Any:
    """A chunked vertex source for the file: ``PlyVertexSource`` or ``LasVertexSource``,
    wrapped in a :class:`~hybrid_mesher.io.filters.FilteredSource` when ``point_filter``
    leaves points out.

    Raises
    ------
    InputError
        The header cannot be read, or the filter needs properties the file does not have.
    """
    if is_las(path):
        from .las import LasVertexSource

        source: Any = LasVertexSource(path)
    elif is_e57(path):
        raise InputError(f"{os.fspath(path)}: an E57 file is a scan set, meshed in core (no streaming)")
    else:
        from .chunked import PlyVertexSource

        source = PlyVertexSource(path)
    if point_filter is not None and point_filter.active:
        source = FilteredSource(source, point_filter)
    return source
