"""The mesh near the boundary as the rounds of hole filling change it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FillState"]


@dataclass
class FillState:
    """What the rounds after the first one read and change.

    Attributes
    ----------
    n : int
        Number of points.
    faces : (m, 3) int
        The input faces near the boundary that are still kept (rows of the local copy).
    removable : (m0,) bool or None
        Which rows of the local copy, as it was first taken, may be removed.
    near : (n,) bool
        Every vertex on the current boundary or a patch (and maybe more).
    used_outside : (n,) bool
        The vertices used by input faces away from the boundary (never looked at).
    unreached : (n,) bool or None
        The caller's unreached points no face uses.
    patches : list of (t, 3) int64
        The patches accepted so far, in output order.
    removed, removed_label : (r,) int64
        Rows of the local copy removed, and the patch replacing each.
    filled, points_added : int
        Loops closed and points inserted so far.
    """

    n: int
    faces: np.ndarray
    removable: np.ndarray | None
    near: np.ndarray
    used_outside: np.ndarray
    unreached: np.ndarray | None
    patches: list = field(default_factory=list)
    removed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    removed_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    filled: int = 0
    points_added: int = 0

    def used_points(self, *arrays: np.ndarray) -> np.ndarray:
        """(n,) bool: the points the faces away from the boundary or any of ``arrays`` use."""
        used = self.used_outside.copy()
        for a in arrays:
            used[np.asarray(a).ravel()] = True
        return used

    def free_points(self, used: np.ndarray) -> np.ndarray:
        """(n,) bool: the points a patch may insert, given the points ``used`` ((n,) bool)."""
        return ~used if self.unreached is None else (self.unreached | ~used)
