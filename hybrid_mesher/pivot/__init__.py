"""Ball pivoting: seed triangles, front propagation by pivoting, passes with growing balls.

The front propagation is inherently sequential (each triangle changes the front the next
pivot sees), so it runs as one compiled numba kernel per pass. Everything around it (the
spatial grid, capacities, statistics) is vectorized numpy.

Data structures inside the kernel
---------------------------------
* ``faces (F, 3) int32``: output triangles, counter-clockwise seen from the normal side.
* Edges ``ev (E, 2) int32``: the edge as directed in the first face that used it, with
  ``eopp (E,)`` that face's third vertex, ``eopp2 (E,)`` the second face's, and
  ``enf (E,)`` the number of faces (1 = front edge, 2 = interior, 0 = free slot). Each
  vertex keeps a singly linked list of its incident edges (``vhead (n,)`` and
  ``enext (E, 2)``), so finding an edge walks a handful of entries.
* A vertex with no front edge left is closed: no face is ever added at it again. An
  interior edge between two closed vertices is never looked at again either, so its slot
  is released and reused: the edge arrays hold about the front and its neighbourhood,
  not the whole mesh (a few per cent of its edges on a closed surface).
* A FIFO ring buffer of front edges to pivot; edge creation stamps, so that each pass
  revisits the front edges oldest first, whatever slots they took.

The modules: :mod:`.driver` (:func:`ball_pivot`, the passes), :mod:`.fronts` (a front's
arrays and one pass on it, in Python), :mod:`.passes` (the compiled pass and seed search),
:mod:`.ball` (the ball's pivot and the tests of a new face), :mod:`.edges` (the front's edge
lists), :mod:`.grid` (the spatial grid), :mod:`.order` (the cloud in cell order).
"""

from .driver import MAX_REGIONS, REGION_POINTS, PivotPass, PivotResult, ball_pivot, warm_up
from .passes import run_pass

__all__ = ["MAX_REGIONS", "REGION_POINTS", "PivotPass", "PivotResult", "ball_pivot", "run_pass", "warm_up"]
