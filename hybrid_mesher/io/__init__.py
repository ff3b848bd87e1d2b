"""Point clouds in (PLY; LAS/LAZ and E57 with the optional extras), PLY triangle meshes out."""

from __future__ import annotations

from .ply_reader import PointCloud, read_cloud
from .ply_writer import PlyMeshWriter, write_mesh

__all__ = ["PointCloud", "read_cloud", "PlyMeshWriter", "write_mesh"]
