"""Incremental PLY mesh writer: vertices, then faces appended in chunks, face count patched on close."""

from __future__ import annotations

import logging
import os
import stat
import tempfile
from collections.abc import Iterable
from types import TracebackType

import numpy as np

from ..errors import OutputError

__all__ = [
    "PlyMeshWriter",
    "write_mesh",
    "output_target",
    "hold_lock",
    "is_abandoned",
    "remove_abandoned",
    "FACE_DTYPE",
    "FACE_COUNT_WIDTH",
]

logger = logging.getLogger(__name__)

#: PLY names of the scalar types we write, by numpy kind+size (the classic names,
#: which every reader knows, rather than the newer ``float32`` spellings).
_PLY_TYPE_NAMES = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}

#: printf formats that round-trip each type exactly in ASCII output
_ASCII_FORMATS = {"f4": "%.9g", "f8": "%.17g"}

#: one binary face record: ``property list uchar int vertex_indices``
FACE_DTYPE = np.dtype([("n", "u1"), ("vertex_indices", "<i4", (3,))])

#: digits reserved for the face count in the header; the count is right-aligned in
#: this many characters (spaces in front), so it can be patched in place on close
#: without moving the data. Whitespace between header tokens is accepted by plyfile,
#: rply (Open3D), vcglib (MeshLab) and trimesh alike.
FACE_COUNT_WIDTH = 10

_BUFFER_BYTES = 1 << 20

#: rows converted for output at a time: the temporaries stay small for any mesh size
_BLOCK_ROWS = 1 << 18


def output_target(path: str | os.PathLike) -> str:
    """The file that writing ``path`` replaces: ``path``, or the end of its symlinks.

    A write goes to a temporary file next to that target, renamed over it: a symbolic
    link is written through (and kept), and only a regular file or a new path is ever
    replaced.

    Raises
    ------
    OutputError
        ``path`` is empty, a directory, or an existing file that is not a regular one
        (a device, a FIFO, a socket); the message names ``path``.
    """
    path = os.fspath(path)
    if path == "":
        raise OutputError("'': output path is empty")
    target = os.path.realpath(path) if os.path.islink(path) else path
    try:
        mode = os.stat(target).st_mode
    except OSError:
        return target  # a new file (or a folder problem, reported when it is created)
    if stat.S_ISDIR(mode):
        raise OutputError(f"{path}: is a directory")
    if not stat.S_ISREG(mode):
        raise OutputError(f"{path}: not a regular file (refusing to replace it)")
    return target


#: a work file younger than this is never taken for abandoned (its run may be just
#: taking its lock)
_ABANDONED_AGE_S = 5.0


def hold_lock(fd: int) -> None:
    """Hold an exclusive advisory lock on the open file ``fd`` for as long as it is open.

    The system releases it when the process ends, however it ends (SIGKILL too): a
    work file whose lock can be taken belongs to no running process."""
    try:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except (ImportError, OSError):  # no advisory locks here: work files are then never cleaned
        pass


def is_abandoned(path: str | os.PathLike) -> bool:
    """True when the work file ``path`` is older than a few seconds and no process holds
    its lock (see :func:`hold_lock`): its run has ended without removing it."""
    try:
        import fcntl
        import time

        if time.time() - os.stat(path).st_mtime < _ABANDONED_AGE_S:
            return False
        fd = os.open(path, os.O_RDONLY)
    except (ImportError, OSError):
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def remove_abandoned(folder: str | os.PathLike, prefix: str, suffix: str = "") -> list[str]:
    """Remove the abandoned work files ``prefix*suffix`` in ``folder`` (see
    :func:`is_abandoned`; a folder counts by its ``lock`` file). Returns their names."""
    import shutil

    removed = []
    try:
        names = sorted(n for n in os.listdir(folder) if n.startswith(prefix) and n.endswith(suffix))
    except OSError:
        return removed
    for name in names:
        path = os.path.join(folder, name)
        is_dir = os.path.isdir(path) and not os.path.islink(path)
        if not is_abandoned(os.path.join(path, "lock") if is_dir else path):
            continue
        try:
            if is_dir:
                shutil.rmtree(path)
            else:
                os.unlink(path)
        except OSError as e:
            logger.warning("%s: cannot remove the work file of an ended run: %s", path, e.strerror or e)
            continue
        removed.append(name)
    if removed:
        logger.warning("%s: removed work files left by an ended run: %s", folder, ", ".join(removed))
    return removed


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _output_dtype(vertex_dtype: np.dtype) -> tuple[np.dtype, list[str], list[str]]:
    """Packed little-endian dtype, PLY type names and ASCII formats for the vertex properties."""
    vertex_dtype = np.dtype(vertex_dtype)
    if vertex_dtype.names is None or not vertex_dtype.names:
        raise TypeError("vertex_dtype must be a structured dtype with at least one field")
    fields, ply_types, formats = [], [], []
    for name in vertex_dtype.names:
        base = vertex_dtype.fields[name][0]
        if base.shape != ():
            raise TypeError(f"vertex property {name!r} is not a scalar (shape {base.shape})")
        key = f"{base.kind}{base.itemsize}"
        if key not in _PLY_TYPE_NAMES:
            raise TypeError(f"vertex property {name!r} has dtype {base}, which PLY cannot store")
        if not name or any(c.isspace() for c in name) or not name.isascii():
            raise ValueError(f"vertex property name {name!r} is not a valid PLY name")
        fields.append((name, np.dtype(key).newbyteorder("<")))
        ply_types.append(_PLY_TYPE_NAMES[key])
        formats.append(_ASCII_FORMATS.get(key, "%d"))
    return np.dtype(fields), ply_types, formats


class PlyMeshWriter:
    """Write a triangle mesh to a PLY file incrementally.

    The header is written first with a fixed-width face count placeholder; vertices
    (exactly ``n_vertices`` in total) and then faces are appended in any number of
    chunks; :meth:`close` patches the face count. Everything goes to a temporary file
    ``.<name>.XXXX.tmp`` in the output's folder, renamed to ``path`` only on a
    successful close, so an interrupted or failed run leaves ``path`` untouched.

    Parameters
    ----------
    path : str or path-like
        Final output file.
    vertex_dtype : numpy structured dtype
        Vertex properties, written in this order with the same names and sizes
        (PLY scalar types only: int8/16/32, uint8/16/32, float32/64).
    n_vertices : int
        Total number of vertices that will be written.
    ascii : bool
        Write ``format ascii 1.0`` instead of binary little-endian.
    comments : iterable of str
        Header comment lines.

    Raises
    ------
    OutputError
        The temporary file cannot be created (missing or unwritable folder); later
        calls raise it when writing fails (e.g. disk full).

    Examples
    --------
    >>> with PlyMeshWriter("out.ply", vertex.dtype, len(vertex)) as w:  # doctest: +SKIP
    ...     w.write_vertices(vertex)
    ...     for chunk in face_chunks:
    ...         w.write_faces(chunk)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        vertex_dtype: np.dtype,
        n_vertices: int,
        *,
        ascii: bool = False,
        comments: Iterable[str] = (),
    ) -> None:
        self.path = os.fspath(path)
        self.ascii = bool(ascii)
        self.n_vertices = int(n_vertices)
        if self.n_vertices < 0:
            raise ValueError(f"n_vertices must be 0 or more, got {n_vertices}")
        self._dtype, ply_types, self._formats = _output_dtype(vertex_dtype)
        comments = [str(c) for c in comments]
        for c in comments:
            if "\n" in c or "\r" in c or not c.isascii():
                raise ValueError(f"PLY comments must be one line of ASCII, got {c!r}")
        self.vertices_written = 0
        self.faces_written = 0
        self._closed = False
        self._file = None
        self._tmp_path: str | None = None
        self._target = self.path

        self._target = output_target(self.path)
        folder = os.path.dirname(os.path.abspath(self._target))
        if not os.path.isdir(folder):
            raise OutputError(f"{self.path}: output folder does not exist")
        prefix = f".{os.path.basename(self._target)}."
        # the temporary files of runs that were killed (nothing else removes them)
        remove_abandoned(folder, prefix, ".tmp")
        try:
            fd, self._tmp_path = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=folder)
        except OSError as e:
            raise self._error(e) from None
        hold_lock(fd)  # while it is open: a later run tells it from an abandoned one
        self._file = os.fdopen(fd, "wb", buffering=_BUFFER_BYTES)

        lines = ["ply", f"format {'ascii' if self.ascii else 'binary_little_endian'} 1.0"]
        lines += [f"comment {c}".rstrip() for c in comments]
        lines.append(f"element vertex {self.n_vertices}")
        lines += [f"property {t} {n}" for t, n in zip(ply_types, self._dtype.names)]
        head = ("\n".join(lines) + "\nelement face ").encode("ascii")
        self._count_offset = len(head)
        tail = "\nproperty list uchar int vertex_indices\nend_header\n".encode("ascii")
        self._write(head + self._count_field(0) + tail)

    # -- helpers -----------------------------------------------------------------

    @staticmethod
    def _count_field(count: int) -> bytes:
        field = f"{count:>{FACE_COUNT_WIDTH}d}"
        if len(field) > FACE_COUNT_WIDTH:
            raise ValueError(f"too many faces for the header field: {count}")
        return field.encode("ascii")

    def _error(self, e: OSError) -> OutputError:
        if isinstance(e, PermissionError):
            problem = "permission denied"
        else:
            problem = (e.strerror or str(e)).strip() or type(e).__name__
            problem = problem[0].lower() + problem[1:]
        return OutputError(f"{self.path}: cannot write: {problem}")

    def _write(self, data: bytes | np.ndarray) -> None:
        try:
            self._file.write(data)
        except OSError as e:
            self.abort()
            raise self._error(e) from None

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: PlyMeshWriter is closed")

    # -- public API --------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True after :meth:`close` or :meth:`abort`."""
        return self._closed

    def write_vertices(self, vertices: np.ndarray) -> None:
        """Append vertices.

        Parameters
        ----------
        vertices : (k,) structured ndarray
            Must have every field of ``vertex_dtype`` (extra fields are ignored);
            values are cast to the declared types.

        Raises
        ------
        ValueError
            Writer closed, faces already started, missing fields, or more than
            ``n_vertices`` vertices in total.
        """
        self._check_open()
        if self.faces_written:
            raise ValueError("vertices must all be written before the first face")
        vertices = np.asarray(vertices)
        if vertices.ndim != 1 or vertices.dtype.names is None:
            raise ValueError("vertices must be a one-dimensional structured array")
        missing = [n for n in self._dtype.names if n not in vertices.dtype.names]
        if missing:
            raise ValueError(f"vertices lack properties {', '.join(missing)}")
        if self.vertices_written + len(vertices) > self.n_vertices:
            raise ValueError(
                f"{self.vertices_written + len(vertices)} vertices written, header says {self.n_vertices}"
            )
        if len(vertices) == 0:
            return
        if not self.ascii and vertices.dtype == self._dtype and vertices.flags.c_contiguous:
            self._write(vertices.view(np.uint8))  # already the file's layout: no copy
        else:
            for start in range(0, len(vertices), _BLOCK_ROWS):
                block = vertices[start : start + _BLOCK_ROWS]
                # Field by field: structured astype matches fields by position, not by name.
                out = np.empty(len(block), dtype=self._dtype)
                for name in self._dtype.names:
                    out[name] = block[name]
                if self.ascii:
                    lines = "\n".join(" ".join(self._formats) % tuple(row) for row in out.tolist()) + "\n"
                    self._write(lines.encode("ascii"))
                else:
                    self._write(out.view(np.uint8))
        self.vertices_written += len(vertices)

    def write_faces(self, faces: np.ndarray) -> None:
        """Append triangles.

        Parameters
        ----------
        faces : (k, 3) int
            Vertex indices in ``[0, n_vertices)``.

        Raises
        ------
        ValueError
            Writer closed, not all vertices written yet, wrong shape or indices out of range.
        """
        self._check_open()
        if self.vertices_written != self.n_vertices:
            raise ValueError(
                f"all {self.n_vertices} vertices must be written before faces "
                f"({self.vertices_written} so far)"
            )
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and faces.dtype.kind not in "iu"):
            raise ValueError(f"faces must be a (k, 3) integer array, got shape {faces.shape} {faces.dtype}")
        if len(faces) == 0:
            return
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= self.n_vertices:
            raise ValueError(f"face indices must be in [0, {self.n_vertices}), got [{lo}, {hi}]")
        for start in range(0, len(faces), _BLOCK_ROWS):
            block = faces[start : start + _BLOCK_ROWS]
            if self.ascii:
                rows = np.column_stack([np.full(len(block), 3, dtype=np.int64), block.astype(np.int64)])
                text = "\n".join("%d %d %d %d" % tuple(r) for r in rows.tolist()) + "\n"
                self._write(text.encode("ascii"))
            else:
                rec = np.empty(len(block), dtype=FACE_DTYPE)
                rec["n"] = 3
                rec["vertex_indices"] = block
                self._write(rec.view(np.uint8))
        self.faces_written += len(faces)

    def flush(self) -> None:
        """Push what was written so far to the temporary file (so a long run shows progress on disk)."""
        self._check_open()
        try:
            self._file.flush()
        except OSError as e:
            raise self._error(e) from None

    def close(self) -> None:
        """Patch the face count, flush, and rename the temporary file to ``path``.

        Closing twice does nothing.

        Raises
        ------
        ValueError
            Fewer than ``n_vertices`` vertices were written (the output is discarded).
        OutputError
            Writing, flushing or renaming failed (the output is discarded).
        """
        if self._closed:
            return
        if self.vertices_written != self.n_vertices:
            self.abort()
            raise ValueError(
                f"{self.path}: {self.vertices_written} vertices written, header says {self.n_vertices}"
            )
        try:
            self._file.flush()
            self._file.seek(self._count_offset)
            self._file.write(self._count_field(self.faces_written))
            self._file.flush()
            os.fsync(self._file.fileno())
            if hasattr(os, "fchmod"):
                # mkstemp creates 0600; give the result the usual permissions.
                os.fchmod(self._file.fileno(), 0o666 & ~_current_umask())
            self._file.close()
            os.replace(self._tmp_path, self._target)
        except OSError as e:
            self.abort()
            raise self._error(e) from None
        self._closed = True
        logger.debug("%s: wrote %d vertices, %d faces", self.path, self.vertices_written, self.faces_written)

    def abort(self) -> None:
        """Discard the temporary file; ``path`` is left untouched. Safe to call twice."""
        self._closed = True
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
        if self._tmp_path is not None:
            try:
                os.unlink(self._tmp_path)
            except FileNotFoundError:
                pass
            except OSError as e:  # pragma: no cover - nothing more we can do
                logger.warning("%s: could not remove temporary file %s: %s", self.path, self._tmp_path, e)
            self._tmp_path = None

    def __del__(self) -> None:
        # Dropped without close(): never leave the temporary file behind.
        if not getattr(self, "_closed", True):
            self.abort()

    def __enter__(self) -> PlyMeshWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        if exc_type is None:
            self.close()
        else:
            # Any exception, KeyboardInterrupt included: no half-written output.
            self.abort()
        return False


def write_mesh(
    path: str | os.PathLike,
    vertex: np.ndarray,
    faces: np.ndarray,
    *,
    ascii: bool = False,
    comments: Iterable[str] = (),
) -> None:
    """Write a whole mesh at once.

    Parameters
    ----------
    path : str or path-like
    vertex : (n,) structured ndarray
        Vertex properties (PLY scalar types).
    faces : (m, 3) int
        Triangles as indices into ``vertex``.
    ascii : bool
        ASCII instead of binary little-endian.
    comments : iterable of str
        Header comment lines.

    Raises
    ------
    OutputError
        The file cannot be written.
    """
    with PlyMeshWriter(path, vertex.dtype, len(vertex), ascii=ascii, comments=comments) as w:
        w.write_vertices(vertex)
        w.write_faces(faces)
