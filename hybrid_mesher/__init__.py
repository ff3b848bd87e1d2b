"""hybrid_mesher: triangle meshes from 3D scan point clouds by ball pivoting with Delaunay hole filling."""

from __future__ import annotations

import logging

from .kernels import configure_cache

# before any kernel module is imported: numba picks a kernel's cache folder when it is defined
configure_cache()

from .config import Settings  # noqa: E402
from .errors import ConfigError, HybridMesherError, InputError, OutputError, ReconstructionError  # noqa: E402
from .core import ReconstructionResult, reconstruct  # noqa: E402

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
