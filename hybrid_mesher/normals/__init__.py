"""Normal estimation: PCA over k nearest neighbours, then a consistent orientation.

Orientation either faces a viewpoint (the scanner position) or is propagated over the
k-nearest-neighbour graph along its minimum spanning tree (Hoppe et al. 1992), so that
the sign only crosses between nearly parallel normals of neighbours that lie side by
side on the surface. Which way each connected piece of the graph then faces is a rule:

* ``"outward"``: the normals at its top face up, which is outwards for a closed surface;
* ``"up"``: the sensor side of an open scan seen from above (terrain, a forest plot, a
  range map in its scanner's frame): the normals that are clearly not horizontal are
  turned up outright, the orientation spreads from them over the steep parts (walls,
  trunks) along the spanning tree, and a piece they do not reach faces up on balance;
* ``"viewpoint"``: every normal faces a given scanner position.

``"auto"`` tells a closed surface from an open one by how much the propagated normals
face one way: over a closed surface they cancel out (the integral of the normal over a
closed surface is zero), over an open sheet they add up (to its projected area). Open
surfaces get ``"up"``, closed ones ``"outward"``.

The modules: :mod:`.neighbours` (neighbour table, PCA), :mod:`.signs` (orientation over the
neighbour graph, or towards a viewpoint), :mod:`.rules` (the rule and the entry points).
"""

from .neighbours import pca_normals
from .rules import (
    AUTO_SAMPLE, AREA_CAP_MEDIANS, HEIGHT_FIELD_RATIO, HEIGHT_FIELD_STEEP_SHARE, OPEN_BALANCE, ORIENT_RULES, STEEP_NZ,
    OrientedNormals, check_orient, choose_orientation, estimate_normals, estimate_oriented_normals, height_ratio,
    is_height_field, steep_share, surface_balance,
)
from .signs import UP_NZ, continue_orientation, join_signs, orient_normals_mst, orient_normals_towards, orient_normals_up

__all__ = [
    "ORIENT_RULES",
    "OrientedNormals",
    "pca_normals",
    "orient_normals_mst",
    "orient_normals_up",
    "orient_normals_towards",
    "continue_orientation",
    "join_signs",
    "surface_balance",
    "choose_orientation",
    "height_ratio",
    "steep_share",
    "is_height_field",
    "check_orient",
    "estimate_normals",
    "estimate_oriented_normals",
]
