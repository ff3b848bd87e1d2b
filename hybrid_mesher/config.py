"""Reconstruction settings: one frozen dataclass that validates itself, and the numeric tolerances."""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass, replace

from .errors import ConfigError, literal

__all__ = ["Settings", "Tolerances", "TOLERANCES", "NORMAL_MODES", "ORIENT_MODES", "parse_size"]

NORMAL_MODES = ("auto", "input", "estimate")
#: orientation rules of estimated normals (see :mod:`hybrid_mesher.normals`)
ORIENT_MODES = ("auto", "up", "outward", "viewpoint")


@dataclass(frozen=True)
class Tolerances:
    """Numeric tolerances used by the geometric kernels, gathered in one place."""

    #: rotation angles below this (radians) count as "the ball did not move" (co-circular points)
    angle_epsilon: float = 1e-9
    #: a seed ball must leave points out by this fraction of its radius to count as empty
    empty_ball_margin: float = 1e-7
    #: triangles whose squared sine of smallest angle is below this are rejected as degenerate
    min_triangle_quality: float = 1e-10


TOLERANCES = Tolerances()


@dataclass(frozen=True)
class Settings:
    """Options of one reconstruction.

    Parameters
    ----------
    diameter : float or None
        Initial ball diameter in input units; ``None`` chooses one from the point spacing.
    max_diameter : float or None
        Largest ball diameter tried by the growing passes; ``None`` means
        ``DEFAULT_MAX_DIAMETER_FACTOR * diameter``.
    growth : float
        Factor by which the diameter grows from one pass to the next (> 1).
    normals : {"auto", "input", "estimate"}
        ``auto`` uses the input's normals when present and estimates them otherwise;
        ``input`` requires them; ``estimate`` ignores them.
    viewpoint : (3,) tuple of float or None
        Orient estimated normals towards this scanner position instead of propagating
        one orientation over the neighbour graph (given normals too).
    orient : {"auto", "up", "outward", "viewpoint"}
        Which way estimated normals face: ``up`` (the sensor side of a surface scanned
        from above: terrain, open scenes), ``outward`` (closed objects), ``viewpoint``
        (towards ``viewpoint``, which it needs and which implies it), ``auto`` (up for an
        open surface, outward for a closed one).
    height_field : bool or None
        Mesh the cloud as a height field seen from above (every face facing up): True
        always, False never, ``None`` under the ``up`` rule when the cloud's shape says
        so (much wider than high, few steep normals: see
        :func:`hybrid_mesher.normals.is_height_field`).
    normal_neighbors : int
        Neighbours used for PCA normal estimation.
    max_hole : int
        Largest boundary loop, in boundary edges, closed by Delaunay hole filling;
        0 turns filling off.
    rotate_ball : bool
        When the ball reaches nothing on the normal side of an edge, pivot it on the
        other side ("ball rotated in 3D").
    insert_unreached : bool
        After hole filling, insert the points no ball reached (noise just under the
        surface the ball rolled over) into the faces they lie on, when within a quarter of
        the initial ball diameter of them along their normal.
    region_points : int
        Points per region of the first pivoting pass: clouds of at least twice as many are
        cut into ``n // region_points`` slabs (at most 16) pivoted in parallel threads
        (each adds faces between its own points only) before one pass over all points
        closes the seams; 0 pivots the whole cloud at once. The
        regions depend on the cloud only, so the output does not depend on the threads.
    """

    diameter: float | None = None
    max_diameter: float | None = None
    growth: float = 1.5
    normals: str = "auto"
    viewpoint: tuple[float, float, float] | None = None
    orient: str = "auto"
    height_field: bool | None = None
    normal_neighbors: int = 16
    max_hole: int = 24
    rotate_ball: bool = True
    insert_unreached: bool = True
    region_points: int = 250_000

    DEFAULT_MAX_DIAMETER_FACTOR = 2.25

    def __post_init__(self) -> None:
        if self.diameter is not None and not (math.isfinite(self.diameter) and self.diameter > 0):
            raise ConfigError.naming(f"$diameter must be a positive number, got {literal(repr(self.diameter))}")
        if self.max_diameter is not None:
            if not (math.isfinite(self.max_diameter) and self.max_diameter > 0):
                raise ConfigError.naming(f"$max_diameter must be a positive number, got {literal(repr(self.max_diameter))}")
            if self.diameter is not None and self.max_diameter < self.diameter:
                raise ConfigError.naming(
                    f"$max_diameter ({self.max_diameter:g}) is smaller than $diameter ({self.diameter:g})"
                )
        if not (math.isfinite(self.growth) and self.growth > 1.0):
            raise ConfigError(f"growth factor must be greater than 1, got {self.growth!r}")
        if self.normals not in NORMAL_MODES:
            raise ConfigError.naming(f"$normals must be one of {', '.join(NORMAL_MODES)}, got {literal(repr(self.normals))}")
        if self.viewpoint is not None:
            if len(self.viewpoint) != 3 or not all(math.isfinite(float(v)) for v in self.viewpoint):
                raise ConfigError.naming(f"$viewpoint must be three finite numbers X,Y,Z, got {literal(repr(self.viewpoint))}")
        if self.orient not in ORIENT_MODES:
            raise ConfigError.naming(f"$orient must be one of {', '.join(ORIENT_MODES)}, got {literal(repr(self.orient))}")
        if self.viewpoint is not None and self.orient not in ("auto", "viewpoint"):
            raise ConfigError.naming(f"$orient {literal(self.orient)} contradicts $viewpoint (which orients towards the viewpoint)")
        if self.viewpoint is None and self.orient == "viewpoint":
            raise ConfigError.naming("$orient viewpoint needs $viewpoint X,Y,Z")
        if self.normal_neighbors < 3:
            raise ConfigError(f"normal_neighbors must be at least 3, got {self.normal_neighbors}")
        if self.region_points < 0:
            raise ConfigError(f"region_points must be 0 or more, got {self.region_points}")
        if self.max_hole < 0:
            raise ConfigError.naming(f"$max_hole must be 0 or more, got {literal(self.max_hole)}")

    def with_chosen_diameter(self, diameter: float) -> Settings:
        """These settings with the first ball ``diameter`` chosen from the point spacing.

        Raises
        ------
        ConfigError
            ``max_diameter`` is smaller (as for a given ``diameter``: the message says
            the diameter was chosen).
        """
        if self.max_diameter is not None and self.max_diameter < diameter:
            raise ConfigError.naming(
                f"$max_diameter ({self.max_diameter:g}) is smaller than the ball diameter {diameter:g} chosen "
                "from the point spacing (give $diameter too, or a larger $max_diameter)"
            )
        return replace(self, diameter=float(diameter))

    def diameters(self, initial: float) -> list[float]:
        """Ball diameters of the successive passes, from ``initial`` up to the maximum.

        Parameters
        ----------
        initial : float
            The first pass's diameter (``self.diameter`` or the one chosen from spacing).

        Returns
        -------
        list of float
            Increasing diameters; the last one equals the maximum diameter.
        """
        top = self.max_diameter if self.max_diameter is not None else self.DEFAULT_MAX_DIAMETER_FACTOR * initial
        out = [initial]
        while out[-1] * self.growth < top * (1 - 1e-9):
            out.append(out[-1] * self.growth)
        if top > out[-1] * (1 + 1e-9):
            out.append(top)
        return out


# --------------------------------------------------------------------------- sizes

_UNITS = {
    "": 1, "b": 1,
    "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
    "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40,
    "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40,
}
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-zA-Z]*)\s*$")


def parse_size(text: str | int, *, option: str = "memory_limit") -> int:
    """Parse a memory size such as ``"512MB"``, ``"1.5GiB"`` or ``"1000000"``.

    Units are case-insensitive: ``B``; decimal ``KB``, ``MB``, ``GB``, ``TB``
    (powers of 1000); binary ``KiB``, ``MiB``, ``GiB``, ``TiB`` and the one-letter
    ``K``, ``M``, ``G``, ``T`` (powers of 1024). A bare number is in bytes.

    Parameters
    ----------
    text : str or int
        The size; an int is taken as bytes.
    option : str
        The option named in error messages (a keyword: the command line says its flag).

    Returns
    -------
    int
        Size in bytes, rounded to the nearest byte, at least 1.

    Raises
    ------
    ConfigError
        Unparseable text, unknown unit, or a size that is zero.
    """
    if isinstance(text, numbers.Integral) and not isinstance(text, bool):  # (numpy integers too)
        if text < 1:
            raise ConfigError.naming(f"${option} must be positive, got {literal(text)}")
        return int(text)
    m = _SIZE_RE.match(str(text))
    if not m:
        raise ConfigError.naming(
            f"${option}: cannot read {literal(repr(text))} as a size; expected a number with an optional unit, "
            "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"
        )
    value, unit = float(m.group(1)), m.group(2).lower()
    if unit not in _UNITS:
        raise ConfigError.naming(
            f"${option}: unknown unit {literal(repr(m.group(2)))} in {literal(repr(text))}; use B, KB, MB, GB, TB, "
            "KiB, MiB, GiB or TiB"
        )
    size = round(value * _UNITS[unit])
    if size < 1:
        raise ConfigError.naming(f"${option} must be positive, got {literal(repr(text))}")
    return int(size)
