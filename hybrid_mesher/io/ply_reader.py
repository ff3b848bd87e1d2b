"""Read the vertex element of a PLY file into a point cloud (ASCII and binary, both byte orders)."""

from __future__ import annotations

import io
import logging
import os
import warnings
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np
import plyfile
from numpy.lib.recfunctions import structured_to_unstructured

from ..errors import InputError, check_regular_input, read_error
from .ply_header import HEADER_LIMIT, PlyHeader, check_header_size, read_header, vertex_element

__all__ = [
    "PointCloud",
    "read_cloud",
    "point_arrays",
    "sanitize_vertex",
    "COORDINATE_PROPERTIES",
    "NORMAL_PROPERTIES",
    "COORDINATE_LIMIT",
    "HEADER_LIMIT",
    "check_header_size",
]

logger = logging.getLogger(__name__)

COORDINATE_PROPERTIES = ("x", "y", "z")
NORMAL_PROPERTIES = ("nx", "ny", "nz")

#: coordinates beyond +-this are read as NaN (and so dropped like NaN and Inf): no
#: scan has them, corrupt binary data often does, and the products of such values in
#: the geometry (squared distances, circumcentres) overflow double precision
COORDINATE_LIMIT = 1e30


@dataclass
class PointCloud:
    """Points read from a PLY file.

    ``points`` and ``normals`` are read-only and, when the file stores the three
    properties side by side as one floating type (as nearly all files do), views of
    ``vertex``: reading makes no second copy of the cloud. Copy them
    (``np.array(cloud.points, np.float64)``) to compute in double precision or to
    modify them.

    Attributes
    ----------
    points : (n, 3) float32 or float64, read-only
        Coordinates ``x, y, z``: float32 when all three are stored as float32, else
        float64; non-finite values are kept as read, values beyond
        ``COORDINATE_LIMIT`` in magnitude become NaN.
    normals : (n, 3) float32 or float64, read-only, or None
        ``nx, ny, nz`` (typed as ``points``) when the vertex element has all three,
        else ``None``.
    vertex : (n,) structured ndarray
        The whole vertex element in native byte order, scalar properties in file
        order, so that they can be carried over to the output.
    path : str
        The file the cloud was read from.
    format : str
        ``"ascii"``, ``"binary_little_endian"`` or ``"binary_big_endian"``.
    """

    points: np.ndarray
    normals: np.ndarray | None
    vertex: np.ndarray
    path: str
    format: str = "binary_little_endian"

    def __len__(self) -> int:
        return len(self.points)


def sanitize_vertex(vertex: np.ndarray) -> int:
    """Make the coordinates and normals of vertex rows safe to compute with, in place.

    Finite floating-point coordinates beyond ``COORDINATE_LIMIT`` in magnitude become
    NaN (so they are dropped like NaN and Inf), and signalling NaNs in coordinates and
    normals (which corrupt binary data contains) become quiet ones, so later casts
    raise no floating-point warnings.

    Parameters
    ----------
    vertex : (n,) structured ndarray
        With fields ``x``, ``y``, ``z`` and possibly ``nx``, ``ny``, ``nz``.

    Returns
    -------
    int
        Rows that had a coordinate beyond the limit.
    """
    names = vertex.dtype.names or ()
    bad = None
    with np.errstate(invalid="ignore"):
        for name in COORDINATE_PROPERTIES + NORMAL_PROPERTIES:
            if name not in names or vertex.dtype[name].kind != "f":
                continue  # PLY integers (at most 32 bits) are always in range
            column = vertex[name]
            nan = np.isnan(column)
            if nan.any():
                column[nan] = np.nan
            if name in COORDINATE_PROPERTIES:
                out = np.isfinite(column) & (np.abs(column) > COORDINATE_LIMIT)  # Inf is kept as Inf
                if out.any():
                    column[out] = np.nan
                    bad = out if bad is None else bad | out
    return 0 if bad is None else int(np.count_nonzero(bad))


def _columns(vertex: np.ndarray, names: tuple[str, str, str]) -> np.ndarray:
    """Three scalar properties as one read-only (n, 3) array, a view of ``vertex`` when possible."""
    # structured_to_unstructured returns a view for one dtype at evenly spaced offsets
    # (x, y, z side by side), else a copy in the fields' common type
    cols = structured_to_unstructured(vertex[list(names)], copy=False)
    if cols.dtype != np.float32 and cols.dtype != np.float64:
        cols = cols.astype(np.float64)  # integer or mixed-type properties
    # a write through a view would change ``vertex``, and so what is written out
    cols.flags.writeable = False
    return cols


def point_arrays(vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The coordinates and normals of vertex rows, without copying them where possible.

    Parameters
    ----------
    vertex : (n,) structured ndarray
        With scalar fields ``x``, ``y``, ``z`` and possibly ``nx``, ``ny``, ``nz``.

    Returns
    -------
    points : (n, 3) float32 or float64, read-only
        ``x, y, z``: float32 when all three are float32, else float64; a view of
        ``vertex`` when they are stored side by side as one floating type.
    normals : (n, 3) float32 or float64, read-only, or None
        ``nx, ny, nz`` in the same way, or ``None`` unless ``vertex`` has all three.
    """
    names = vertex.dtype.names or ()
    points = _columns(vertex, COORDINATE_PROPERTIES)
    normals = _columns(vertex, NORMAL_PROPERTIES) if all(n in names for n in NORMAL_PROPERTIES) else None
    return points, normals


def _fail(path: str, problem: str) -> InputError:
    # One line only: plyfile messages never contain newlines, but be safe.
    return InputError(f"{path}: {' '.join(problem.split())}")


def _open(path: str) -> BinaryIO:
    check_regular_input(path)
    try:
        if os.path.isdir(path):
            raise _fail(path, "is a directory")
        if os.path.getsize(path) == 0:
            raise _fail(path, "file is empty")
        return open(path, "rb")
    except OSError as e:
        raise read_error(path, e) from None


def _check_vertex_element(path: str, ply: PlyHeader) -> plyfile.PlyElement:
    vertex = vertex_element(path, ply)
    if vertex.count < 0:
        raise _fail(path, f"malformed header: element 'vertex' has negative count {vertex.count}")
    for p in vertex.properties:
        if p.name not in COORDINATE_PROPERTIES and isinstance(p, plyfile.PlyListProperty):
            logger.warning("%s: vertex list property '%s' is not carried over to the output", path, p.name)
    return vertex


class _EarlyEnd(plyfile.PlyElementParseError):
    """The file ends before the rows of an element do (found by this module; said as
    plyfile says it: ``element 'vertex': row 2: early end-of-file``)."""

    def __init__(self, element: plyfile.PlyElement, row: int) -> None:
        super().__init__("early end-of-file", element, row)


def _data_error(path: str, e: Exception) -> InputError:
    """The error of data that is there but cannot be read (see :func:`_truncated` for data
    that is missing)."""
    if isinstance(e, UnicodeDecodeError):
        return _fail(path, "malformed data: non-ASCII bytes in ASCII data")
    if isinstance(e, OverflowError):
        return _fail(path, f"malformed data: element 'vertex': value out of range ({e})")
    return _fail(path, f"malformed data: {e}")


def _truncated(e: Exception, stream: BinaryIO, ply: PlyHeader, elt: plyfile.PlyElement, start: int) -> bool:
    """Did reading fail because the file ends before the rows do (a file cut short)?

    Told from the file, not from the error's text: an error of plyfile's (reading ASCII
    rows, or binary rows with lists) names the row it failed at (``e.row``).

    Parameters
    ----------
    e : Exception
        What reading raised.
    stream : binary stream
        The file, where the failing read left it.
    ply, elt : PlyHeader, plyfile.PlyElement
        The header, and the vertex element (the one element read by plyfile in ASCII).
    start : int
        Offset of the vertex element's first row.
    """
    if isinstance(e, _EarlyEnd):
        return True
    if not isinstance(e, plyfile.PlyElementParseError) or e.row is None:
        return False
    if not ply.text:
        # (plyfile fails a binary row only on a short read: then nothing is left)
        return not stream.read(1)
    # Error path only: walking the rows again is fine.
    stream.seek(start)
    for _ in range(e.row):
        if not stream.readline():
            return True
    line = stream.readline()
    if not line:
        return True  # the file ends before the row
    if line.endswith(b"\n") or stream.read(1):
        return False  # a whole row, or not the last one
    return e.prop is not None and _runs_out(line.split(), elt, e.prop.name)


def _runs_out(tokens: list[bytes], elt: plyfile.PlyElement, name: str) -> bool:
    """Do the ASCII row's ``tokens`` end inside property ``name`` (all before it there and
    readable; what it needs missing, what it has readable)? Otherwise the row failed at
    ``name`` for a value that is there, but wrong."""
    i = 0
    for p in elt.properties:
        values = None  # (a list's values: its count token says how many)
        if isinstance(p, plyfile.PlyListProperty) and i < len(tokens):
            try:
                n = int(tokens[i])
            except ValueError:
                return False  # (a count that is not one: at this property or before it)
            values = tokens[i + 1 : i + 1 + n]
            need = 1 + max(n, 0)
        else:
            need = 1
        if p.name == name:
            if i + need <= len(tokens):
                return False
            if values:
                try:
                    np.loadtxt(values, dtype=p.list_dtype()[1], ndmin=1)  # (how plyfile reads them)
                except ValueError:
                    return False
            return True
        i += need
    return False


class _OneElement(io.RawIOBase):
    """The header of a PLY file of the element ``elt`` alone, then the bytes of ``stream``
    from where it stands: what :meth:`plyfile.PlyData.read` takes to read that element.

    Reads go to ``stream`` at the size asked, so a binary element read leaves ``stream``
    right after it. Closing this leaves ``stream`` open."""

    def __init__(self, elt: plyfile.PlyElement, stream: BinaryIO, ply: PlyHeader) -> None:
        super().__init__()
        fmt = "ascii" if ply.text else ("binary_big_endian" if ply.byte_order == ">" else "binary_little_endian")
        # (the element's comments stay out: they are not data)
        lines = ["ply", f"format {fmt} 1.0", f"element {elt.name} {elt.count}", *map(str, elt.properties),
                 "end_header", ""]
        self.head = memoryview("\n".join(lines).encode("ascii"))
        self.stream = stream

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        if len(self.head):
            k = min(len(b), len(self.head))
            b[:k] = self.head[:k]
            self.head = self.head[k:]
            return k
        return self.stream.readinto(b)


def _read_element_plyfile(elt: plyfile.PlyElement, stream: BinaryIO, ply: PlyHeader) -> np.ndarray:
    # (binary elements without list properties do not come here: they are read by
    # _read_binary_scalar, never memory-mapped)
    with _OneElement(elt, stream, ply) as one:
        return plyfile.PlyData.read(one, mmap=False)[elt.name].data


def _skip_element(elt: plyfile.PlyElement, stream: BinaryIO, ply: PlyHeader) -> None:
    if ply.text:
        # One row per line; read on the binary stream so its position stays exact.
        for k in range(elt.count):
            if not stream.readline():
                raise _EarlyEnd(elt, k)
    elif not _has_lists(elt):
        size = elt.dtype(ply.byte_order).itemsize
        _check_room(elt, stream, size)
        stream.seek(elt.count * size, os.SEEK_CUR)
    else:
        _read_element_plyfile(elt, stream, ply)


def _has_lists(elt: plyfile.PlyElement) -> bool:
    return any(isinstance(p, plyfile.PlyListProperty) for p in elt.properties)


#: rows of a binary element read at a time (a few MB): read, not memory-mapped
_READ_ROWS = 1 << 17


def _check_room(elt: plyfile.PlyElement, stream: BinaryIO, row_bytes: int) -> None:
    """Raise "early end-of-file" (:class:`_EarlyEnd`) when the file is too short for the element's
    rows, before anything is allocated for them (a header may promise any count)."""
    here = stream.tell()
    room = os.fstat(stream.fileno()).st_size - here
    if elt.count * row_bytes > room:
        raise _EarlyEnd(elt, max(room, 0) // max(row_bytes, 1))


def _read_binary_scalar(elt: plyfile.PlyElement, stream: BinaryIO, byte_order: str) -> np.ndarray:
    """A binary element without list properties, read block by block into native rows.

    Read rather than memory-mapped: a file cut short meanwhile (copied, or truncated by
    another process) then ends a read early, where a mapped page past the new end of the
    file would kill the process (SIGBUS)."""
    file_dtype = elt.dtype(byte_order)
    _check_room(elt, stream, file_dtype.itemsize)
    vertex = np.empty(elt.count, dtype=_native_scalar_dtype(elt))
    block = np.empty(min(elt.count, _READ_ROWS), dtype=file_dtype)
    done = 0
    while done < elt.count:
        rows = block[: min(len(block), elt.count - done)]
        want = rows.nbytes
        got = stream.readinto(memoryview(rows.view(np.uint8)))
        if got is None or got < want:
            raise _EarlyEnd(elt, done + (got or 0) // file_dtype.itemsize)
        for name in vertex.dtype.names:
            vertex[name][done : done + len(rows)] = rows[name]
        done += len(rows)
    return vertex


def _read_ascii_fast(elt: plyfile.PlyElement, stream: BinaryIO) -> np.ndarray | None:
    """Scalar-only ASCII element through numpy's C parser; ``None`` if it does not parse cleanly."""
    if any(isinstance(p, plyfile.PlyListProperty) for p in elt.properties):
        return None
    if elt.count == 0:
        return np.empty(0, dtype=elt.dtype())
    # errors="replace": the wrapper decodes ahead of the parser, and bytes after the
    # vertex rows (trailing garbage, a later element) must not fail a good element;
    # a replaced byte inside the rows fails parsing, and the exact reader says why
    text = io.TextIOWrapper(stream, "ascii", errors="replace")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": plyfile reports it better
            data = np.loadtxt(text, dtype=elt.dtype(), max_rows=elt.count, comments=None, ndmin=1)
    except (ValueError, OverflowError, UnicodeDecodeError, TypeError):
        return None
    finally:
        text.detach()
    return data if len(data) == elt.count else None


def _native_scalar_dtype(elt: plyfile.PlyElement) -> np.dtype:
    fields = [
        (p.name, np.dtype(p.dtype()).newbyteorder("="))
        for p in elt.properties
        if not isinstance(p, plyfile.PlyListProperty)
    ]
    return np.dtype(fields)


def read_cloud(path: str | os.PathLike) -> PointCloud:
    """Read the vertex element of a PLY file.

    Elements after the vertex element (usually faces) are not parsed.

    Parameters
    ----------
    path : str or path-like
        An ASCII or binary (either byte order) PLY file with a ``vertex`` element
        holding scalar ``x``, ``y``, ``z`` properties of any numeric type.

    Returns
    -------
    PointCloud
        The whole vertex element in native byte order, with ``points`` (n, 3) and,
        when the file has ``nx, ny, nz``, ``normals`` (n, 3): read-only, float32 when
        stored as float32, else float64, and views of the vertex element where the
        layout allows (see :func:`point_arrays`).

    Raises
    ------
    InputError
        One line naming the file and the problem: missing, empty, not PLY,
        malformed header, no vertex element, missing or list-typed coordinate,
        truncated or malformed data.
    """
    path = os.fspath(path)
    with _open(path) as stream:
        ply = read_header(path, stream)
        elt = _check_vertex_element(path, ply)
        start = stream.tell()
        try:
            for other in ply.elements:
                if other.name == "vertex":
                    break
                # Rare: elements before the vertex element have to be got past.
                _skip_element(other, stream, ply)
            start = stream.tell()
            if not ply.text and not _has_lists(elt):
                vertex = _read_binary_scalar(elt, stream, ply.byte_order)
            else:
                data = _read_ascii_fast(elt, stream) if ply.text else None
                if data is None:
                    stream.seek(start)
                    data = _read_element_plyfile(elt, stream, ply)
                # Drop list properties, use native byte order.
                vertex = np.empty(len(data), dtype=_native_scalar_dtype(elt))
                for name in vertex.dtype.names:
                    vertex[name] = data[name]
                del data
            out_of_range = sanitize_vertex(vertex)
        except (plyfile.PlyParseError, UnicodeDecodeError, ValueError, OverflowError) as e:
            if _truncated(e, stream, ply, elt, start):
                raise _fail(path, f"truncated data: {e}") from None
            raise _data_error(path, e) from None
        except OSError as e:
            raise read_error(path, e) from None

    if out_of_range:
        logger.warning(
            "%s: %d points with a coordinate beyond +-%.0e are treated as non-finite", path, out_of_range,
            COORDINATE_LIMIT,
        )
    points, normals = point_arrays(vertex)
    present = [n for n in NORMAL_PROPERTIES if n in vertex.dtype.names]
    if normals is None and present:
        logger.warning("%s: vertex element has %s but not all of nx, ny, nz; normals ignored", path, ", ".join(present))

    fmt = "ascii" if ply.text else ("binary_big_endian" if ply.byte_order == ">" else "binary_little_endian")
    logger.info("%s: read %d points (%s; properties %s)", path, len(points), fmt, ", ".join(vertex.dtype.names))
    return PointCloud(points=points, normals=normals, vertex=vertex, path=path, format=fmt)
