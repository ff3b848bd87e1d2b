"""Point filters by ASPRS class and return number (``--classes``, ``--returns``).

The filters read the vertex properties ``classification``, ``return_number`` and
``number_of_returns``, which LAS/LAZ inputs always have (see :mod:`hybrid_mesher.io.las`)
and a PLY file converted from one carries under the same names. They are applied to
the vertex rows in one place, :meth:`PointFilter.mask`, whether the rows are read whole
(:meth:`PointFilter.apply`) or chunk by chunk (:class:`FilteredSource`), so the in-core
and the streamed run keep the same points in the same order.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError, literal

__all__ = ["ASPRS_CLASSES", "CLASS_GROUPS", "RETURN_MODES", "PointFilter", "FilteredSource", "parse_classes"]

logger = logging.getLogger(__name__)

#: ASPRS standard point classes (LAS 1.4 R15, table 17) by number, as accepted by ``--classes``
ASPRS_CLASSES: dict[int, str] = {
    0: "never_classified",
    1: "unclassified",
    2: "ground",
    3: "low_vegetation",
    4: "medium_vegetation",
    5: "high_vegetation",
    6: "building",
    7: "low_point",
    8: "model_key_point",
    9: "water",
    10: "rail",
    11: "road_surface",
    12: "overlap",
    13: "wire_guard",
    14: "wire_conductor",
    15: "transmission_tower",
    16: "wire_connector",
    17: "bridge_deck",
    18: "high_noise",
}

#: names that stand for several classes
CLASS_GROUPS: dict[str, tuple[int, ...]] = {
    "vegetation": (3, 4, 5),
    "noise": (7, 18),
}

#: ``--returns``: every point, first returns only, last returns only
RETURN_MODES = ("all", "first", "last")

_BY_NAME = {name: (number,) for number, name in ASPRS_CLASSES.items()} | CLASS_GROUPS


def parse_classes(text: str) -> tuple[int, ...]:
    """The classes of a ``--classes`` value: numbers 0-255 and/or ASPRS names, comma-separated.

    Names are those of :data:`ASPRS_CLASSES` and :data:`CLASS_GROUPS`, in any case, with
    ``-`` or ``_`` or a space between words (``ground``, ``Low-Vegetation``).

    Returns
    -------
    tuple of int
        Sorted, without repeats.

    Raises
    ------
    ConfigError
        An empty list, a number outside 0-255, or an unknown name.
    """
    out: set[int] = set()
    for token in str(text).split(","):
        token = token.strip()
        if not token:
            continue
        if re.fullmatch(r"\d+", token):
            number = int(token)
            if number > 255:
                raise ConfigError.naming(f"$classes: class {token} is out of range (0-255)")
            out.add(number)
            continue
        key = re.sub(r"[\s\-]+", "_", token.lower())
        if key not in _BY_NAME:
            raise ConfigError.naming(
                f"$classes: unknown class {literal(repr(token))} (use numbers 0-255 or ASPRS names such as ground, "
                "building, water, vegetation, noise)"
            )
        out.update(_BY_NAME[key])
    if not out:
        raise ConfigError.naming(f"$classes: no class given in {literal(repr(text))}")
    return tuple(sorted(out))


@dataclass(frozen=True)
class PointFilter:
    """Which points of an input to keep.

    Parameters
    ----------
    classes : tuple of int or None
        Keep only points whose ``classification`` is one of these; ``None`` keeps every class.
    returns : {"all", "first", "last"}
        ``first`` keeps points with ``return_number <= 1``, ``last`` those with
        ``return_number >= number_of_returns`` (a single return is both; so is a point
        whose file records 0 for both, as terrestrial scans often do).
    """

    classes: tuple[int, ...] | None = None
    returns: str = "all"

    def __post_init__(self) -> None:
        if self.returns not in RETURN_MODES:
            raise ConfigError.naming(f"$returns must be one of {', '.join(RETURN_MODES)}, got {literal(repr(self.returns))}")
        if self.classes is not None:
            if not self.classes or any(not 0 <= int(c) <= 255 for c in self.classes):
                raise ConfigError.naming(f"$classes must be classes 0-255, got {literal(repr(self.classes))}")

    @classmethod
    def from_options(cls, classes: str | None, returns: str | None) -> PointFilter | None:
        """The filter of the ``--classes`` and ``--returns`` values, or ``None`` when it keeps every point."""
        f = cls(parse_classes(classes) if classes is not None else None, returns or "all")
        return f if f.active else None

    @property
    def active(self) -> bool:
        """False when the filter keeps every point."""
        return self.classes is not None or self.returns != "all"

    def _options(self) -> str:
        """The filter's options, as a :meth:`~hybrid_mesher.errors.HybridMesherError.naming`
        template: ``$classes 2,9 $returns last``."""
        parts = []
        if self.classes is not None:
            parts.append("$classes " + ",".join(str(c) for c in self.classes))
        if self.returns != "all":
            parts.append(f"$returns {self.returns}")
        return " ".join(parts) or "no filter"

    def describe(self) -> str:
        """The options in the library's words, e.g. ``classes 2,9 returns last``."""
        return ConfigError.naming(self._options()).problem

    def needed_properties(self) -> tuple[str, ...]:
        """Vertex properties the filter reads."""
        need = ("classification",) if self.classes is not None else ()
        if self.returns == "first":
            need += ("return_number",)
        elif self.returns == "last":
            need += ("return_number", "number_of_returns")
        return need

    def check(self, name: str, dtype: np.dtype) -> None:
        """Raise :class:`InputError` (naming the file ``name``) unless ``dtype`` has what the filter reads."""
        names = dtype.names or ()
        missing = [p for p in self.needed_properties() if p not in names]
        if missing:
            raise InputError.naming(
                f"{self._options()} needs the vertex propert{'ies' if len(missing) > 1 else 'y'} "
                f"{', '.join(missing)}, which the input does not have", name,
            )

    def mask(self, vertex: np.ndarray) -> np.ndarray:
        """(n,) bool: the rows of ``vertex`` the filter keeps."""
        keep = np.ones(len(vertex), dtype=bool)
        if self.classes is not None:
            keep &= np.isin(vertex["classification"], np.asarray(self.classes))
        if self.returns == "first":
            keep &= vertex["return_number"] <= 1
        elif self.returns == "last":
            keep &= vertex["return_number"] >= vertex["number_of_returns"]
        return keep

    def apply(self, vertex: np.ndarray, name: str) -> np.ndarray:
        """The rows of ``vertex`` the filter keeps, in order.

        Raises
        ------
        InputError
            ``vertex`` lacks a property the filter reads, or no row is kept.
        """
        self.check(name, vertex.dtype)
        keep = self.mask(vertex)
        kept = int(np.count_nonzero(keep))
        if kept == 0:
            raise self.nothing_left(name, len(vertex))
        logger.info("%s: %s keeps %d of %d points", name, self.describe(), kept, len(vertex))
        return vertex if kept == len(vertex) else vertex[keep]

    def nothing_left(self, name: str, n: int) -> InputError:
        """The error of a filter that kept none of the ``n`` points of ``name``."""
        return InputError.naming(f"no point is left after {self._options()} ({n:,} points read)", name)


class FilteredSource:
    """A chunked vertex source (:class:`~hybrid_mesher.io.chunked.PlyVertexSource`,
    :class:`~hybrid_mesher.io.las.LasVertexSource`) that yields only the rows a
    :class:`PointFilter` keeps.

    Rows are numbered after filtering: the ``start`` of each chunk counts the kept rows
    before it, as if the file held only those. ``n_vertices`` (kept rows) and
    ``n_filtered`` (rows left out) are known after the first complete pass; asking for
    them before makes a counting pass.
    """

    def __init__(self, source: Any, point_filter: PointFilter) -> None:
        point_filter.check(source.name, source.vertex_dtype)
        self.source = source
        self.filter = point_filter
        self._kept: int | None = None

    def __getattr__(self, attr: str) -> Any:
        # name, path, format, vertex_dtype, has_normals, property_names, comments, ...
        return getattr(self.source, attr)

    def __repr__(self) -> str:
        return f"FilteredSource({self.source!r}, {self.filter.describe()!r})"

    @property
    def n_vertices(self) -> int:
        """Rows the filter keeps."""
        if self._kept is None:
            for _ in self.iter_chunks(warn=False):
                pass
        assert self._kept is not None
        return self._kept

    @property
    def n_filtered(self) -> int:
        """Rows the filter leaves out."""
        return self.source.n_vertices - self.n_vertices

    def iter_chunks(self, chunk_points: int | None = None, *, warn: bool = True) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, chunk)`` of the kept rows, as the wrapped source does (no empty chunk).

        Raises
        ------
        InputError
            What the wrapped source raises, or no row is kept.
        """
        kw: dict[str, Any] = {"warn": warn}
        if chunk_points is not None:
            kw["chunk_points"] = chunk_points
        kept = 0
        for _, chunk in self.source.iter_chunks(**kw):
            keep = self.filter.mask(chunk)
            k = int(np.count_nonzero(keep))
            if k == 0:
                continue
            if k < len(chunk):
                chunk = chunk[keep]
            yield kept, chunk
            kept += k
        if kept == 0:
            raise self.filter.nothing_left(self.source.name, self.source.n_vertices)
        self._kept = kept
