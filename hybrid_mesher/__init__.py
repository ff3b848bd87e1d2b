"""hybrid_mesher: triangle meshes from 3D scan point clouds by ball pivoting with Delaunay hole filling."""

from __future__ import annotations

import logging

from .config import Settings
from .errors import ConfigError, HybridMesherError, InputError, OutputError, ReconstructionError
from .core import ReconstructionResult, reconstruct

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "reconstruct",
    "ReconstructionResult",
    "Settings",
    "HybridMesherError",
    "InputError",
    "ConfigError",
    "ReconstructionError",
    "OutputError",
]

logging.getLogger(__name__).addHandler(logging.NullHandler())
