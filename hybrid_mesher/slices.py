"""The slice planner's names under their former module: see :mod:`hybrid_mesher.streaming`.

The planner lives in :mod:`hybrid_mesher.streaming.plan` (and the bounds pass in
:mod:`~hybrid_mesher.streaming.bounds`), the slice files in
:mod:`~hybrid_mesher.streaming.workspace`, ``parse_size`` in :mod:`hybrid_mesher.config`;
this module only names them for code that imports them from here.
"""

from __future__ import annotations

from .config import parse_size
from .streaming.bounds import HISTOGRAM_BINS, AxisHistogram, Bounds, scan_bounds
from .streaming.plan import (
    DEFAULT_MEMORY_SHARE,
    MAX_SLICES,
    SlicePlan,
    default_memory_limit,
    plan_slices,
    plan_slices_from_histogram,
)
from .streaming.workspace import SliceData, SliceFile, bucket_points, load_slice, record_dtype, slice_workspace

__all__ = [
    "AxisHistogram",
    "Bounds",
    "SlicePlan",
    "SliceFile",
    "SliceData",
    "DEFAULT_MEMORY_SHARE",
    "HISTOGRAM_BINS",
    "MAX_SLICES",
    "parse_size",
    "default_memory_limit",
    "plan_slices",
    "plan_slices_from_histogram",
    "scan_bounds",
    "slice_workspace",
    "bucket_points",
    "load_slice",
    "record_dtype",
]
