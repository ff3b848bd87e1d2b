"""Exception hierarchy: every error the library raises on purpose derives from HybridMesherError."""

from __future__ import annotations

import os
import stat

__all__ = [
    "HybridMesherError",
    "InputError",
    "ConfigError",
    "ReconstructionError",
    "OutputError",
    "read_error",
    "check_regular_input",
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


def check_regular_input(name: str) -> None:
    """Refuse an input that exists but is not a regular file or a directory (a FIFO,
    whose opening would wait for a writer, a device such as ``/dev/zero``, a socket):
    :class:`InputError` ``NAME: not a regular file``. Other problems are left to opening it."""
    try:
        mode = os.stat(name).st_mode
    except (OSError, ValueError):
        return
    if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
        raise InputError(f"{name}: not a regular file")
