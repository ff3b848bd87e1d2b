"""Read LAS 1.0-1.4 and LAZ point clouds (laspy, with lazrs for LAZ) as PLY-style vertex rows.

laspy and lazrs are an optional extra (``pip install 'hybrid-mesher[las]'``); without
them a LAS/LAZ input fails with one line saying what to install.

The points become a structured vertex array like the PLY reader's, so they go through
the same meshing and writing code and their attributes reach the output vertices:

* ``x``, ``y``, ``z`` as float64, ``X * scale + offset`` from the header: the scaled
  integers of a projected (UTM, state plane) tile keep every digit; the reconstruction
  centres the coordinates itself before any geometry.
* every other dimension of the point format under laspy's name, which is the LAS
  specification's in lower case (``intensity``, ``return_number``,
  ``number_of_returns``, ``classification``, ``scan_angle_rank`` or ``scan_angle``,
  ``user_data``, ``point_source_id``, ``gps_time``, ``red``, ``green``, ``blue``,
  ``nir``, the flag bits, the waveform fields), in point format order, with the
  smallest PLY type that holds it (see :data:`STANDARD_TYPES`);
* extra-bytes dimensions under their own name (characters other than letters, digits
  and ``_`` become ``_``; a clash with a standard name gets the suffix ``_extra``),
  scaled ones as float64, arrays of ``k`` values as ``name_0 .. name_{k-1}``; 64-bit
  integers, which PLY cannot store, as float64.

:func:`read_las` reads a file whole (the in-core run); :class:`LasVertexSource` reads it
in chunks with laspy's chunk iterator (the streamed run), with the same rows.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import InputError, read_error
from .ply_reader import COORDINATE_LIMIT, PointCloud, point_arrays, sanitize_vertex

__all__ = ["LAS_SUFFIXES", "STANDARD_TYPES", "is_las", "read_las", "LasVertexSource", "las_vertex_dtype"]

logger = logging.getLogger(__name__)

LAS_SUFFIXES = (".las", ".laz")

#: what to install when laspy (or, for LAZ, lazrs) is missing
INSTALL_HINT = "pip install 'hybrid-mesher[las]'"

#: PLY types of the standard LAS dimensions (bit fields are uchar; the 64-bit waveform
#: offset is double, which holds it exactly below 2**53 bytes)
STANDARD_TYPES: dict[str, str] = {
    "intensity": "u2",
    "return_number": "u1",
    "number_of_returns": "u1",
    "synthetic": "u1",
    "key_point": "u1",
    "withheld": "u1",
    "overlap": "u1",
    "scanner_channel": "u1",
    "scan_direction_flag": "u1",
    "edge_of_flight_line": "u1",
    "classification": "u1",
    "user_data": "u1",
    "scan_angle_rank": "i1",
    "scan_angle": "i2",
    "point_source_id": "u2",
    "gps_time": "f8",
    "red": "u2",
    "green": "u2",
    "blue": "u2",
    "nir": "u2",
    "wavepacket_index": "u1",
    "wavepacket_offset": "f8",
    "wavepacket_size": "u4",
    "return_point_wave_location": "f4",
    "x_t": "f4",
    "y_t": "f4",
    "z_t": "f4",
}

_COORDS = ("X", "Y", "Z")
_PLY_KINDS = {"i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"}
_SIGNATURE = b"LASF"
#: bytes of the LAS 1.0-1.2 header, which every version starts with, and of the 1.4 header
_HEADER_MIN = 227
_HEADER_14 = 375
#: points per byte of LAZ data beyond which a header's point count is taken as corrupt (LAZ
#: holds a point in 2-10 bytes; even constant points need more than 1/1000 byte each)
_MAX_COMPRESSION = 1000


def is_las(path: str | os.PathLike) -> bool:
    """True when ``path`` names a LAS or LAZ file (by its suffix)."""
    return os.fspath(path).lower().endswith(LAS_SUFFIXES)


def _laspy(name: str) -> Any:
    try:
        import laspy
    except ImportError:
        raise InputError(f"{name}: reading LAS/LAZ needs laspy: {INSTALL_HINT}") from None
    return laspy


@dataclass(frozen=True)
class _Column:
    """One output property: its PLY name and type, and how to get it from a laspy record."""

    name: str
    dtype: np.dtype
    get: Callable[[Any], np.ndarray]


def _ply_name(raw: str, taken: set[str]) -> str:
    name = re.sub(r"[^A-Za-z0-9_]", "_", raw.strip()) or "extra"
    while name in taken:
        name += "_extra"
    taken.add(name)
    return name


def _columns(point_format: Any) -> list[_Column]:
    """The output properties of a laspy point format, coordinates first."""
    cols = [_Column(axis, np.dtype("f8"), (lambda r, a=axis: r[a])) for axis in ("x", "y", "z")]
    taken = {"x", "y", "z", "nx", "ny", "nz"}
    for dim in point_format.dimensions:
        if dim.name in _COORDS:
            continue
        if dim.is_standard:
            taken.add(dim.name)
            cols.append(_Column(dim.name, np.dtype(STANDARD_TYPES.get(dim.name, "f8")), (lambda r, n=dim.name: r[n])))
    for dim in point_format.dimensions:
        if dim.is_standard:
            continue
        scaled = getattr(dim, "scales", None) is not None or getattr(dim, "offsets", None) is not None
        base = np.dtype(dim.dtype) if dim.dtype is not None else np.dtype("f8")
        kind = f"{base.kind}{base.itemsize}"
        dt = np.dtype("f8") if scaled or kind not in _PLY_KINDS else base
        k = int(dim.num_elements or 1)
        if k == 1:
            cols.append(_Column(_ply_name(dim.name, taken), dt, (lambda r, n=dim.name: r[n])))
        else:
            for j in range(k):
                cols.append(_Column(_ply_name(f"{dim.name}_{j}", taken), dt, (lambda r, n=dim.name, j=j: r[n][:, j])))
    return cols


def las_vertex_dtype(point_format: Any) -> np.dtype:
    """The vertex dtype the rows of a laspy point format are read into (native byte order)."""
    return np.dtype([(c.name, c.dtype) for c in _columns(point_format)])


#: output bytes converted at a time: a block of the vertex rows and of the records they
#: come from stays in the CPU cache while every property is written into it, where
#: property after property over the whole arrays would stream them through memory each time
_BLOCK_BYTES = 512 * 1024


def _field_offset(view: Any, raw: np.ndarray, address: int) -> int | None:
    """The byte offset in a record of the values of ``view`` when ``view`` is one
    scalar field of the records ``raw``, which start at ``address`` (a strided view
    into them), else ``None``."""
    if not isinstance(view, np.ndarray) or view.ndim != 1 or len(view) != len(raw) or view.strides != (raw.itemsize,):
        return None
    offset = view.ctypes.data - address
    return offset if 0 <= offset <= raw.itemsize - view.itemsize else None


def _bytes_view(array: np.ndarray, offset: int, size: int) -> np.ndarray:
    """Bytes ``offset`` to ``offset + size`` of each row of the contiguous ``array``, one void value a row."""
    return np.ndarray((len(array),), dtype=np.dtype(f"V{size}"), buffer=array, offset=offset, strides=(array.itemsize,))


def _bit_table(record: Any, offset: int, columns: list[_Column], dtype: np.dtype) -> np.ndarray:
    """Rows of ``dtype`` holding the values laspy gives ``columns`` (bit fields of the
    record's byte at ``offset``) for each of that byte's 256 values."""
    import laspy

    raw = record.array
    probe = np.zeros(256, dtype=raw.dtype)
    probe.view(np.uint8).reshape(256, raw.itemsize)[:, offset] = np.arange(256, dtype=np.uint8)
    probe_record = laspy.ScaleAwarePointRecord(probe, record.point_format, record.scales, record.offsets)
    table = np.zeros(256, dtype=dtype)
    for c in columns:
        table[c.name] = np.asarray(c.get(probe_record))
    return table


def _to_vertex(record: Any, columns: list[_Column], dtype: np.dtype) -> np.ndarray:
    """The vertex rows of a laspy record, ``np.asarray(column.get(record))`` for each column.

    A property that is a field of the record of the same type is copied as bytes, and
    side-by-side runs of them (the same in the record and the output) as one; bit
    fields of one byte that are side by side in the output are looked up together in
    a 256-row table; the others (scaled coordinates, extra bytes of other types) are
    laspy's values. The rows are made block by block.
    """
    import laspy

    n = len(record)
    out = np.empty(n, dtype=dtype)
    if n == 0:
        return out
    raw = record.array
    by_byte = raw.flags.c_contiguous
    address = raw.ctypes.data
    # (kind, offset in the record, offset in the output, bytes, columns) of each run
    runs: list[list[Any]] = []
    for c in columns:
        view = c.get(record)
        kind, src = "value", None
        if by_byte and isinstance(view, np.ndarray) and view.dtype == c.dtype:
            src = _field_offset(view, raw, address)
            kind = "copy" if src is not None else kind
        elif by_byte and isinstance(view, laspy.point.dims.SubFieldView) and view.array.itemsize == 1:
            src = _field_offset(view.array, raw, address)
            kind = "bits" if src is not None else kind
        dst, size = dtype.fields[c.name][1], c.dtype.itemsize
        last = runs[-1] if runs else None
        if (
            last is not None and kind == last[0] != "value" and dst == last[2] + last[3]
            and src == (last[1] + last[3] if kind == "copy" else last[1])
        ):
            last[3] += size
            last[4].append(c)
        else:
            runs.append([kind, src, dst, size, [c], view])
    steps: list[tuple[np.ndarray, Callable[[slice], np.ndarray]]] = []
    for kind, src, dst, size, cols, view in runs:
        if kind == "copy":
            steps.append((_bytes_view(out, dst, size), _bytes_view(raw, src, size).__getitem__))
        elif kind == "bits":
            table = _bytes_view(_bit_table(record, src, cols, dtype), dst, size)
            byte = raw.view(np.uint8).reshape(n, raw.itemsize)[:, src]
            steps.append((_bytes_view(out, dst, size), (lambda rows, t=table, b=byte: t[b[rows]])))
        else:
            steps.append((out[cols[0].name], (lambda rows, v=view: np.asarray(v[rows]))))
    block = max(1, _BLOCK_BYTES // dtype.itemsize)
    with np.errstate(invalid="ignore", over="ignore"):  # absurd scales and offsets become NaN or Inf, then dropped
        for start in range(0, n, block):
            rows = slice(start, start + block)
            for target, values in steps:
                target[rows] = values(rows)
    return out


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _Opened:
    """A LAS/LAZ file opened with laspy, its header checked."""

    def __init__(self, path: str) -> None:
        self.name = path
        laspy = _laspy(path)
        try:
            if os.path.isdir(path):
                raise InputError(f"{path}: is a directory")
            size = os.path.getsize(path)
            if size == 0:
                raise InputError(f"{path}: file is empty")
            with open(path, "rb") as f:
                head = f.read(_HEADER_14)
        except OSError as e:
            raise read_error(path, e) from None
        if head[:4] != _SIGNATURE:
            raise InputError(f"{path}: not a LAS file (no LASF signature)")
        self.size = size
        self._check_record_counts(head)
        if len(head) >= _HEADER_MIN and head[104] & 0xC0:  # the point format's LAZ bits
            # before laspy.open, which makes lazrs read the chunk table
            self._check_chunk_table(int.from_bytes(head[96:100], "little"))
        try:
            reader = laspy.open(path)
        except laspy.errors.PointFormatNotSupported as e:
            raise InputError(f"{path}: unsupported LAS point format: {_one_line(e)}") from None
        except laspy.errors.FileVersionNotSupported as e:
            raise InputError(f"{path}: unsupported LAS version: {_one_line(e)}") from None
        except OSError as e:
            raise read_error(path, e) from None
        except MemoryError:
            raise InputError(f"{path}: malformed LAS header: sizes beyond memory") from None
        except Exception as e:  # laspy raises many types on a broken header (struct, ValueError, its own)
            raise InputError(f"{path}: malformed LAS header: {_one_line(e) or type(e).__name__}") from None
        self.reader = reader
        header = reader.header
        self.header = header
        self.compressed = bool(header.are_points_compressed)
        self.n_points = int(header.point_count)
        self.columns = _columns(header.point_format)
        self.dtype = np.dtype([(c.name, c.dtype) for c in self.columns])
        try:
            self._check(laspy)
        except BaseException:
            reader.close()
            raise
        # X * scale + offset of a 32-bit X: with a bound well inside the limit (every
        # real tile), no coordinate can be beyond it, nor NaN, and the pass over the
        # coordinates that looks for them is skipped
        bound = 2.0**31 * np.abs(np.asarray(header.scales, float)) + np.abs(np.asarray(header.offsets, float))
        self.in_range = bool(np.all(bound < COORDINATE_LIMIT / 2))

    def _check(self, laspy: Any) -> None:
        path, header = self.name, self.header
        if self.compressed and not laspy.LazBackend.detect_available():
            raise InputError(f"{path}: reading LAZ needs lazrs: {INSTALL_HINT}")
        if not (np.isfinite(header.scales).all() and np.isfinite(header.offsets).all()):
            raise InputError(f"{path}: malformed LAS header: scale or offset is not finite")
        if self.n_points < 0:
            raise InputError(f"{path}: malformed LAS header: negative point count {self.n_points}")
        record = int(header.point_format.size)
        start = int(header.offset_to_point_data)
        if not self.compressed:
            need = start + self.n_points * record
            if need > self.size:
                have = max(0, self.size - start) // record if record else 0
                raise InputError(
                    f"{path}: truncated data: the header declares {self.n_points:,} points, the file holds {have:,}"
                )
        elif self.n_points and start >= self.size:
            raise InputError(f"{path}: truncated data: the file ends before the point data")
        if self.compressed and self.n_points > _MAX_COMPRESSION * (self.size - start):
            # a corrupt count would otherwise have the whole declared size allocated first
            raise InputError(
                f"{path}: malformed LAS header: {self.n_points:,} points cannot be held in "
                f"{self.size - start:,} bytes of compressed data"
            )

    def _check_record_counts(self, head: bytes) -> None:
        """The header's (extended) variable length record counts must fit the file:
        laspy reads that many records before anything else, and a corrupt count of
        four billion would keep it reading for hours."""
        if len(head) < _HEADER_MIN:
            return  # laspy reports the short header
        counts = [("variable length records", int.from_bytes(head[100:104], "little"), 54)]
        if head[25] >= 4 and len(head) >= _HEADER_14:  # LAS 1.4: extended records
            counts.append(("extended variable length records", int.from_bytes(head[243:247], "little"), 60))
        for what, n, size in counts:
            if n * size > self.size:
                raise InputError(
                    f"{self.name}: malformed LAS header: {n:,} {what} cannot fit in {self.size:,} bytes"
                )

    def _check_chunk_table(self, start: int) -> None:
        """The chunk count of a LAZ chunk table must fit the file.

        lazrs allocates the table before reading it, and a corrupt count makes that
        allocation abort the whole process: it is checked here first. The table's
        position is the 8 bytes at the start of the point data (-1: the file's last 8
        bytes hold it), and the table starts with a version and the count, 4 bytes each.
        """
        try:
            with open(self.name, "rb") as f:
                f.seek(start)
                where = int.from_bytes(f.read(8), "little", signed=True)
                if where == -1 and self.size >= 8:
                    f.seek(self.size - 8)
                    where = int.from_bytes(f.read(8), "little", signed=True)
                if not start + 8 <= where <= self.size - 8:
                    return  # no table where it is said to be: lazrs reports that itself
                f.seek(where)
                table = f.read(8)
        except OSError as e:
            raise read_error(self.name, e) from None
        chunks = int.from_bytes(table[4:8], "little")
        # every chunk holds at least one byte of compressed data
        if chunks > where - start:
            raise InputError(
                f"{self.name}: corrupt LAZ data: the chunk table lists {chunks:,} chunks in "
                f"{where - start:,} bytes of points"
            )

    def close(self) -> None:
        self.reader.close()

    def fail(self, e: BaseException) -> InputError:
        """The one-line error for a failure while reading the points."""
        if isinstance(e, InputError):
            return e
        if isinstance(e, OSError) and not type(e).__module__.startswith("laspy"):
            return read_error(self.name, e)
        what = "corrupt LAZ data" if self.compressed else "malformed LAS data"
        if isinstance(e, MemoryError):
            return InputError(f"{self.name}: {what}: out of memory")
        return InputError(f"{self.name}: {what}: {_one_line(e) or type(e).__name__}")

    def chunks(self, chunk_points: int) -> Iterator[tuple[int, np.ndarray]]:
        """Vertex rows in order, ``chunk_points`` at a time (a fresh array each)."""
        start = 0
        try:
            for record in self.reader.chunk_iterator(chunk_points):
                if len(record) == 0:
                    break
                yield start, _to_vertex(record, self.columns, self.dtype)
                start += len(record)
        except InputError:
            raise
        except Exception as e:  # lazrs and laspy raise plain exceptions on corrupt data
            raise self.fail(e) from None
        if start != self.n_points:
            raise InputError(
                f"{self.name}: truncated data: the header declares {self.n_points:,} points, the file holds {start:,}"
            )

    def read_all(self) -> np.ndarray:
        """All vertex rows at once."""
        try:
            record = self.reader.read_points(self.n_points) if self.n_points else None
        except Exception as e:  # as in chunks()
            raise self.fail(e) from None
        if record is None:
            return np.empty(0, dtype=self.dtype)
        if len(record) != self.n_points:
            raise InputError(
                f"{self.name}: truncated data: the header declares {self.n_points:,} points, "
                f"the file holds {len(record):,}"
            )
        return _to_vertex(record, self.columns, self.dtype)


def _warn_out_of_range(name: str, n: int) -> None:
    logger.warning("%s: %d points with a coordinate beyond +-%.0e are treated as non-finite", name, n, COORDINATE_LIMIT)


def read_las(path: str | os.PathLike) -> PointCloud:
    """Read every point of a LAS or LAZ file.

    Parameters
    ----------
    path : str or path-like
        LAS 1.0-1.4 (point formats 0-10), or LAZ.

    Returns
    -------
    PointCloud
        ``vertex`` holds ``x, y, z`` float64 and every point attribute (see the module
        docstring); ``points`` (n, 3) float64 is a read-only view of it, ``normals`` is
        ``None``; ``format`` is ``"las"`` or ``"laz"``.

    Raises
    ------
    InputError
        One line naming the file: laspy (or lazrs for LAZ) missing, file missing or
        empty, not a LAS file, malformed header, unsupported version or point format,
        truncated or corrupt point data.
    """
    name = os.fspath(path)
    opened = _Opened(name)
    try:
        vertex = opened.read_all()
    finally:
        opened.close()
    out_of_range = 0 if opened.in_range else sanitize_vertex(vertex)
    if out_of_range:
        _warn_out_of_range(name, out_of_range)
    points, _ = point_arrays(vertex)
    fmt = "laz" if opened.compressed else "las"
    logger.info(
        "%s: read %d points (LAS %s point format %d; properties %s)", name, len(vertex), opened.header.version,
        opened.header.point_format.id, ", ".join(vertex.dtype.names),
    )
    return PointCloud(points=points, normals=None, vertex=vertex, path=name, format=fmt)


class LasVertexSource:
    """The points of a LAS/LAZ file as vertex rows, read chunk by chunk (laspy's chunk iterator).

    The same interface as :class:`~hybrid_mesher.io.chunked.PlyVertexSource`, so the
    streamed run reads either; each pass opens the file anew, and the rows are those
    :func:`read_las` returns.

    Attributes
    ----------
    path, name : str
    format : {"las", "laz"}
    n_vertices : int
        Points, as the header declares (checked against the data in every pass).
    vertex_dtype : numpy.dtype
    has_normals : bool
        Always False: LAS has no normals.
    property_names : list of str
    comments : list of str

    Raises
    ------
    InputError
        As :func:`read_las`, for what the header shows.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self.name = self.path
        opened = _Opened(self.path)
        opened.close()
        self.format = "laz" if opened.compressed else "las"
        self.n_vertices = opened.n_points
        self.vertex_dtype = opened.dtype
        self.has_normals = False
        self.property_names = list(opened.dtype.names)
        self.comments = [f"LAS {opened.header.version} point format {opened.header.point_format.id}"]
        self._warned_out_of_range = False

    def __repr__(self) -> str:
        return f"LasVertexSource({self.path!r}, format={self.format!r}, n_vertices={self.n_vertices})"

    def iter_chunks(self, chunk_points: int = 250_000, *, warn: bool = True) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, chunk)``: the rows in order, ``chunk_points`` at a time.

        As :meth:`~hybrid_mesher.io.chunked.PlyVertexSource.iter_chunks`: coordinates
        beyond ``COORDINATE_LIMIT`` become NaN, and their count is logged once when
        ``warn``.

        Raises
        ------
        InputError
            Corrupt or truncated point data, or the file cannot be read any more.
        """
        if chunk_points < 1:
            raise ValueError(f"chunk_points must be at least 1, got {chunk_points}")
        opened = _Opened(self.path)
        out_of_range = 0
        try:
            for start, chunk in opened.chunks(chunk_points):
                out_of_range += 0 if opened.in_range else sanitize_vertex(chunk)
                yield start, chunk
        finally:
            opened.close()
        if out_of_range and warn and not self._warned_out_of_range:
            self._warned_out_of_range = True
            _warn_out_of_range(self.name, out_of_range)
