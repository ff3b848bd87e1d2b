"""Exception hierarchy: every error the library raises on purpose derives from HybridMesherError."""

from __future__ import annotations

__all__ = [
    "HybridMesherError",
    "InputError",
    "ConfigError",
    "ReconstructionError",
    "OutputError",
]


class HybridMesherError(Exception):
    """Root of all errors raised by hybrid_mesher on purpose."""


class InputError(HybridMesherError, ValueError):
    """The input file or array cannot be used (missing, malformed, too few points).

    The message is one line and names the file (when there is one) and the problem.
    """


class ConfigError(HybridMesherError, ValueError):
    """An option has an invalid value or options contradict each other."""


class ReconstructionError(HybridMesherError, RuntimeError):
    """Meshing could not complete on valid input."""


class OutputError(HybridMesherError, OSError):
    """The output file cannot be written (unwritable folder, full disk, same path as input)."""
