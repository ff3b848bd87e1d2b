"""Open-addressing hash tables over int64 keys, and a sorted-key lookup, for the compiled kernels.

One hash function serves every table of the package (the pivot's grid cells and edge
lookups, the hole filler's added edges, the insertion's edge set, the half-edge twins):
Fibonacci hashing, whose high bits spread consecutive keys (neighbouring cells, edges of
one vertex) over the whole table.
"""

from __future__ import annotations

import numba
import numpy as np

from .kernels import JIT_HELPER, JIT_KERNEL

__all__ = [
    "HASH_MULTIPLIER", "fill_pair_table", "hash_slot", "key_in_sorted", "key_set_add", "key_set_find", "key_set_remove",
    "pair_table_find", "table_slot",
]

#: Fibonacci hashing multiplier (2^64 / golden ratio)
HASH_MULTIPLIER = np.uint64(11400714819323198485)


@numba.njit(**JIT_HELPER)
def hash_slot(key, mask):
    """First slot of ``key`` in a table of ``mask + 1`` slots (a power of two)."""
    return np.int64(((np.uint64(key) * HASH_MULTIPLIER) >> np.uint64(32)) & np.uint64(mask))


@numba.njit(**JIT_HELPER)
def table_slot(table, key):
    """Slot of ``key`` (>= 0) in the table (-1 = empty), or the empty slot where it would go
    (linear probing)."""
    mask = table.shape[0] - 1
    h = hash_slot(key, mask)
    while table[h] != -1 and table[h] != key:
        h = (h + 1) & mask
    return h


@numba.njit(**JIT_HELPER)
def key_in_sorted(keys, key):
    """Whether ``key`` is in the sorted array ``keys`` (binary search; the kernels' own,
    cheaper to compile than ``np.searchsorted``)."""
    lo = 0
    hi = keys.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo < keys.shape[0] and keys[lo] == key


@numba.njit(**JIT_KERNEL)
def fill_pair_table(table, cell_keys):
    """Enter ``cell_keys[c]`` with the value ``c`` into ``table`` ((h, 2) int64 rows of
    (key, value), a power of two; free rows have a negative value, as any key may be)."""
    mask = table.shape[0] - 1
    for c in range(cell_keys.shape[0]):
        h = hash_slot(cell_keys[c], mask)
        while table[h, 1] >= 0:
            h = (h + 1) & mask
        table[h, 0] = cell_keys[c]
        table[h, 1] = c


@numba.njit(**JIT_HELPER)
def pair_table_find(table, key):
    """The value of ``key`` in a table filled by :func:`fill_pair_table`, or -1."""
    mask = table.shape[0] - 1
    h = hash_slot(key, mask)
    while True:
        number = table[h, 1]
        if number < 0:
            return -1
        if table[h, 0] == key:
            return number
        h = (h + 1) & mask


# A set of int64 keys (>= 0) with deletions (the insertion's edge set): open addressing,
# -1 empty, -2 deleted. ``fill[0]`` counts the slots ever taken (live or deleted); past
# 70 % the table is rebuilt from its live keys, which are at most a quarter of it, so
# every probe sequence ends.


@numba.njit(**JIT_HELPER)
def key_set_find(table, key):
    """Slot of ``key`` in the key set ``table``, or -1."""
    mask = table.shape[0] - 1
    h = hash_slot(key, mask)
    while True:
        k = table[h]
        if k == key:
            return h
        if k == -1:
            return -1
        h = (h + 1) & mask


@numba.njit(**JIT_HELPER)
def _key_set_put(table, fill, key):
    """Put ``key`` into the key set (in a deleted slot on its probe path, if any)."""
    mask = table.shape[0] - 1
    h = hash_slot(key, mask)
    free = -1
    while True:
        k = table[h]
        if k == key:
            return
        if k == -2 and free < 0:
            free = h  # reusable once the key is known to be absent
        if k == -1:
            if free >= 0:
                table[free] = key
            else:
                table[h] = key
                fill[0] += 1
            return
        h = (h + 1) & mask


@numba.njit(**JIT_HELPER)
def key_set_add(table, fill, key):
    """Add ``key`` to the key set ``table``, rebuilding it when it is 70 % taken."""
    _key_set_put(table, fill, key)
    if fill[0] * 10 > table.shape[0] * 7:
        m = 0
        for i in range(table.shape[0]):
            if table[i] >= 0:
                m += 1
        live = np.empty(m, np.int64)  # (a loop, not a compiled array expression)
        m = 0
        for i in range(table.shape[0]):
            if table[i] >= 0:
                live[m] = table[i]
                m += 1
        table[:] = -1
        fill[0] = 0
        for i in range(live.shape[0]):
            _key_set_put(table, fill, live[i])


@numba.njit(**JIT_HELPER)
def key_set_remove(table, key):
    """Remove ``key`` from the key set ``table`` (nothing when absent)."""
    slot = key_set_find(table, key)
    if slot >= 0:
        table[slot] = -2
