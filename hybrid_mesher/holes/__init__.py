"""Delaunay hole filling: close small boundary loops of a ball-pivoting mesh with planar patches.

A *hole* is a closed boundary loop: a cycle of boundary half-edges (edges used by a single
face), walked so that the hole lies on the right of every edge
(:func:`hybrid_mesher.topology.boundary_walk`). Loops with at most ``max_hole_edges``
boundary edges are closed:

1. the loop is projected on its best-fit plane (PCA of its vertices, oriented by the faces
   around it) together with the unreached points lying in the hole, and triangulated with
   :class:`scipy.spatial.Delaunay`; the triangles inside the polygon form the patch when
   every loop edge is one of their edges;
2. otherwise a minimum-area dynamic-programming triangulation of the loop polygon is used,
   which never needs a projection and never uses a diagonal the mesh already has.

A patch is accepted only when it is an oriented disk whose border is exactly the loop
(traversed against the existing faces), none of its interior edges exists in the mesh, all its
triangles face the side of the loop's average face normal and none folds back onto the face
across a loop edge. So filling never creates non-manifold edges, duplicate faces or orientation
conflicts; a loop that admits no such patch stays open. Outer rims of open surfaces are left
alone by the normal test (a patch over them would face the wrong way).

Surface lying inside a hole (a fragment the ball left, possibly hanging on the loop by one
vertex) is not covered: its outer rim becomes an inner border of the Delaunay patch, which joins
the fragment to the surrounding surface. A hole with surface only partly inside stays open.

``max_hole_edges`` counts boundary edges (about the hole's perimeter in point spacings); the
command line default is ``Settings.max_hole``.

The modules, in the order a call runs through them: :mod:`.fill` (the entry point and the
output), :mod:`.rounds` (one round over all small loops), :mod:`.patch` (one loop),
:mod:`.planar` (polygon tests and the compiled triangulations), :mod:`.flaps` and
:mod:`.rings` (second chances for loops left open), :mod:`.state` (what those share).
"""

from .fill import HoleFillResult, boundary_cycles, fill_holes

__all__ = ["HoleFillResult", "fill_holes", "boundary_cycles"]
