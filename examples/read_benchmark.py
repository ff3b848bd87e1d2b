"""Time reading a LAS/LAZ tile against reading the same points from binary PLY.

    python examples/read_benchmark.py [TILE.laz] [--repeat 5]

The tile (default: the TerraScan ALS tile of the shared data, 697,721 points) is read
with :func:`hybrid_mesher.io.las.read_las`; its vertex rows are written once to a binary
PLY file and, uncompressed, to a LAS file in a temporary folder, and each file is read
back ``--repeat`` times. One line per format gives the best wall time, the points per
second and the ratio to binary PLY; the streamed reader (:class:`LasVertexSource`, one
pass over 250,000-point chunks, as each pass of a streamed run makes) is timed as well,
and laspy's own read of the records (``read_points``: for LAZ, the decompression in
lazrs), which the vertex rows are made from. Needs the ``las`` extra.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from hybrid_mesher.io.las import LasVertexSource, read_las  # noqa: E402
from hybrid_mesher.io.ply_reader import read_cloud  # noqa: E402
from hybrid_mesher.io.ply_writer import PlyMeshWriter  # noqa: E402

SHARED_DATA = Path(os.environ.get("HYBRID_MESHER_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
DEFAULT_TILE = SHARED_DATA / "lidar_terrascan_als" / "las_with_several_extra_byte_bloc.laz"


def best_of(repeat: int, fn) -> float:
    """Smallest wall time of ``repeat`` calls of ``fn``, in seconds."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def stream_once(path: Path) -> int:
    return sum(len(chunk) for _, chunk in LasVertexSource(path).iter_chunks())


def laspy_records(path: Path) -> int:
    """laspy's read of every record, without making vertex rows of them."""
    import laspy

    with laspy.open(str(path)) as reader:
        return len(reader.read_points(reader.header.point_count))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tile", nargs="?", type=Path, default=DEFAULT_TILE)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    import laspy

    vertex = read_las(args.tile).vertex
    n = len(vertex)
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "tile.ply"
        with PlyMeshWriter(ply, vertex.dtype, n) as w:
            w.write_vertices(vertex)
            w.write_faces(np.zeros((0, 3), np.int64))
        las_path = Path(tmp) / "tile.las"
        las = laspy.read(str(args.tile))
        las.write(str(las_path), do_compress=False)
        assert read_cloud(ply).vertex.tobytes() == vertex.tobytes()
        assert read_las(las_path).vertex.tobytes() == vertex.tobytes()
        rows = [
            ("binary PLY", ply, best_of(args.repeat, lambda: read_cloud(ply))),
            ("LAS", las_path, best_of(args.repeat, lambda: read_las(las_path))),
            (args.tile.suffix.lstrip(".").upper(), args.tile, best_of(args.repeat, lambda: read_las(args.tile))),
            (f"{args.tile.suffix.lstrip('.').upper()} streamed", args.tile,
             best_of(args.repeat, lambda: stream_once(args.tile))),
            ("laspy records", args.tile, best_of(args.repeat, lambda: laspy_records(args.tile))),
        ]
        base = rows[0][2]
        print(f"{args.tile.name}: {n:,} points, {len(vertex.dtype.names)} properties; best of {args.repeat}")
        for name, path, t in rows:
            size = os.path.getsize(path) / 2**20
            print(f"  {name:<14} {size:8.1f} MiB  {t:7.3f} s  {n / t / 1e6:6.2f} M points/s  {t / base:5.2f} x PLY")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
