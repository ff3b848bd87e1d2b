"""The slice workspace: a temporary folder holding every file of a streamed run's slices.

A run's slices exchange everything large (points, normals, faces) through files in one
folder, so that a task runs the same in the driver, in a worker process and on a
cluster's worker that sees the folder. This module owns those files: the slice files
the bucketing pass writes (one record per point and slice, see :func:`record_dtype`),
and the typed arrays the tasks save and load (:class:`Workspace`). Every array is
written under a temporary name and renamed into place, so a task that dies while
writing (and is run again, possibly elsewhere) never leaves half a file; every
problem with a workspace file is one :class:`WorkspaceError`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..core import first_occurrences
from ..errors import OutputError
from ..io.chunked import DEFAULT_CHUNK_POINTS, PlyVertexSource
from ..io.ply_writer import hold_lock, remove_abandoned
from .bounds import Bounds
from .plan import SlicePlan

__all__ = [
    "FACE_CHUNK",
    "FaceSpool",
    "Seam",
    "SliceData",
    "SliceFile",
    "Workspace",
    "WorkspaceError",
    "bucket_points",
    "check_free_space",
    "load_slice",
    "record_dtype",
    "slice_workspace",
]

logger = logging.getLogger(__name__)

#: faces read back (and appended to the output) at a time
FACE_CHUNK = 262_144
#: bytes of workspace and output per finite point besides the vertex row and slice record
#: (faces twice: the slices' and the output's)
FREE_SPACE_PER_POINT = 2 * 2 * 3 * 8


class WorkspaceError(OutputError):
    """A workspace file that cannot be read or written.

    Parameters
    ----------
    path : path
        The file (or folder).
    problem : str
        What went wrong (the system's words).
    writing : bool
        True when writing failed: the output cannot be written then
        (:meth:`for_output`).
    what : str or None
        What the file is, in the message ``PATH: cannot read|write WHAT: PROBLEM``;
        None for a file that could be read but does not hold what was written to it
        (the message is then ``PATH: PROBLEM``).
    """

    def __init__(self, path: str | os.PathLike[str], problem: str, *, writing: bool = False,
                 what: str | None = "slice workspace file") -> None:
        self.path, self.problem, self.writing, self.what = os.fspath(path), problem, writing, what
        action = "" if what is None else f"cannot {'write' if writing else 'read'} {what}: "
        super().__init__(f"{self.path}: {action}{problem}")

    def __reduce__(self) -> tuple[Callable[..., WorkspaceError], tuple[str, str, bool, str | None]]:
        # (errors of a task travel to the driver pickled)
        return _rebuild_workspace_error, (self.path, self.problem, self.writing, self.what)

    def for_output(self, output_path: str | os.PathLike[str]) -> OutputError:
        """The run's error: a workspace file that cannot be written means the output
        cannot be, said of the output (the workspace is an implementation detail);
        one that cannot be read as it is."""
        if not self.writing:
            return self
        problem = self.problem[:1].lower() + self.problem[1:]
        return OutputError(f"{os.fspath(output_path)}: cannot write: {problem}")


def _rebuild_workspace_error(path: str, problem: str, writing: bool, what: str | None) -> WorkspaceError:
    return WorkspaceError(path, problem, writing=writing, what=what)


def record_dtype(has_normals: bool) -> np.dtype:
    """Dtype of one point record in a slice file (packed, little-endian).

    Fields: ``index`` int64 (row in the input's vertex element), ``xyz`` 3 float64,
    ``normal`` 3 float32 (only when the input has normals), ``core`` uint8 (1 when the
    slice's core owns the point, 0 for an overlap copy).
    """
    fields: list[tuple] = [("index", "<i8"), ("xyz", "<f8", (3,))]
    if has_normals:
        fields.append(("normal", "<f4", (3,)))
    fields.append(("core", "u1"))
    return np.dtype(fields)


@dataclass(frozen=True)
class SliceFile:
    """One slice's bucket on disk.

    Attributes
    ----------
    index : int
        Slice index in the plan.
    path : pathlib.Path
    n_points : int
        Records in the file (core points plus overlap copies).
    n_core : int
        Records owned by this slice's core.
    has_normals : bool
    """

    index: int
    path: Path
    n_points: int
    n_core: int
    has_normals: bool


class SliceData(NamedTuple):
    """Points of one slice, in increasing order of ``global_index``.

    Attributes
    ----------
    global_index : (k,) int64
        Row of each point in the input's vertex element.
    points : (k, 3) float64
    normals : (k, 3) float32 or None
    in_core : (k,) bool
        True for points this slice owns, False for overlap copies owned by a neighbour.
    """

    global_index: np.ndarray
    points: np.ndarray
    normals: np.ndarray | None
    in_core: np.ndarray


@contextlib.contextmanager
def slice_workspace(parent: str | os.PathLike[str] | None = None) -> Iterator[Path]:
    """A temporary folder for slice files, removed on exit, error or KeyboardInterrupt.

    Folders of earlier runs that ended without removing theirs (killed) are removed
    first: a live run holds a lock on its folder's ``lock`` file.

    Parameters
    ----------
    parent : path, optional
        Folder to create it in (e.g. the output's folder, to stay on the same disk);
        the system temp folder when ``None``.

    Yields
    ------
    pathlib.Path
    """
    prefix = ".hybrid_mesher-slices-"
    # workspaces of runs that were killed (SIGKILL, power loss) are removed by the next one
    remove_abandoned(parent if parent is not None else tempfile.gettempdir(), prefix)
    with tempfile.TemporaryDirectory(prefix=prefix, dir=parent) as d:
        # locked while this run lives, so that a later run tells it from an abandoned one
        fd = os.open(os.path.join(d, "lock"), os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            hold_lock(fd)
            yield Path(d)
        finally:
            os.close(fd)


def bucket_points(
    source: PlyVertexSource,
    plan: SlicePlan,
    tmpdir: str | os.PathLike[str],
    chunk_points: int = DEFAULT_CHUNK_POINTS,
) -> list[SliceFile]:
    """One streaming pass writing every finite point to the file of each slice that holds it.

    Parameters
    ----------
    source : PlyVertexSource
    plan : SlicePlan
    tmpdir : path
        Existing folder for the slice files (see :func:`slice_workspace`).
    chunk_points : int
        Rows read at a time; memory is about ``chunk_points`` times a record size
        times the average number of slices a point belongs to.

    Returns
    -------
    list of SliceFile
        One per slice, in slice order; records in each file are in input order.

    Raises
    ------
    InputError
        The file is malformed or truncated.
    WorkspaceError
        A slice file cannot be written (full disk, unwritable folder).
    """
    tmpdir = Path(tmpdir)
    paths = [tmpdir / f"slice_{i:05d}.bin" for i in range(plan.n_slices)]
    try:
        for p in paths:
            p.write_bytes(b"")  # truncate leftovers; every slice gets a file, even if empty
        return _bucket(source, plan, paths, chunk_points)
    except OSError as e:
        raise WorkspaceError(e.filename or tmpdir, e.strerror or str(e), writing=True, what="slice file") from None


def _bucket(source: PlyVertexSource, plan: SlicePlan, paths: list[Path], chunk_points: int) -> list[SliceFile]:
    s = plan.n_slices
    dt = record_dtype(source.has_normals)
    n_records = np.zeros(s, dtype=np.int64)
    n_core = np.zeros(s, dtype=np.int64)
    slice_dtype = np.uint16 if s <= np.iinfo(np.uint16).max else np.int64  # uint16 sorts by radix
    axis_name = "xyz"[plan.axis]
    # Temporaries are kept to a few bytes per point: records are built per slice from
    # the chunk's own fields rather than from full (k, 3) copies.
    for start, chunk in source.iter_chunks(chunk_points):
        ok = np.isfinite(chunk["x"]) & np.isfinite(chunk["y"]) & np.isfinite(chunk["z"])
        rows = None if ok.all() else np.flatnonzero(ok)  # chunk rows of the finite points
        del ok
        c = chunk[axis_name].astype(np.float64)
        if rows is not None:
            if len(rows) == 0:
                continue
            c = c[rows]
        owner = plan.slice_of(c)
        first, last = plan.slices_touching(c)
        del c
        # one (point, slice) pair per membership, in point order; a stable sort by slice
        # then gives each slice its points in input order
        reps = last - first + 1
        del last
        pair_point = np.repeat(np.arange(len(reps), dtype=np.int32), reps)
        pair_slice = np.repeat(first.astype(slice_dtype), reps)
        pos = np.cumsum(reps) - reps  # each point's first pair
        for d in range(1, int(reps.max())):
            more = reps > d
            pair_slice[pos[more] + d] += d
        del first, reps, pos
        order = np.argsort(pair_slice, kind="stable")
        pair_slice = pair_slice[order]
        pair_point = pair_point[order]
        del order
        bounds = np.searchsorted(pair_slice, np.arange(s + 1))
        del pair_slice
        for i in range(s):
            a, b = bounds[i], bounds[i + 1]
            if a == b:
                continue
            pts = pair_point[a:b]
            src = pts if rows is None else rows[pts]
            rec = np.empty(b - a, dtype=dt)
            rec["index"] = start + src
            for j, name in enumerate("xyz"):
                rec["xyz"][:, j] = chunk[name][src]
            if source.has_normals:
                for j, name in enumerate(("nx", "ny", "nz")):
                    rec["normal"][:, j] = chunk[name][src]
            rec["core"] = owner[pts] == i
            with open(paths[i], "ab") as f:
                f.write(rec.view(np.uint8))  # (not tofile: a full disk is then ENOSPC, not a byte count)
            n_records[i] += b - a
            n_core[i] += int(np.count_nonzero(rec["core"]))
    files = [SliceFile(i, paths[i], int(n_records[i]), int(n_core[i]), source.has_normals) for i in range(s)]
    logger.debug("bucketed %d records into %d slices", int(n_records.sum()), s)
    return files


def load_slice(slice_file: SliceFile) -> SliceData:
    """Read one slice file back.

    Parameters
    ----------
    slice_file : SliceFile

    Returns
    -------
    SliceData
        ``(global_index, points, normals, in_core)``; of repeated points (exact
        duplicates, which are meshed once) only the first in input order.

    Raises
    ------
    WorkspaceError
        The file does not hold the records written to it.
    """
    rec = np.fromfile(slice_file.path, dtype=record_dtype(slice_file.has_normals))
    if len(rec) != slice_file.n_points:
        raise WorkspaceError(slice_file.path, f"slice file holds {len(rec)} records, expected {slice_file.n_points}",
                             what=None)
    gidx = np.ascontiguousarray(rec["index"], dtype=np.int64)
    pts = np.ascontiguousarray(rec["xyz"], dtype=np.float64)
    nrm = np.ascontiguousarray(rec["normal"], dtype=np.float32) if slice_file.has_normals else None
    core = rec["core"].astype(bool)
    # as in core, repeated points are dropped before the normals and the pivot see them
    # (every copy of a point falls in the same slices, and records are in input order)
    first = first_occurrences(pts, np.arange(len(pts)))
    if len(first) < len(pts):
        gidx, pts, core = gidx[first], pts[first], core[first]
        nrm = None if nrm is None else nrm[first]
    return SliceData(gidx, pts, nrm, core)


class Seam(NamedTuple):
    """What an even slice hands an odd neighbour (input rows).

    Attributes
    ----------
    faces : (f, 3) int64
        The faces it wrote within the neighbour's extended range.
    rows : (s,) int64
        Points it shares with the neighbour (empty with the file's normals).
    normals : (s, 3) float64
        Its normals of those points.
    """

    faces: np.ndarray
    rows: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class Workspace:
    """The arrays a streamed run's tasks exchange, by kind and slice (small, picklable).

    Attributes
    ----------
    folder : pathlib.Path
        The run's workspace folder (see :func:`slice_workspace`).
    """

    folder: Path

    def path(self, kind: str, i: int, j: int | None = None) -> Path:
        """The file of ``kind`` for slice ``i`` (and, for a seam, its neighbour ``j``)."""
        return self.folder / (f"{kind}_{i:05d}.npy" if j is None else f"{kind}_{i:05d}_to_{j:05d}.npz")

    # ------------------------------------------------------------------ the first pass

    def save_normals(self, i: int, normals: np.ndarray, pieces: np.ndarray) -> None:
        """Slice ``i``'s estimated normals ``(n, 3) float64`` and piece labels ``(n,) int32``."""
        _save(self.path("normals", i), normals)
        _save(self.path("pieces", i), pieces)

    def load_normals(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(normals (n, 3) float64, pieces (n,) int32)`` of slice ``i``."""
        return _load(self.path("normals", i)), _load(self.path("pieces", i))

    # ------------------------------------------------------------------ faces and seams

    def save_faces(self, i: int, faces: np.ndarray) -> None:
        """The faces slice ``i`` writes, ``(f, 3) int64`` input rows."""
        _save(self.path("faces", i), faces)

    def faces(self, i: int) -> np.ndarray:
        """The faces slice ``i`` wrote, ``(f, 3) int64``, memory-mapped."""
        return _load(self.path("faces", i), mmap=True)

    def save_seam(self, i: int, j: int, seam: Seam) -> None:
        """What even slice ``i`` hands its odd neighbour ``j``."""
        _save(self.path("seam", i, j), faces=seam.faces, rows=seam.rows, normals=seam.normals)

    def load_seam(self, i: int, j: int) -> Seam:
        """What even slice ``i`` handed its odd neighbour ``j``."""
        path = self.path("seam", i, j)
        try:
            with np.load(path, allow_pickle=False) as z:
                return Seam(z["faces"], z["rows"], z["normals"])
        except (OSError, ValueError, KeyError) as e:
            raise WorkspaceError(path, str(e)) from None

    # ------------------------------------------------------------------ output normals

    def save_vertex_normals(self, i: int, rows: np.ndarray, normals: np.ndarray) -> None:
        """The normals ``(c, 3) float32`` slice ``i`` meshed its core points ``(c,) int64`` with."""
        _save(self.path("vrows", i), rows)
        _save(self.path("vnormals", i), normals)

    def vertex_normals(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(rows, normals)`` of slice ``i``'s core points, memory-mapped; None when it saved none."""
        if not self.path("vrows", i).exists():
            return None
        return _load(self.path("vrows", i), mmap=True), _load(self.path("vnormals", i), mmap=True)

    def remove(self, kind: str, i: int, j: int | None = None) -> None:
        """Remove a file that is no longer needed (if it is there)."""
        self.path(kind, i, j).unlink(missing_ok=True)


def _load(path: Path, *, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise WorkspaceError(path, str(e)) from None


def _save(path: Path, array: np.ndarray | None = None, **arrays: np.ndarray) -> None:
    """Write a workspace file (one array, or several into an ``.npz``) atomically.

    The file is written under a temporary name and renamed into place.

    Raises
    ------
    WorkspaceError
        A full disk, or a removed workspace.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as f:
            if array is not None:
                np.save(f, array, allow_pickle=False)
            else:
                np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise WorkspaceError(path, e.strerror or str(e), writing=True) from None


class FaceSpool:
    """Faces (input rows, int64) kept in a workspace file until the vertices in front of
    them can be written; takes the output writer's place for the slices' faces.

    Parameters
    ----------
    path : pathlib.Path
        The spool file (created).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.faces_written = 0
        try:
            self._file = open(path, "wb")
        except OSError as e:
            raise WorkspaceError(path, e.strerror or str(e), writing=True) from None

    def write_faces(self, faces: np.ndarray) -> None:
        """Append ``(k, 3)`` faces."""
        try:
            self._file.write(np.ascontiguousarray(faces, dtype="<i8").view(np.uint8))
        except OSError as e:
            raise WorkspaceError(self.path, e.strerror or str(e), writing=True) from None
        self.faces_written += len(faces)

    def flush(self) -> None:
        """(Nothing to do: read back only once closed.)"""

    def close(self) -> None:
        """Close the spool file (before :meth:`chunks`)."""
        self._file.close()

    def chunks(self) -> Iterator[np.ndarray]:
        """The faces back, ``(k, 3) int64`` at a time."""
        row = 3 * 8
        try:
            with open(self.path, "rb") as f:
                while True:
                    data = f.read(FACE_CHUNK * row)
                    if not data:
                        return
                    if len(data) % row:
                        raise OSError("short read")
                    yield np.frombuffer(data, dtype="<i8").reshape(-1, 3)
        except OSError as e:
            raise WorkspaceError(self.path, e.strerror or str(e)) from None


def check_free_space(output_path: str | os.PathLike[str], folder: Path, source: PlyVertexSource,
                     bounds: Bounds) -> None:
    """Refuse, before any work, a run whose slice workspace and output cannot fit on the
    output's disk (where its free space can be known).

    Raises
    ------
    OutputError
    """
    try:
        free = shutil.disk_usage(folder if str(folder) else ".").free
    except OSError:
        return
    per_point = record_dtype(source.has_normals).itemsize + source.vertex_dtype.itemsize + 12 + FREE_SPACE_PER_POINT
    need = bounds.n_finite * per_point
    if free < need:
        raise OutputError(
            f"{output_path}: cannot write: not enough free space next to it ({free / 2**20:.1f} MiB free, "
            f"about {need / 2**20:.1f} MiB needed for the slice workspace and the mesh)"
        )
