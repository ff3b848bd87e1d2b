"""Out-of-core meshing: spatial slices with overlap bands, seam stitching, incremental output.

The modules, by responsibility: :mod:`.bounds` (the bounds pass over the file),
:mod:`.plan` (where the slabs are cut and how many), :mod:`.sampling` (the spacing
sample), :mod:`.workspace` (the slice files and the arrays the tasks exchange),
:mod:`.tasks` (the work of one slice), :mod:`.orientation` (the driver's sign step for
estimated normals), :mod:`.scheduler` (steps with declared dependencies),
:mod:`.executors` (where the tasks run: this process or a process pool; a Dask
cluster in :mod:`hybrid_mesher.distributed`) and :mod:`.driver` (the run, file to file).

The file is read in passes over fixed-size chunks (bounds, a spacing sample, bucketing
into per-slice temporary files, copying vertices to the output); then the slices are
meshed, each holding only its core and its overlap bands, in one process or in several
worker processes. The result does not depend on how many processes run: every slice is
meshed by a pure function of its slice file and of files written by the slices it
depends on, and the faces are appended to the output strictly in slice order.

Seams (even / odd slices). Every core is at least ``MIN_CORE_OVERLAPS`` overlap widths
wide, so a point lies in at most two neighbouring slices and two slices of the same
parity never share a point.

* Even slices (0, 2, 4, ...) are meshed independently, from no faces, and write the
  faces they own: centroid in their core, and hole patches that lie wholly in it.
* Odd slices start from the faces both even neighbours wrote in their range
  (``initial_faces``), so pivoting continues across both seams from a decided mesh,
  and write the new faces whose centroid lies in their core widened by
  ``BACK_WINDOW`` overlaps on both sides (gaps and holes the even slices left at the
  seam, which they could not close without the points beyond), patches whole.

Every written face was decided together with every written face it can touch, so the
union is edge-manifold and consistently oriented.

Normals. Given normals are used as they are. Estimated normals are computed per slice
in a first pass, every slice at once and independently of the others (PCA and
minimum-spanning-tree propagation within the slice, see :mod:`~hybrid_mesher.normals`);
the driver then turns each connected neighbourhood component ("piece") of each slice as
a whole so that the pieces of all slices agree on the points they share (a maximum
spanning forest over the pieces, whose edges are the seams), and each group of pieces so joined faces up at its top, which is the
rule the in-core run applies to a whole piece. Odd slices take their even neighbours'
normals exactly where those wrote faces (behind the odd core and at the vertices of the
initial faces), so pivoting continues from those faces with the normals they were made
with, and orient the rest of their points again from those rows, along their own
spanning forest (under the ``up`` rule the normals it prescribes keep their sign too):
on scans the propagated orientation differs between two slices in places within a piece
(a wall reached from the ground through another edge), and a sign change where the
neighbour's decided rows end would leave a crack across the wall there.
"""

from __future__ import annotations

import importlib
from typing import Any

#: where each public name lives: a module is loaded when one of its names is first asked
#: for, so that deciding whether to slice (:func:`needs_streaming`, in ``plan``) does not
#: load the slice tasks and, with them, numba and scipy
_HOME = {
    "Bounds": "bounds", "scan_bounds": "bounds",
    "ProgressCallback": "driver", "StreamStats": "driver", "mesh_file_streaming": "driver", "slice_graph": "driver",
    "ProcessSliceExecutor": "executors", "SliceExecutor": "executors",
    "BASELINE_BYTES": "plan", "BYTES_PER_POINT": "plan", "MIN_CORE_OVERLAPS": "plan", "OVERLAP_DIAMETERS": "plan",
    "WORKER_BASELINE_BYTES": "plan", "SlicePlan": "plan", "default_memory_limit": "plan", "needs_streaming": "plan",
    "plan_run": "plan", "plan_slices_from_histogram": "plan",
    "estimate_spacing_streaming": "sampling",
    "BACK_WINDOW": "tasks", "SliceMesh": "tasks", "mesh_slice": "tasks",
    "bucket_points": "workspace", "load_slice": "workspace", "slice_workspace": "workspace",
}
_MODULES = ("bounds", "driver", "executors", "orientation", "plan", "sampling", "scheduler", "tasks", "workspace")


def __getattr__(name: str) -> Any:
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    globals()[name] = value  # (looked up once)
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "BACK_WINDOW",
    "BASELINE_BYTES",
    "BYTES_PER_POINT",
    "Bounds",
    "MIN_CORE_OVERLAPS",
    "OVERLAP_DIAMETERS",
    "ProcessSliceExecutor",
    "ProgressCallback",
    "SliceExecutor",
    "SliceMesh",
    "SlicePlan",
    "StreamStats",
    "WORKER_BASELINE_BYTES",
    "bucket_points",
    "default_memory_limit",
    "estimate_spacing_streaming",
    "load_slice",
    "mesh_file_streaming",
    "mesh_slice",
    "needs_streaming",
    "plan_run",
    "plan_slices_from_histogram",
    "scan_bounds",
    "slice_graph",
    "slice_workspace",
]
