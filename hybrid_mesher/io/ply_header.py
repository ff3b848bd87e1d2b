"""The one PLY header reader, shared by the in-memory reader (:mod:`~hybrid_mesher.io.ply_reader`)
and the chunked one (:mod:`~hybrid_mesher.io.chunked`).

It reads the header line by line (LF, CR or CRLF endings, as the file's first line has
them) and leaves the stream at the first data byte, whatever follows; the elements and
properties it describes are :mod:`plyfile`'s public classes. Its messages follow
plyfile's own header parser (``line N: PROBLEM``), so a file is refused in the same words
by every path.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import BinaryIO

import plyfile

from ..errors import InputError

__all__ = ["HEADER_LIMIT", "PlyHeader", "check_header_size", "read_header", "vertex_element"]

logger = logging.getLogger(__name__)

#: bytes a header may take: real ones take a few hundred; a file of megabytes of
#: "header" is no PLY file
HEADER_LIMIT = 256 * 1024

#: byte order of each format (ASCII rows are parsed into native types)
BYTE_ORDERS = {"ascii": "=", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class PlyHeader:
    """A parsed PLY header.

    Attributes
    ----------
    format : {"ascii", "binary_little_endian", "binary_big_endian"}
    elements : list of plyfile.PlyElement
        In file order, without data.
    comments, obj_info : list of str
    data_offset : int
        Byte offset of the first data byte.
    """

    format: str = ""
    elements: list[plyfile.PlyElement] = field(default_factory=list)
    comments: list[str] = field(default_factory=list)
    obj_info: list[str] = field(default_factory=list)
    data_offset: int = 0

    @property
    def text(self) -> bool:
        """ASCII data."""
        return self.format == "ascii"

    @property
    def byte_order(self) -> str:
        """``"<"``, ``">"`` or ``"="`` (ASCII)."""
        return BYTE_ORDERS[self.format]

    def __getitem__(self, name: str) -> plyfile.PlyElement:
        for element in self.elements:
            if element.name == name:
                return element
        raise KeyError(name)


def check_header_size(name: str, stream: BinaryIO) -> None:
    """Refuse a header longer than :data:`HEADER_LIMIT` (no ``end_header`` line in it)
    before parsing it; ``stream`` is left at the start of the file."""
    stream.seek(0)
    head = stream.read(HEADER_LIMIT + len(b"end_header\n"))
    stream.seek(0)
    if len(head) > HEADER_LIMIT and b"end_header" not in head:
        raise InputError.of(name, f"malformed header: no end_header in the first {HEADER_LIMIT // 1024} KiB "
                            "(header size limit)")


class _HeaderError(Exception):
    """A header line that cannot be parsed (``line`` counts from 1, the ``ply`` line)."""

    def __init__(self, problem: str, line: int) -> None:
        super().__init__(f"line {line}: {problem}")


def _lines(stream: BinaryIO):
    """The header's lines after ``ply`` (bytes, without their end), up to ``end_header``;
    the stream is then at the first data byte."""
    stream.seek(3)
    nl = stream.read(1)
    pending = b""
    if nl == b"\r":
        c = stream.read(1)
        if c == b"\n":
            nl = b"\r\n"
        else:
            pending = c
    number = 1
    while True:
        number += 1
        buf = bytearray(pending)
        pending = b""
        while not buf.endswith(nl):
            c = stream.read(1)
            if not c:
                raise _HeaderError("early end-of-file", number)
            buf += c
        line = bytes(buf[: -len(nl)])
        yield number, line
        if line == b"end_header":
            return


class _Parser:
    """The header's grammar: what each keyword adds, and which keywords may follow."""

    def __init__(self) -> None:
        self.header = PlyHeader()
        self.pending: list[tuple[str, list, int, list[str]]] = []  # name, properties, count, comments
        self.allowed = ["format", "comment", "obj_info"]
        self.number = 1

    def error(self, problem: str = "parse error") -> None:
        raise _HeaderError(problem, self.number)

    def consume(self, number: int, raw: bytes) -> None:
        self.number = number
        if not raw:
            self.error("early end-of-file")  # (an empty line, as plyfile says of it)
        line = raw.decode("ascii").strip()  # (UnicodeDecodeError: the caller's)
        if line == "":
            return  # lines of blanks are passed over, as other tools do
        keyword = line.split(None, 1)[0]
        if keyword not in self.allowed:
            self.error("expected one of {%s}" % ", ".join(self.allowed))
        getattr(self, "parse_" + keyword)(line[len(keyword) + 1:])

    def parse_format(self, data: str) -> None:
        fields = data.split()
        if len(fields) != 2:
            self.error('expected "format {format} 1.0"')
        if fields[0] not in BYTE_ORDERS:
            self.error(f"don't understand format {fields[0]!r}")
        if fields[1] != "1.0":
            self.error("expected version '1.0'")
        self.header.format = fields[0]
        self.allowed = ["element", "comment", "obj_info", "end_header"]

    def parse_comment(self, data: str) -> None:
        (self.pending[-1][3] if self.pending else self.header.comments).append(data)

    def parse_obj_info(self, data: str) -> None:
        self.header.obj_info.append(data)

    def parse_element(self, data: str) -> None:
        fields = data.split()
        if len(fields) != 2:
            self.error('expected "element {name} {count}"')
        try:
            count = int(fields[1])
        except ValueError:
            self.error("expected integer count")
        self.pending.append((fields[0], [], count, []))
        self.allowed = ["element", "comment", "property", "end_header"]

    def parse_property(self, data: str) -> None:
        fields = data.split()
        if len(fields) < 2:
            self.error("bad 'property' line")
        try:
            if fields[0] == "list":
                if len(fields) != 4:
                    self.error('expected "property list {len_type} {val_type} {name}"')
                prop = plyfile.PlyListProperty(fields[3], fields[1], fields[2])
            else:
                if len(fields) != 2:
                    self.error('expected "property {type} {name}"')
                prop = plyfile.PlyProperty(fields[1], fields[0])
        except ValueError as e:
            self.error(str(e))
        self.pending[-1][1].append(prop)

    def parse_end_header(self, data: str) -> None:
        if data:
            self.error("unexpected data after 'end_header'")
        self.allowed = []


def read_header(name: str, stream: BinaryIO) -> PlyHeader:
    """Parse the header of the PLY file open as ``stream`` (binary), leaving the stream at
    the first data byte.

    Parameters
    ----------
    name : str
        The file, for messages.
    stream : binary file object, seekable

    Returns
    -------
    PlyHeader

    Raises
    ------
    InputError
        ``NAME: not a PLY file`` or ``NAME: malformed header: PROBLEM`` (with ``path``
        and ``problem`` fields).
    """
    stream.seek(0)
    head = stream.read(4)
    if head[:3] != b"ply" or head[3:4] not in (b"\n", b"\r"):
        raise InputError.of(name, "not a PLY file")
    check_header_size(name, stream)
    parser = _Parser()
    try:
        for number, line in _lines(stream):
            parser.consume(number, line)
        if parser.allowed:
            parser.number += 1
            parser.error("early end-of-file")
        header = parser.header
        header.elements = [plyfile.PlyElement(n, props, count, comments) for n, props, count, comments in parser.pending]
        if len({e.name for e in header.elements}) != len(header.elements):
            raise ValueError("two elements with same name")
    except _HeaderError as e:
        raise InputError.of(name, f"malformed header: {e}") from None
    except UnicodeDecodeError:
        raise InputError.of(name, "malformed header: non-ASCII characters") from None
    except ValueError as e:  # e.g. two properties with the same name
        raise InputError.of(name, f"malformed header: {' '.join(str(e).split())}") from None
    header.data_offset = stream.tell()
    return header


def vertex_element(name: str, header: PlyHeader) -> plyfile.PlyElement:
    """The header's vertex element, with scalar ``x``, ``y``, ``z``.

    Raises
    ------
    InputError
        No vertex element, or a coordinate missing or list-typed (``element`` field: vertex).
    """
    names = [e.name for e in header.elements]
    if "vertex" not in names:
        raise InputError.of(name, "no vertex element")
    vertex = header["vertex"]
    props = {p.name: p for p in vertex.properties}
    for axis in ("x", "y", "z"):
        if axis not in props:
            raise InputError.of(name, f"vertex element has no {axis!r} property", element="vertex")
        if isinstance(props[axis], plyfile.PlyListProperty):
            raise InputError.of(name, f"vertex property {axis!r} is a list, expected a scalar", element="vertex")
    return vertex
