"""Chunked reading of the vertex element of a PLY file, for the out-of-core path.

Only the header is parsed up front (with plyfile's header parser); vertex rows are
then read in fixed-size chunks, so memory stays bounded by the chunk size whatever
the file size. ``plyfile.PlyData.read`` is not used here because it reads every
element: with the default ``mmap='c'`` a binary vertex element is memory-mapped, but
a face element (variable-length lists) is read row by row into memory, and an ASCII
file is parsed whole.
"""

from __future__ import annotations

import io
import itertools
import logging
import os
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import plyfile

from ..errors import InputError, check_regular_input, read_error
from .ply_header import PlyHeader, read_header, vertex_element
from .ply_reader import COORDINATE_LIMIT, sanitize_vertex

__all__ = ["PlyVertexSource", "xyz", "DEFAULT_CHUNK_POINTS"]

logger = logging.getLogger(__name__)

#: default rows per chunk: a few MB of vertex data; larger chunks were no faster
#: when bucketing 10 million points, and cost proportionally more memory
DEFAULT_CHUNK_POINTS = 250_000

_NORMAL_NAMES = ("nx", "ny", "nz")


class _RowLayout:
    """Where the scalars of a binary row with list properties are.

    ``lists`` holds, for each list property in row order, the bytes from the end of the
    previous list (or the row's start) to its length, the length's ``struct`` format
    and the bytes of one value; ``tail`` the bytes after the last list. ``scalars``
    holds, for each scalar property, its offset in a row whose lists are all empty,
    the number of lists before it, its size and its offset in ``vertex_dtype``.
    """

    def __init__(self, lists: list[tuple[int, struct.Struct, int]], tail: int,
                 scalars: list[tuple[int, int, int, int]]) -> None:
        self.lists = lists
        self.tail = tail
        self.scalars = scalars


class _VaryingRows:
    """Binary vertex rows whose lists change length, read from a file's position on.

    Each row's list lengths give where the next row starts (one step a row, in Python);
    the scalars of a block of rows are then gathered from the bytes at once.
    """

    #: bytes read at a time (more when a row is longer)
    BLOCK_BYTES = 1 << 20

    def __init__(self, source: PlyVertexSource, f) -> None:
        self.source = source
        self.layout = source._layout
        self.f = f
        self.pending = b""  # bytes read past the last row returned

    def read(self, k: int, start: int) -> np.ndarray:
        """The next ``k`` rows (the ``start``-th row first) as ``vertex_dtype`` rows."""
        src, layout = self.source, self.layout
        out = np.empty(k, dtype=src.vertex_dtype)
        view = out.view(np.uint8).reshape(k, src.vertex_dtype.itemsize)
        done = 0
        while done < k:
            buf = self.pending + self.f.read(self.BLOCK_BYTES)
            starts, extra, end = self._rows(buf, k - done, start + done)
            m = len(starts)
            if m == 0:
                if len(buf) == len(self.pending):  # nothing more to read: the file ends inside a row
                    raise InputError(
                        f"{src.name}: truncated data: element 'vertex': row {start + done}: early end-of-file"
                    )
                self.pending = buf  # a row longer than the block: read on
                continue
            data = np.frombuffer(buf, dtype=np.uint8)
            for const, before, size, dst in layout.scalars:
                at = starts + const + (extra[:, before] if before else 0)
                view[done : done + m, dst : dst + size] = data[at[:, None] + np.arange(size)]
            self.pending = buf[end:]
            done += m
        return out

    def _rows(self, buf: bytes, k: int, first: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Up to ``k`` whole rows at the start of ``buf``: their starts, the bytes of
        their first ``j`` lists' values (column ``j``), and where the last one ends."""
        lists, tail = self.layout.lists, self.layout.tail
        size = len(buf)
        starts: list[int] = []
        extras: list[list[int]] = []
        pos = 0
        while len(starts) < k:
            at = pos
            values = [0]
            for skip, length, item in lists:
                at += skip
                if at + length.size > size:
                    break
                n = length.unpack_from(buf, at)[0]
                if n < 0:
                    raise InputError(
                        f"{self.source.name}: malformed data: element 'vertex': row {first + len(starts)}: "
                        "negative list length"
                    )
                at += length.size + n * item
                values.append(values[-1] + n * item)
            else:
                if at + tail <= size:
                    starts.append(pos)
                    extras.append(values)
                    pos = at + tail
                    continue
            break
        return (np.array(starts, dtype=np.int64), np.array(extras, dtype=np.int64).reshape(len(starts), len(lists) + 1),
                pos)


class PlyVertexSource:
    """The vertex element of a PLY file, read chunk by chunk.

    Parameters
    ----------
    path : str or os.PathLike
        PLY file in ASCII, binary little-endian or binary big-endian format.

    Attributes
    ----------
    path : pathlib.Path
    name : str
        The path as given, used in messages.
    format : {"ascii", "binary_little_endian", "binary_big_endian"}
    n_vertices : int
        Row count of the vertex element, as declared in the header.
    vertex_dtype : numpy.dtype
        Structured dtype of one vertex row as stored on disk (byte order of the file,
        packed fields); native byte order for ASCII files.
    has_normals : bool
        The vertex element has ``nx``, ``ny`` and ``nz`` properties.
    comments : list of str
        Header comments.

    Raises
    ------
    InputError
        The file cannot be opened, its header is malformed, it has no vertex element
        with ``x``, ``y``, ``z``, the vertex rows cannot be located (binary file whose
        vertex element follows an element with list properties), or, for binary files,
        the file is too short to hold the declared vertex rows.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.name = os.fspath(path)  # as given, for messages
        self._warned_out_of_range = False
        check_regular_input(self.name)
        try:
            with open(self.path, "rb") as f:
                file_size = os.fstat(f.fileno()).st_size
                if file_size == 0:
                    raise InputError(f"{self.name}: file is empty")
                header = read_header(self.name, f)
                header_end = f.tell()
        except OSError as e:
            raise read_error(self.name, e) from None

        vertex, vi, byte_order = self._read_vertex_header(header)
        self._data_offset = self._vertex_offset(header, vi, header_end, byte_order)
        # the rows as stored: list properties of the first row's length (rows of other
        # lengths are read one by one, see _iter_binary and _parse_ascii_block)
        self._lengths = self._first_lengths(vertex, byte_order) if self.list_properties else {}
        self._row_dtype = self._stored_dtype(vertex, byte_order, self._lengths)
        self._layout = self._row_layout(vertex, byte_order) if self.list_properties else None

        if not self._text:
            self._check_size(vertex, byte_order, file_size)
        logger.debug(
            "%s: %s, %d vertices, row %d bytes, data at byte %d",
            self.path, self.format, self.n_vertices, self.vertex_dtype.itemsize, self._data_offset,
        )

    def _read_vertex_header(self, header: PlyHeader) -> tuple:
        """The format, comments and vertex properties of the header; returns the vertex
        element, its position and the rows' byte order."""
        self.format = "ascii" if header.text else (
            "binary_little_endian" if header.byte_order == "<" else "binary_big_endian"
        )
        self.comments = list(header.comments)
        self._text = bool(header.text)
        byte_order = "=" if header.text else header.byte_order

        vertex = vertex_element(self.name, header)  # (read_cloud's checks: the same file gets the same words)
        vi = header.elements.index(vertex)
        #: list properties of the vertex element: read past (their lengths may change
        #: from row to row) but not part of ``vertex_dtype``, as in read_cloud
        self.list_properties = [p.name for p in vertex.properties if isinstance(p, plyfile.PlyListProperty)]
        prop_names = [p.name for p in vertex.properties]
        try:
            self.vertex_dtype = np.dtype(
                [(p.name, p.dtype(byte_order)) for p in vertex.properties if not isinstance(p, plyfile.PlyListProperty)]
            )
        except ValueError as e:
            raise InputError(f"{self.name}: malformed header: {e}") from None
        self.n_vertices = int(vertex.count)
        for e in header.elements:
            if e.count < 0:
                raise InputError(f"{self.name}: malformed header: element {e.name!r} has negative count {e.count}")
        self.has_normals = all(n in self.vertex_dtype.names for n in _NORMAL_NAMES)  # (scalars only)
        self.property_names = prop_names
        return vertex, vi, byte_order

    def _vertex_offset(self, header: PlyHeader, vi: int, header_end: int, byte_order: str) -> int:
        """Where the vertex rows start (sets the ASCII lines to skip)."""
        # Where the vertex rows start: binary needs byte offsets of fixed-size rows of
        # the preceding elements; ASCII skips one line per preceding row.
        self._skip_lines = 0
        offset = header_end
        for e in header.elements[:vi]:
            if self._text:
                self._skip_lines += int(e.count)
                continue
            lists = [p.name for p in e.properties if isinstance(p, plyfile.PlyListProperty)]
            if lists:
                # rows of one size (faces of one kind, as nearly always): their size is
                # that of the first row, checked over the whole element
                row = self._fixed_rows(e, offset, byte_order)
                if row is None:
                    raise InputError(
                        f"{self.name}: element 'vertex' follows element {e.name!r} with list "
                        f"property {lists[0]!r} of varying length; its position in a binary file is "
                        "unknown without reading that element"
                    )
                offset += int(e.count) * row.itemsize
                continue
            offset += int(e.count) * np.dtype([(p.name, p.dtype(byte_order)) for p in e.properties]).itemsize
        return offset

    def _check_size(self, vertex, byte_order: str, file_size: int) -> None:
        """A binary file must hold every declared vertex row."""
        # every row holds at least its scalars and list lengths (empty lists)
        shortest = self._stored_dtype(vertex, byte_order, {name: 0 for name in self.list_properties}).itemsize
        need = self.n_vertices * shortest
        have = max(file_size - self._data_offset, 0)
        if have < need:
            rows = have // shortest
            raise InputError(
                f"{self.name}: truncated data: element 'vertex': row {rows}: early end-of-file "
                f"({need - have} bytes missing)"
            )

    def _stored_dtype(self, element, byte_order: str, lengths: dict[str, int]) -> np.dtype:
        """One stored row of ``element`` with its lists of ``lengths`` (binary: packed,
        the list counts included; ASCII: one field per token)."""
        fields: list[tuple] = []
        try:
            for p in element.properties:
                if not isinstance(p, plyfile.PlyListProperty):
                    fields.append((p.name, p.dtype(byte_order)))
                    continue
                len_t, val_t = p.list_dtype(byte_order)
                fields.append((f"{p.name}\nlen", len_t))
                if self._text:
                    fields += [(f"{p.name}\n{i}", val_t) for i in range(lengths[p.name])]
                elif lengths[p.name]:
                    fields.append((p.name, val_t, (lengths[p.name],)))
            return np.dtype(fields)
        except ValueError as e:
            raise InputError(f"{self.name}: malformed header: {e}") from None

    def _first_lengths(self, element, byte_order: str) -> dict[str, int]:
        """The list lengths of the first row of ``element`` (stored at ``_data_offset``)."""
        lengths = {name: 0 for name in self.list_properties}
        if element.count == 0:
            return lengths
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            if self._text:
                text = io.TextIOWrapper(f, encoding="ascii", errors="replace", newline=None)
                rows = (line for line in text if not line.isspace())
                first = next(itertools.islice(rows, self._skip_lines, None), "")
                tokens = first.split()
                at = 0
                for p in element.properties:
                    if isinstance(p, plyfile.PlyListProperty):
                        try:
                            # (at most the row's tokens: a malformed first row, parsing it says why)
                            lengths[p.name] = min(max(0, int(tokens[at])), len(tokens))
                        except (IndexError, ValueError, OverflowError):
                            return lengths
                        at += 1 + lengths[p.name]
                    else:
                        at += 1
                return lengths
            lengths = self._binary_lengths(f, element, byte_order)
        if lengths is None:
            raise InputError(f"{self.name}: truncated data: element 'vertex': row 0: early end-of-file")
        return lengths

    def _list_types(self, prop, byte_order: str) -> tuple[np.dtype, np.dtype]:
        """The length and value types of a list property; the length must be an integer."""
        len_t, val_t = (np.dtype(t) for t in prop.list_dtype(byte_order))
        if len_t.kind not in "iu":
            raise InputError(f"{self.name}: malformed header: list property {prop.name!r} has a "
                             f"non-integer length type")
        return len_t, val_t

    def _binary_lengths(self, f, element, byte_order: str) -> dict[str, int] | None:
        """List lengths of the binary row at ``f``'s position; None if the file ends in it."""
        lengths = {}
        for p in element.properties:
            if isinstance(p, plyfile.PlyListProperty):
                len_t, val_t = self._list_types(p, byte_order)
                raw = f.read(len_t.itemsize)
                if len(raw) < len_t.itemsize:
                    return None
                lengths[p.name] = int(np.frombuffer(raw, len_t)[0])
                if lengths[p.name] < 0:
                    raise InputError(f"{self.name}: malformed data: element {element.name!r}: row 0: "
                                     f"property {p.name!r}: negative list length")
                f.seek(lengths[p.name] * val_t.itemsize, os.SEEK_CUR)
            else:
                f.seek(np.dtype(p.dtype(byte_order)).itemsize, os.SEEK_CUR)
        return lengths

    def _fixed_rows(self, element, offset: int, byte_order: str) -> np.dtype | None:
        """The stored row of a binary ``element`` with list properties at ``offset`` when
        every row has the first row's list lengths (read through once), else None."""
        if element.count == 0:
            return np.dtype([])
        with open(self.path, "rb") as f:
            f.seek(offset)
            lengths = self._binary_lengths(f, element, byte_order)
            if lengths is None:
                return None
            row = self._stored_dtype(element, byte_order, lengths)
            f.seek(offset)
            done = 0
            while done < element.count:
                k = min(DEFAULT_CHUNK_POINTS, element.count - done)
                rows = np.fromfile(f, dtype=row, count=k)
                if len(rows) < k:
                    return None
                for name, n in lengths.items():
                    if (rows[f"{name}\nlen"] != n).any():
                        return None
                done += k
        return row

    def _row_layout(self, element, byte_order: str) -> _RowLayout:
        """Where the scalars of a row are, given its list lengths (see :class:`_RowLayout`)."""
        lists: list[tuple[int, struct.Struct, int]] = []
        scalars: list[tuple[int, int, int, int]] = []
        fixed = 0  # bytes since the last list's values
        const = 0  # bytes of scalars and list lengths since the row's start
        for p in element.properties:
            if isinstance(p, plyfile.PlyListProperty):
                len_t, val_t = self._list_types(p, byte_order)
                code = {1: "b", 2: "h", 4: "i", 8: "q"}[len_t.itemsize]
                code = code if len_t.kind == "i" else code.upper()
                lists.append((fixed, struct.Struct((">" if len_t.str[0] == ">" else "<") + code), val_t.itemsize))
                fixed = 0
                const += len_t.itemsize
                continue
            size = np.dtype(p.dtype(byte_order)).itemsize
            scalars.append((const, len(lists), size, self.vertex_dtype.fields[p.name][1]))
            fixed += size
            const += size
        return _RowLayout(lists, fixed, scalars)

    def _first_change(self, rows: np.ndarray) -> int | None:
        """The first of fixed-size ``rows`` whose lists are not of the first row's lengths."""
        changed = None
        for name, n in self._lengths.items():
            bad = np.flatnonzero(rows[f"{name}\nlen"] != n)
            if len(bad) and (changed is None or bad[0] < changed):
                changed = int(bad[0])
        return changed

    def _scalars(self, rows: np.ndarray) -> np.ndarray:
        """The scalar properties of stored rows."""
        if not self.list_properties:
            return rows
        chunk = np.empty(len(rows), dtype=self.vertex_dtype)
        for name in self.vertex_dtype.names:
            chunk[name] = rows[name]
        return chunk

    def __repr__(self) -> str:
        return f"PlyVertexSource({str(self.path)!r}, format={self.format!r}, n_vertices={self.n_vertices})"

    def iter_chunks(
        self, chunk_points: int = DEFAULT_CHUNK_POINTS, *, warn: bool = True
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield the vertex rows in order, ``chunk_points`` at a time.

        Each call opens the file anew, so several passes may run one after another.

        Parameters
        ----------
        chunk_points : int
            Rows per chunk (the last chunk may be shorter).
        warn : bool
            Log the count of out-of-range coordinates (once per source); False when
            the caller has reported them already.

        Yields
        ------
        start : int
            Index of the chunk's first row in the vertex element.
        chunk : (k,) structured ndarray of dtype ``vertex_dtype``
            A fresh array (not a view of the file), ``1 <= k <= chunk_points``;
            floating-point coordinates beyond ``COORDINATE_LIMIT`` in magnitude are NaN
            (see :func:`~hybrid_mesher.io.ply_reader.sanitize_vertex`).

        Raises
        ------
        InputError
            The data ends early or, for ASCII, a row is malformed; the message names
            the file, the row and the property.
        """
        if chunk_points < 1:
            raise ValueError(f"chunk_points must be at least 1, got {chunk_points}")
        out_of_range = 0
        try:
            chunks = self._iter_ascii(chunk_points) if self._text else self._iter_binary(chunk_points)
            for start, chunk in chunks:
                # as in read_cloud: absurd coordinates are read as NaN, so every pass drops them
                out_of_range += sanitize_vertex(chunk)
                yield start, chunk
        except OSError as e:  # e.g. the file went away between two passes
            raise InputError(f"{self.name}: cannot read: {e.strerror or e}") from None
        if out_of_range and warn and not self._warned_out_of_range:
            self._warned_out_of_range = True
            logger.warning(
                "%s: %d points with a coordinate beyond +-%.0e are treated as non-finite", self.name, out_of_range,
                COORDINATE_LIMIT,
            )

    def _iter_binary(self, chunk_points: int) -> Iterator[tuple[int, np.ndarray]]:
        # Plain sequential reads rather than np.memmap: the resident set then holds one
        # chunk, not every page of the file touched so far.
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            start = 0
            varying: _VaryingRows | None = None
            while start < self.n_vertices:
                k = min(chunk_points, self.n_vertices - start)
                if varying is not None:
                    yield start, varying.read(k, start)
                    start += k
                    continue
                chunk = np.fromfile(f, dtype=self._row_dtype, count=k)
                # rows of the first row's list lengths, up to the first that differs: from
                # there on the rows are found one by one
                changed = self._first_change(chunk) if self.list_properties else None
                if changed is None and len(chunk) < k:  # the file shrank after the header check
                    raise InputError(
                        f"{self.name}: truncated data: element 'vertex': row {start + len(chunk)}: early end-of-file"
                    )
                if changed is None:
                    yield start, self._scalars(chunk)
                    start += k
                    continue
                f.seek(self._data_offset + (start + changed) * self._row_dtype.itemsize)
                varying = _VaryingRows(self, f)
                rest = varying.read(k - changed, start + changed)
                yield start, np.concatenate([self._scalars(chunk[:changed]), rest])
                start += k

    def _iter_ascii(self, chunk_points: int) -> Iterator[tuple[int, np.ndarray]]:
        with open(self.path, "rb") as raw:
            raw.seek(self._data_offset)
            # errors="replace" turns stray bytes into U+FFFD, which then fails number
            # parsing with a row number instead of a decode error without one.
            text = io.TextIOWrapper(raw, encoding="ascii", errors="replace", newline=None)
            # blank lines hold no row (as for the in-core reader)
            lines = (line for line in text if not line.isspace())
            for _ in itertools.islice(lines, self._skip_lines):
                pass
            start = 0
            while start < self.n_vertices:
                k = min(chunk_points, self.n_vertices - start)
                block = list(itertools.islice(lines, k))
                if len(block) < k:
                    # a bad row before the end (two rows on one line) is the problem, if any
                    if block:
                        self._parse_ascii_block(block, start)
                    raise InputError(
                        f"{self.name}: truncated data: element 'vertex': row {start + len(block)}: early end-of-file"
                    )
                yield start, self._parse_ascii_block(block, start)
                start += k

    def _parse_ascii_block(self, block: list[str], start: int) -> np.ndarray:
        try:
            chunk = np.loadtxt(block, dtype=self._row_dtype, comments=None, ndmin=1)
        except ValueError:
            chunk = None
        if chunk is not None and len(chunk) == len(block) and self.list_properties:
            changed = self._first_change(chunk)
            if changed is not None:
                chunk = None  # tokens that happen to fit the first row's lengths
        if chunk is None and self.list_properties:
            # lists of other lengths than the first row's: each row's scalar tokens,
            # found by its list lengths, parsed as rows of scalars
            scalar_rows = [self._ascii_scalars(line, start + r) for r, line in enumerate(block)]
            try:
                chunk = np.loadtxt(scalar_rows, dtype=self.vertex_dtype, comments=None, ndmin=1)
            except ValueError:
                chunk = None
            if chunk is not None and len(chunk) == len(block):
                return chunk
            raise InputError(self._diagnose_scalar_rows(block, scalar_rows, start))
        # loadtxt skips blank lines, so a short result means a row was empty
        if chunk is None or len(chunk) != len(block):
            raise InputError(self._diagnose_ascii(block, start))
        return self._scalars(chunk)

    def _ascii_scalars(self, line: str, row: int) -> str:
        """The scalar tokens of an ASCII row with list properties, as a line of their own."""
        tokens = line.split()
        picked: list[str] = []
        at = 0
        where = f"{self.name}: malformed data: element 'vertex': row {row}"
        if not line.endswith("\n"):  # the file ends inside this row: if it is short, it was cut
            where = where.replace(": malformed data: ", ": truncated data: ", 1)
        for name in self.property_names:
            if name not in self.list_properties:
                if at >= len(tokens):
                    raise InputError(f"{where}: property {name!r}: early end-of-line")
                picked.append(tokens[at])
                at += 1
                continue
            try:
                n = int(tokens[at])
            except IndexError:
                raise InputError(f"{where}: property {name!r}: early end-of-line") from None
            except ValueError:
                raise InputError(f"{where}: property {name!r}: malformed input {tokens[at]!r}") from None
            if n < 0:
                raise InputError(f"{where}: property {name!r}: negative list length")
            at += 1 + n
            if at > len(tokens):
                raise InputError(f"{where}: property {name!r}: early end-of-line")
        if at != len(tokens):
            raise InputError(f"{where.replace(': truncated data: ', ': malformed data: ', 1)}: expected end-of-line")
        return " ".join(picked)

    def _diagnose_scalar_rows(self, block: list[str], scalar_rows: list[str], start: int) -> str:
        """Message for the first row whose scalar tokens do not parse (error path only)."""
        for r, (line, scalars) in enumerate(zip(block, scalar_rows)):
            if "\ufffd" in line:
                return f"{self.name}: malformed data: non-ASCII bytes in ASCII data"
            for name, text in zip(self.vertex_dtype.names, scalars.split()):
                try:
                    self.vertex_dtype[name].type(text)
                except (ValueError, OverflowError):
                    return f"{self.name}: malformed data: element 'vertex': row {start + r}: property {name!r}: " \
                           f"malformed input {text!r}"
        return f"{self.name}: malformed data: element 'vertex': rows {start}-{start + len(block) - 1}: malformed input"

    def _diagnose_ascii(self, block: list[str], start: int) -> str:
        """Message for the first bad row of a block that failed to parse (error path only)."""
        props = self.property_names
        if self.list_properties:
            # rows with lists: find the first row that does not parse on its own
            for r, line in enumerate(block):
                if "\ufffd" in line:
                    return f"{self.name}: malformed data: non-ASCII bytes in ASCII data"
                try:
                    ok = len(np.loadtxt([line], dtype=self._row_dtype, comments=None, ndmin=1)) == 1
                except ValueError:
                    ok = False
                if not ok:
                    return f"{self.name}: malformed data: element 'vertex': row {start + r}: malformed input"
        for r, line in enumerate(block):
            if "\ufffd" in line:  # a byte that is not ASCII (see _iter_ascii), as read_cloud says
                return f"{self.name}: malformed data: non-ASCII bytes in ASCII data"
            fields = line.split()
            where = f"{self.name}: malformed data: element 'vertex': row {start + r}"
            if len(fields) < len(props):
                if not line.endswith("\n"):  # the file ends inside this row: cut short, as read_cloud says
                    where = where.replace(": malformed data: ", ": truncated data: ", 1)
                return f"{where}: property {props[len(fields)]!r}: early end-of-line"
            if len(fields) > len(props):
                return f"{where}: expected end-of-line"
            for name, text in zip(props, fields):
                if name not in self.vertex_dtype.names:
                    continue  # (a list: its tokens do not line up with the properties)
                try:
                    self.vertex_dtype[name].type(text)
                except (ValueError, OverflowError):
                    return f"{where}: property {name!r}: malformed input {text!r}"
        return f"{self.name}: malformed data: element 'vertex': rows {start}-{start + len(block) - 1}: malformed input"


def xyz(chunk: np.ndarray) -> np.ndarray:
    """Coordinates of a chunk of vertex rows.

    Parameters
    ----------
    chunk : (k,) structured ndarray with fields ``x``, ``y``, ``z``

    Returns
    -------
    (k, 3) float64
        C-contiguous, native byte order.
    """
    out = np.empty((len(chunk), 3), dtype=np.float64)
    out[:, 0] = chunk["x"]
    out[:, 1] = chunk["y"]
    out[:, 2] = chunk["z"]
    return out
