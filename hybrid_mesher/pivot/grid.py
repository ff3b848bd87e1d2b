"""The pivot's spatial grid: cells of the ball's diameter, their points contiguous in the
cell-sorted order, and the compiled lookups of a point's cell and the blocks around it."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from ..hashing import fill_pair_table, pair_table_find
from ..kernels import JIT_HELPER, JIT_KERNEL

logger = logging.getLogger(__name__)

# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class Grid:
    origin: np.ndarray  # (3,) float64
    cell: float
    #: (6,) int64: cells along x, y, z, then the strides of the cell key
    #: ``i * dims[3] + j * dims[4] + k * dims[5]``; the longest axis has the largest stride,
    #: so that a slab of cells across it is one range of the sorted points. When the cells
    #: of the bounding box outnumber int64 (a far outlier), the strides past the unit one
    #: are large odd multipliers and the key is that sum modulo 2**64: a hash of the cell,
    #: checked to be one-to-one over the occupied cells
    dims: np.ndarray
    #: (h, 2) int64 hash table of occupied cells: (cell key, cell number), or (-1, -1) when
    #: free (a free slot is told by its cell number: wrapped keys may be negative)
    keys: np.ndarray
    starts: np.ndarray  # (c + 1,) int32 offsets into order, by cell number
    order: np.ndarray  # (n,) int32 point indices sorted by cell key
    #: (c, 9) int32 (int64 past 2**29 cells): for each occupied cell, its 27 neighbours as 9 rows of three cells
    #: along the unit-stride axis (consecutive keys: consecutive cell numbers, whose points
    #: are contiguous), each row as ``4 * first cell number + cells`` (0 to 3 cells); see
    #: :func:`block_range`
    rows: np.ndarray


@numba.njit(**JIT_HELPER)
def _cell_key(points, p, origin, cell, strides):
    """Key of the cell of point p."""
    return (
        np.int64(math.floor((points[p, 0] - origin[0]) / cell)) * strides[0]
        + np.int64(math.floor((points[p, 1] - origin[1]) / cell)) * strides[1]
        + np.int64(math.floor((points[p, 2] - origin[2]) / cell)) * strides[2]
    )


@numba.njit(**JIT_KERNEL)
def _cell_keys(points, origin, cell, strides, keys):
    """Key of each point's cell (one loop instead of several (n, 3) temporaries)."""
    for p in range(points.shape[0]):
        keys[p] = _cell_key(points, p, origin, cell, strides)


#: most occupied cells per slot of the grid's hash table (linear probing: about 2 probes a
#: lookup of an occupied cell at this load, against 1.3 at a half)
GRID_TABLE_LOAD = 0.7

#: :func:`build_grid` sorts (key, index) packed in one int64 when the keys are below this
#: and the indices at most ``_PACKED_INDEX``
_PACKED_KEYS = 1 << 32
_PACKED_INDEX = (1 << 31) - 1


@numba.njit(**JIT_KERNEL)
def _packed_cell_keys(points, origin, cell, strides, keys):
    """As :func:`_cell_keys`, each key shifted past 31 bits holding the point's index."""
    for p in range(points.shape[0]):
        keys[p] = (_cell_key(points, p, origin, cell, strides) << 31) | p


@numba.njit(**JIT_KERNEL)
def _unpack_keys(keys, order):
    """Split sorted packed keys in place: ``order`` takes the indices, ``keys`` the keys."""
    for p in range(keys.shape[0]):
        order[p] = keys[p] & _PACKED_INDEX
        keys[p] >>= 31


@numba.njit(**JIT_KERNEL)
def _fill_rows(uniq, table, s1, s2, rows):
    """For each occupied cell, its 9 rows of three neighbour cells (keys ``centre - 1 ..
    centre + 1`` with ``centre = key + s1 * dj + s2 * dk``) as ``4 * first + count`` of
    the occupied ones (their cell numbers are consecutive: the keys are); an empty row is 0.
    (Half the memory of two offsets a row; the offsets are two reads of ``starts`` away.)"""
    for c in range(uniq.shape[0]):
        r = 0
        for dj in range(-1, 2):
            for dk in range(-1, 2):
                centre = uniq[c] + s1 * dj + s2 * dk
                first = -1
                last = -1
                for dx in range(-1, 2):
                    q = pair_table_find(table, centre + dx)
                    if q >= 0:
                        if first < 0:
                            first = q
                        last = q
                rows[c, r] = 4 * first + (last - first + 1) if first >= 0 else 0
                r += 1


#: cell keys of a bounding box with fewer cells than this are exact (no int64 overflow,
#: even for the neighbours of its border cells)
_EXACT_KEYS = 1 << 62

#: strides of the hashed keys: odd 62-bit multipliers (the longest axis gets the larger),
#: tried in turn until the keys of the occupied cells are one-to-one
_HASH_STRIDES = (
    (0x2545F4914F6CDD1D, 0x3C6EF372FE94F82B),
    (0x1B873593CC9E2D51, 0x2FC94E1F4D8BC6E3),
    (0x165667B19E3779F9, 0x27D4EB2F165667C5),
)


def _grid_strides(dims: np.ndarray, salt: int) -> tuple[np.ndarray, bool]:
    """Key strides by axis for a grid of ``dims`` cells, and whether the keys are exact.

    The shortest axis has the unit stride (rows of three cells are consecutive keys) and
    the longest the largest. Exact strides are the dense box numbering; hashed ones
    (``salt`` picks the multipliers) wrap modulo 2**64.
    """
    shortest, middle, longest = (int(a) for a in np.argsort(dims, kind="stable"))
    d = [int(v) for v in dims]
    strides = np.zeros(3, np.int64)
    strides[shortest] = 1
    if d[0] * d[1] * d[2] < _EXACT_KEYS:
        strides[middle] = d[shortest]
        strides[longest] = d[shortest] * d[middle]
        return strides, True
    mid_hash, long_hash = _HASH_STRIDES[salt % len(_HASH_STRIDES)]
    strides[middle] = d[shortest] if d[shortest] * d[middle] < _EXACT_KEYS else mid_hash
    strides[longest] = long_hash
    return strides, False


def _hashed_keys_ok(points: np.ndarray, origin: np.ndarray, cell: float, order: np.ndarray, starts: np.ndarray,
                    uniq: np.ndarray) -> bool:
    """Whether hashed keys tell the occupied cells apart: each run of sorted points is one
    cell, no two runs share a key, and no key is at the ends of int64 (where key + 1 wraps)."""
    if len(np.unique(uniq)) != len(uniq):
        return False
    info = np.iinfo(np.int64)
    if ((uniq == info.min) | (uniq == info.max)).any():
        return False
    index = np.floor((points[order] - origin) / cell).astype(np.int64)
    first = np.repeat(index[starts[:-1]], np.diff(starts), axis=0)
    return bool((index == first).all())


def build_grid(points: np.ndarray, cell: float) -> Grid:
    """Uniform grid over the points with cubic cells of side ``cell``.

    Occupied cells are found through an open-addressing hash table: one or two probes per
    lookup instead of a binary search over all cells, for the 27 lookups of every pivot.
    Points are sorted by cell: by key, or, with hashed keys, by layer across the longest
    axis and then key (a slab of layers stays one range of the sorted points)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    lower = points.min(axis=0)
    origin = lower - cell
    # floor is monotone: the largest cell index is that of the largest coordinate; the
    # clip keeps absurd extents (overflowing int64) countable, their keys are hashed
    extent = np.minimum(np.floor((points.max(axis=0) - origin) / cell), 2.0**62)
    dims = extent.astype(np.int64) + 2
    n = len(points)
    for salt in range(len(_HASH_STRIDES)):
        strides, exact = _grid_strides(dims, salt)
        keys = np.empty(n, np.int64)
        if exact and int(dims[0]) * int(dims[1]) * int(dims[2]) <= _PACKED_KEYS and n <= _PACKED_INDEX + 1:
            # key and index in one int64, sorted in place: the stable order by key without
            # an argsort's int64 index and a gathered copy of the keys (12 bytes a point
            # held instead of 24)
            _packed_cell_keys(points, origin, float(cell), strides, keys)
            keys.sort()
            order = np.empty(n, np.int32)
            _unpack_keys(keys, order)
            sorted_keys = keys
        else:
            _cell_keys(points, origin, float(cell), strides, keys)
            if exact:
                order = np.argsort(keys, kind="stable")
            else:
                longest = int(np.argmax(strides))
                layer = np.floor((points[:, longest] - origin[longest]) / cell).astype(np.int64)
                order = np.lexsort((keys, layer))
            sorted_keys = keys[order]
        del keys
        # the keys are sorted: a run starts where the key changes (no second sort as in np.unique)
        new_run = np.empty(n, bool)
        new_run[:1] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new_run[1:])
        starts = np.flatnonzero(new_run)
        del new_run
        uniq = sorted_keys[starts]
        del sorted_keys
        starts = np.append(starts, n).astype(np.int32)
        if exact or _hashed_keys_ok(points, origin, float(cell), order, starts, uniq):
            break
        logger.debug("hashed cell keys (salt %d) not one-to-one; trying other strides", salt)
    if not exact:
        logger.debug("grid of %s cells: hashed cell keys", "x".join(str(int(v)) for v in dims))
    size = 1 << max(4, int(np.ceil(np.log2(len(uniq) / GRID_TABLE_LOAD + 1))))
    table = np.full((size, 2), -1, np.int64)
    fill_pair_table(table, uniq)
    # one lookup of the midpoint's cell then gives all 27 neighbours in 9 ranges, instead of
    # 27 hash probes (random memory accesses) per pivot; occupied cells never touch the
    # grid's border (it has a free layer), so key +- 1 stays in the row
    # (int64 only past 2**29 occupied cells, where 4 * cell number leaves int32)
    rows = np.empty((len(uniq), 9), np.int32 if len(uniq) < 1 << 29 else np.int64)
    by_extent = np.argsort(strides, kind="stable")
    _fill_rows(uniq, table, strides[by_extent[1]], strides[by_extent[2]], rows)
    return Grid(origin, float(cell), np.concatenate([dims, strides]).astype(np.int64), table, starts, order.astype(np.int32, copy=False), rows)


# --------------------------------------------------------------------------- kernel helpers


@numba.njit(**JIT_HELPER)
def cell_of(x, y, z, origin, cell):
    return (
        np.int64(math.floor((x - origin[0]) / cell)),
        np.int64(math.floor((y - origin[1]) / cell)),
        np.int64(math.floor((z - origin[2]) / cell)),
    )


@numba.njit(**JIT_HELPER)
def cell_number(i, j, k, dims, keys):
    """Number of the occupied cell (i, j, k), or -1 when it is empty or out of bounds."""
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return -1
    return pair_table_find(keys, i * dims[3] + j * dims[4] + k * dims[5])


@numba.njit(**JIT_HELPER)
def _cell_range(i, j, k, dims, keys, starts):
    """Range in ``order`` of the points in cell (i, j, k); empty when out of bounds."""
    c = cell_number(i, j, k, dims, keys)
    if c < 0:
        return 0, 0
    return starts[c], starts[c + 1]


@numba.njit(**JIT_HELPER)
def block_range(here, r, ci, cj, ck, dims, keys, starts, rows):
    """Range in ``order`` of block ``r`` of the 27 cells around cell (ci, cj, ck).

    ``here`` is that cell's number (:func:`cell_number`). When it is occupied its table
    gives the neighbours in 9 blocks (rows of three cells along the unit-stride axis); when it is empty each
    of the 27 cells is a block, looked up on its own. Loop ``r`` over ``range(n_blocks(here))``."""
    if here >= 0:
        row = rows[here, r]
        first = row >> 2
        return starts[first], starts[first + (row & 3)]
    return _cell_range(ci + r // 9 - 1, cj + (r // 3) % 3 - 1, ck + r % 3 - 1, dims, keys, starts)


@numba.njit(**JIT_HELPER)
def n_blocks(here):
    """How many blocks :func:`block_range` gives around the cell numbered ``here``."""
    return 9 if here >= 0 else 27


@numba.njit(**JIT_HELPER)
def block_points(here, ci, cj, ck, dims, keys, starts, rows):
    """Points in the 3 x 3 x 3 cells around cell (ci, cj, ck)."""
    total = 0
    for r in range(n_blocks(here)):
        lo, hi = block_range(here, r, ci, cj, ck, dims, keys, starts, rows)
        total += hi - lo
    return total


#: passes after the first pivot an edge (or seed at a vertex) only where the 3 x 3 x 3 grid
#: cells around it hold at most this many points. On a surface those cells hold about
#: 8-14 (r / s)^2 points for a ball of radius r and spacing s, so this bounds r / s at about
#: 9: a larger ball is only tried where the local spacing is sparse enough to call for it,
#: never in dense parts (already meshed by the first ball) or in volume clutter (vegetation),
#: where it would only cost time.
MAX_BLOCK_POINTS = 1000
#: ``max_block`` of a pass without the limit (the first)
NO_BLOCK_LIMIT = np.iinfo(np.int64).max
