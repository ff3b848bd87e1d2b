"""Exception hierarchy: every error the library raises on purpose derives from HybridMesherError."""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from string import Template

__all__ = [
    "HybridMesherError",
    "InputError",
    "ConfigError",
    "ReconstructionError",
    "OutputError",
    "OutputIsInputError",
    "literal",
    "read_error",
    "check_regular_input",
]


class HybridMesherError(Exception):
    """Root of all errors raised by hybrid_mesher on purpose.

    The message is one line; where they are known, its parts are fields too, so that
    no caller needs to read them out of the text.

    Attributes
    ----------
    path : str or None
        The file concerned (``None``: an error about arrays, or not recorded).
    problem : str
        What is wrong (the message less the file's name).
    element : str or None
        The PLY element concerned, when known.
    row : int or None
        Its row (0-based), when known.
    """

    def __init__(self, message: str = "", *, path: str | None = None, problem: str | None = None,
                 element: str | None = None, row: int | None = None) -> None:
        super().__init__(message)
        # (a subclass may have set its own fields first)
        for name, value in (("path", path), ("element", element), ("row", row), ("problem", problem)):
            if value is not None or not hasattr(self, name):
                setattr(self, name, value)
        if self.problem is None:
            self.problem = message

    #: the problem with ``$name`` where it names an option (see :meth:`naming`), or None
    template: str | None = None

    @classmethod
    def of(cls, path: str | os.PathLike, problem: str, *, element: str | None = None,
           row: int | None = None) -> HybridMesherError:
        """The error ``PATH: PROBLEM``, with its fields."""
        path = os.fspath(path)
        return cls(f"{path}: {problem}", path=path, problem=problem, element=element, row=row)

    @classmethod
    def naming(cls, template: str, path: str | os.PathLike | None = None) -> HybridMesherError:
        """An error whose problem names options: ``$name`` in ``template`` stands for the
        option ``name`` (a :class:`~hybrid_mesher.config.Settings` field or another
        keyword of the library), said so by the library and as its flag by the command
        line (:meth:`said_with`)."""
        problem = Template(template).safe_substitute(_AsNamed())
        e = cls(problem, problem=problem) if path is None else cls.of(path, problem)
        e.template = template
        return e

    def said_with(self, option_name: Callable[[str], str]) -> str:
        """The message with each option it names said as ``option_name(name)`` (the
        command line's flags, say); the message itself when it names none."""
        if self.template is None:
            return str(self)
        problem = Template(self.template).safe_substitute(_AsNamed(option_name))
        return problem if self.path is None else f"{self.path}: {problem}"

    def at(self, path: str | os.PathLike) -> HybridMesherError:
        """This error said of the file ``path`` the arrays came from (itself when it names a file)."""
        if self.path is not None:
            return self
        e = type(self).of(path, str(self), element=self.element, row=self.row)
        e.template = self.template
        return e

    def __reduce__(self):
        # (errors of a worker process travel pickled: the fields go with them)
        return _rebuild_error, (type(self), self.args, dict(self.__dict__))


class _AsNamed(dict):
    """``$name`` -> ``said(name)`` for every name (the name itself by default)."""

    def __init__(self, said: Callable[[str], str] | None = None) -> None:
        super().__init__()
        self.said = said or (lambda name: name)

    def __missing__(self, name: str) -> str:
        return self.said(name)


def literal(value: object) -> str:
    """``value`` as text to put in a :meth:`HybridMesherError.naming` template (a ``$`` in it
    stays a ``$``)."""
    return str(value).replace("$", "$$")


def _rebuild_error(cls: type, args: tuple, fields: dict) -> HybridMesherError:
    e = cls.__new__(cls, *args)
    Exception.__init__(e, *args)
    e.__dict__.update(fields)
    return e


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

    def __init__(self, message: str = "", **fields) -> None:
        HybridMesherError.__init__(self, message, **fields)

    def __str__(self) -> str:  # (OSError's own would show its errno fields)
        return HybridMesherError.__str__(self)


class OutputIsInputError(OutputError):
    """The output path names the input file."""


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
