"""Orientation of estimated normals across slices: the driver's sign step.

Every slice orients its normals by itself, within each connected piece of its
neighbourhood graph (:func:`~hybrid_mesher.streaming.tasks.normals_task`). The driver
then decides one sign per piece of every slice, from what neighbouring slices share: the
pieces are joined along a maximum spanning forest of their agreement on the shared
points (the sign-carrying union-find of :func:`hybrid_mesher.normals.join_signs`), as a
spanning tree over the whole cloud would join them, and each joined group is turned the
way the in-core rule turns a whole piece (its highest points face up, or under the
``up`` rule its normals face up on balance). Which rule, and whether the cloud is a
height field, is decided once for the whole cloud (:func:`orientation_rule`).
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

from .. import normals as normals_module
from ..config import Settings
from ..core import first_occurrences
from ..io.chunked import PlyVertexSource
from ..stats import RunTimer
from .bounds import Bounds
from .plan import run_centre
from .sampling import read_sample

__all__ = ["Band", "OrientationVotes", "SeamVotes", "TopPoints", "below_top", "orientation_rule",
           "resolve_orientation", "seam_votes"]

logger = logging.getLogger(__name__)


class Band(NamedTuple):
    """The points a slice shares with a neighbour, as the slice sees them.

    Attributes
    ----------
    rows : (s,) int64
        Input rows, increasing.
    pieces : (s,) int32
        The slice's piece of each.
    normals : (s, 3) float64
        The slice's normals (before any piece is turned).
    """

    rows: np.ndarray
    pieces: np.ndarray
    normals: np.ndarray


class TopPoints(NamedTuple):
    """The highest core points of each piece of a slice (the ``outward`` rule's voters).

    Attributes
    ----------
    pieces, z, rows, nz : (t,) arrays
        Piece (int32), height, input row (int64) and normal ``n_z`` of each point.
    """

    pieces: np.ndarray
    z: np.ndarray
    rows: np.ndarray
    nz: np.ndarray


class SeamVotes(NamedTuple):
    """Agreement of the pieces of slices ``i`` and ``i + 1`` on the points they share.

    Attributes
    ----------
    piece_a, piece_b : (e,) int64
        Pairs of pieces sharing points.
    vote : (e,) float64
        Shared points where their normals agree minus those where they disagree.
    """

    piece_a: np.ndarray
    piece_b: np.ndarray
    vote: np.ndarray


def below_top(group: np.ndarray) -> np.ndarray:
    """For rows sorted by group (then rank), how many rows of its group follow each one.

    Parameters
    ----------
    group : (k,) int

    Returns
    -------
    (k,) int64
    """
    if len(group) == 0:
        return np.zeros(0, np.int64)
    last = np.r_[np.flatnonzero(group[1:] != group[:-1]), len(group) - 1]
    return np.repeat(last, np.diff(np.r_[-1, last])) - np.arange(len(group))


def seam_votes(a: Band, b: Band) -> SeamVotes:
    """Agreement of two neighbouring slices' pieces on the points they share.

    Parameters
    ----------
    a, b : Band
        The shared band as each slice sees it.

    Returns
    -------
    SeamVotes
    """
    _, ia, ib = np.intersect1d(a[0], b[0], assume_unique=True, return_indices=True)
    if len(ia) == 0:
        return SeamVotes(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    agree = np.sign(np.einsum("ij,ij->i", a[2][ia], b[2][ib]))
    pa, pb = a[1][ia].astype(np.int64), b[1][ib].astype(np.int64)
    key = pa * (int(pb.max()) + 1) + pb
    uniq, inverse = np.unique(key, return_inverse=True)
    vote = np.bincount(inverse, weights=agree, minlength=len(uniq))
    return SeamVotes(uniq // (int(pb.max()) + 1), uniq % (int(pb.max()) + 1), vote)


def _joined(n_pieces: list[int], votes: dict[int, SeamVotes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every piece's group and sign in it, joined along the strongest seams first.

    Returns
    -------
    offset : (slices + 1,) int64
        First node of each slice's pieces.
    root : (nodes,) int64
    sign : (nodes,) float64
    """
    offset = np.r_[0, np.cumsum(n_pieces)].astype(np.int64)
    us, vs, ws = [], [], []
    for i, (pa, pb, vote) in sorted(votes.items()):
        us.append(offset[i] + pa)
        vs.append(offset[i + 1] + pb)
        ws.append(vote)
    u = np.concatenate(us) if us else np.zeros(0, np.int64)
    v = np.concatenate(vs) if vs else np.zeros(0, np.int64)
    w = np.concatenate(ws) if ws else np.zeros(0)
    # Kruskal over piece pairs (a few per seam), strongest agreement or disagreement first
    order = np.lexsort((v, u, -np.abs(w)))
    agree = np.where(w[order] >= 0, 1, -1).astype(np.int8)
    root, sign = normals_module.join_signs(u[order], v[order], agree, int(offset[-1]))
    return offset, root, sign.astype(np.float64)


def resolve_orientation(
    n_pieces: list[int], votes: dict[int, SeamVotes], tops: dict[int, TopPoints], m: int,
    ups: dict[int, np.ndarray] | None = None,
) -> list[np.ndarray]:
    """Signs turning every piece of every slice into one orientation that faces out (or up).

    Pieces of neighbouring slices that share points are joined along a maximum spanning
    forest of their agreement (strongest seams first), which fixes their relative signs;
    each joined group is then turned so that the normals of its ``m`` highest points
    face up on balance, as the in-core orientation turns a whole piece; or, under the
    ``up`` rule (``ups`` given), so that the sum of its normals' ``n_z`` is not negative.

    Parameters
    ----------
    n_pieces : list of int
        Pieces per slice.
    votes : dict
        ``i -> SeamVotes`` of slices ``i`` and ``i + 1`` (:func:`seam_votes`).
    tops : dict
        ``i -> TopPoints`` of slice ``i``'s pieces.
    m : int
        Points that vote per group.
    ups : dict, optional
        ``i -> (pieces,) float64``: the sum of ``n_z`` over the core points of each piece
        of slice ``i`` (the ``up`` rule; ``tops`` is then not used).

    Returns
    -------
    list of (pieces,) float64
        ``+1`` or ``-1`` per piece of each slice.
    """
    offset, root, sign = _joined(n_pieces, votes)
    n_nodes = int(offset[-1])
    if ups is not None:
        nz = np.zeros(n_nodes)
        for i, up in ups.items():
            nz[offset[i]:offset[i] + len(up)] = up
        up_sum = np.bincount(root, weights=nz * sign, minlength=n_nodes)
        flips = sign * np.where(up_sum[root] < 0, -1.0, 1.0)
        return [flips[offset[i]:offset[i + 1]] for i in range(len(n_pieces))]
    # the group's m highest points (each point votes once: in the slice that owns it)
    keys = sorted(tops)
    node = np.concatenate([offset[i] + tops[i][0] for i in keys]) if tops else np.zeros(0, np.int64)
    z = np.concatenate([tops[i][1] for i in keys]) if tops else np.zeros(0)
    row = np.concatenate([tops[i][2] for i in keys]) if tops else np.zeros(0, np.int64)
    nz = np.concatenate([tops[i][3] for i in keys]) if tops else np.zeros(0)
    group = root[node]
    o = np.lexsort((row, z, group))
    voters = o[below_top(group[o]) < m]
    up = np.bincount(group[voters], weights=(nz * sign[node])[voters], minlength=n_nodes)
    flips = sign * np.where(up[root] < 0, -1.0, 1.0)
    return [flips[offset[i]:offset[i + 1]] for i in range(len(n_pieces))]


class OrientationVotes:
    """What the first pass's slices report, gathered as they finish (in any order),
    until every slice has: then :meth:`flips`.

    Parameters
    ----------
    n_slices : int
    settings : Settings
        The run's (its ``orient`` rule and ``normal_neighbors``).
    """

    def __init__(self, n_slices: int, settings: Settings) -> None:
        self.n_slices = n_slices
        self.settings = settings
        self.n_pieces = [0] * n_slices
        self.done = 0
        self._bands: dict[int, dict[int, Band]] = {}
        self._votes: dict[int, SeamVotes] = {}
        self._tops: dict[int, TopPoints] = {}
        self._ups: dict[int, np.ndarray] = {}

    def add(self, i: int, n_pieces: int, bands: dict[int, Band], top: TopPoints | None,
            up: np.ndarray | None) -> None:
        """Slice ``i``'s pieces, its bands shared with each neighbour, and its voters."""
        self.done += 1
        self.n_pieces[i] = n_pieces
        if top is not None:
            self._tops[i] = top
        if up is not None:
            self._ups[i] = up
        self._bands[i] = bands
        # a seam is compared as soon as both of its slices are in (their bands then go)
        for a, b in ((i - 1, i), (i, i + 1)):
            if a in self._bands and b in self._bands:
                if b in self._bands[a] and a in self._bands[b] and self.n_pieces[a] and self.n_pieces[b]:
                    self._votes[a] = seam_votes(self._bands[a].pop(b), self._bands[b].pop(a))

    def flips(self) -> list[np.ndarray]:
        """The sign of every piece of every slice (:func:`resolve_orientation`), once all are in."""
        if self.done != self.n_slices:
            raise RuntimeError(f"orientation asked for after {self.done} of {self.n_slices} slices")
        m = self.settings.normal_neighbors + 1
        flips = resolve_orientation(self.n_pieces, self._votes, self._tops, m,
                                    self._ups if self.settings.orient == "up" else None)
        self._bands.clear()
        logger.debug(
            "orientation: %d pieces in %d slices, %d seam pairs", sum(self.n_pieces), self.n_slices,
            sum(len(v[2]) for v in self._votes.values()),
        )
        return flips


def orientation_rule(
    source: PlyVertexSource, bounds: Bounds, settings: Settings, chunk_points: int, timer: RunTimer
) -> tuple[str, bool | None]:
    """The rule estimated normals follow in every slice: ``settings.orient`` or the viewpoint,
    or for ``auto`` the rule the in-core run chooses, decided once for the whole cloud on
    the same rows (``sample_rows(n_finite, AUTO_SAMPLE)`` of the finite points, in file order);
    under the ``up`` rule, whether the cloud is meshed as a height field, decided alike.

    Returns
    -------
    rule : str
        ``"up"``, ``"outward"`` or ``"viewpoint"``.
    height_field : bool or None
        ``settings.height_field`` when given or when the rule is not ``up``, else
        :func:`~hybrid_mesher.normals.is_height_field` of the sample.
    """
    from ..spacing import sample_rows

    rule = normals_module.check_orient(settings.orient, settings.viewpoint)
    if rule not in ("auto", "up") or (rule == "up" and settings.height_field is not None):
        return rule, settings.height_field
    chosen = sample_rows(bounds.n_finite, normals_module.AUTO_SAMPLE)
    with timer.phase("read"):
        sample = read_sample(source, chosen, chunk_points)
    sample = sample - np.asarray(run_centre(bounds), np.float64)  # as the slices are meshed
    # repeated points are meshed once, as in core (copies would make neighbourhoods of one point)
    sample = sample[first_occurrences(sample, np.arange(len(sample)))]
    if rule == "auto":
        rule, balance = normals_module.choose_orientation(sample, settings.normal_neighbors)
        logger.info("%s: normals face %s (surface balance %.2f)", source.name, rule, balance)
    height_field = settings.height_field
    if rule == "up" and height_field is None:
        height_field = normals_module.is_height_field(sample, settings.normal_neighbors)
    return rule, height_field
