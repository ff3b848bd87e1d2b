"""Exception hierarchy: every error the library raises on purpose derives from HybridMesherError."""

from __future__ import annotations

__all__ = [
    "HybridMesherError",
    "InputError",
    "ConfigError",
    "ReconstructionError",
    "OutputError",
    "read_error",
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


def read_error(name: str, e: OSError) -> InputError:
    """The one-line :class:`InputError` for an input file that cannot be opened or read."""
    if isinstance(e, FileNotFoundError):
        problem = "no such file"
    elif isinstance(e, IsADirectoryError):
        problem = "is a directory"
    elif isinstance(e, PermissionError):
        problem = "permission denied"
    else:
        problem = f"cannot read: {e.strerror or e}"
    return InputError(f"{name}: {' '.join(problem.split())}")
