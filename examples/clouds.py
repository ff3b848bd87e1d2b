"""Synthetic benchmark clouds: an evenly sampled bumpy sphere, and random samples of surfaces.

Two families, both written as binary little-endian PLY (float32 ``x y z``, optionally
float32 ``nx ny nz``) and cached: a file whose header comment does not name the current
generator and parameters is regenerated.

*Lattice* (``sphere_<count>.ply``): a bumpy sphere sampled evenly, written in chunks.

The surface is a sphere of radius ``R`` whose radius varies smoothly with direction,
``r(u) = R (1 + h(u))``, where ``h`` is a sum of a few long-wavelength cosines (a
handful of gentle bumps, no sharp features). Points follow a Fibonacci lattice of
directions, each moved by a small deterministic tangential jitter, so that the cloud
is evenly spread but not a perfect lattice. Normals are exact (from the gradient of
the implicit function), outward.

Every point depends only on its index, the total count and the fixed parameters, so
a file is the same whatever the chunk size, and generating it never holds more than
one chunk in memory: a 10 M point cloud is written 1 M points at a time.

*Random* (:func:`ensure_random_cloud`): independent, area-uniform random samples, the
spacing a real scan or a resampled surface has rather than a lattice's:

* ``bunny-random``: samples of the Stanford Bunny mesh (``bun_zipper.ply``), faces chosen
  with probability proportional to their area, uniform barycentric coordinates; the
  normal of a sample is its face's unit normal (the mesh winds counter-clockwise seen
  from outside);
* ``torus-random``: samples of a torus of radii ``R = 1``, ``r = 0.35``;
* ``torus-bands``: the same torus cut into 8 equal sectors around its axis, every other
  sector sampled at a quarter of the density of the others.

These come from a seeded :class:`numpy.random.Generator` (the whole cloud at once: a
file is the same for the same count and seed, whatever the machine).

Run as a script to write one cloud::

    python examples/clouds.py 1m /tmp/sphere_1m.ply --normals
    python examples/clouds.py 200k /tmp/torus.ply --kind torus-random
"""

from __future__ import annotations

import argparse
import logging
import os
import re
from pathlib import Path

import numpy as np

from hybrid_mesher.io import PlyMeshWriter

__all__ = [
    "GENERATOR_TAG",
    "parse_count",
    "count_label",
    "bumpy_sphere_chunk",
    "write_bumpy_sphere",
    "ensure_bumpy_sphere",
    "RANDOM_KINDS",
    "mesh_surface_samples",
    "torus_samples",
    "write_cloud",
    "ensure_random_cloud",
]

logger = logging.getLogger(__name__)

#: identifies the generator and its parameters in the PLY header; a cached file whose
#: header lacks the current tag is regenerated
GENERATOR_TAG = "hybrid_mesher benchmark cloud: bumpy sphere v1"

_GOLDEN = (1.0 + 5.0**0.5) / 2.0

#: wave vectors (|k| about 3: a few bumps around the sphere), weights and phases of h
_WAVES = np.array(
    [[3.0, 0.0, 0.0], [0.0, 2.4, 1.8], [-1.2, 1.2, 2.4], [1.5, -2.6, 0.0]], dtype=np.float64
)
_WEIGHTS = np.array([0.4, 0.3, 0.2, 0.1], dtype=np.float64)
_PHASES = np.array([0.3, 1.1, 2.0, 4.2], dtype=np.float64)

DEFAULT_CHUNK = 1_000_000

_FLOAT_FIELDS = ("x", "y", "z")
_NORMAL_FIELDS = ("nx", "ny", "nz")


def parse_count(text: str) -> int:
    """Point count from ``"200k"``, ``"1m"``, ``"1.5M"`` or ``"35000"``.

    Raises
    ------
    ValueError
        Not a positive count.
    """
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*", text)
    if not m:
        raise ValueError(f"not a point count: {text!r}")
    value = float(m.group(1)) * {"": 1, "k": 1e3, "m": 1e6}[m.group(2).lower()]
    n = int(round(value))
    if n < 4:
        raise ValueError(f"point count must be at least 4, got {text!r}")
    return n


def count_label(n: int) -> str:
    """Short label for a count: ``200000 -> "200k"``, ``10000000 -> "10m"``."""
    if n % 1_000_000 == 0:
        return f"{n // 1_000_000}m"
    if n % 1000 == 0:
        return f"{n // 1000}k"
    return str(n)


def _unit_hash(index: np.ndarray, stream: int, seed: int) -> np.ndarray:
    """Uniform floats in [0, 1) from point indices (splitmix64), independent of chunking.

    Parameters
    ----------
    index : (m,) int64
    stream, seed : int
        Select independent sequences.

    Returns
    -------
    (m,) float64
    """
    with np.errstate(over="ignore"):
        z = index.astype(np.uint64) + np.uint64((seed * 0x9E3779B1 + stream * 0x85EBCA77 + 1) & 0xFFFFFFFF) * np.uint64(
            0x9E3779B97F4A7C15
        )
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def bumpy_sphere_chunk(
    start: int,
    stop: int,
    n: int,
    *,
    radius: float = 1.0,
    amplitude: float = 0.06,
    jitter: float = 0.2,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Points ``start..stop-1`` of an ``n``-point bumpy sphere, with their normals.

    Parameters
    ----------
    start, stop : int
        Index range, ``0 <= start <= stop <= n``.
    n : int
        Points in the whole cloud (sets the lattice).
    radius : float
        Mean radius ``R``.
    amplitude : float
        Relative height of the bumps: ``r`` stays within ``R (1 +- amplitude)``.
    jitter : float
        Tangential displacement of each lattice direction, as a fraction of the
        nominal angular spacing ``sqrt(4 pi / n)``.
    seed : int
        Selects the jitter sequence.

    Returns
    -------
    points : (stop - start, 3) float64
    normals : (stop - start, 3) float64
        Outward unit normals of the surface at ``points``.
    """
    if not 0 <= start <= stop <= n:
        raise ValueError(f"bad index range [{start}, {stop}) for n={n}")
    k = np.arange(start, stop, dtype=np.int64)
    t = k.astype(np.float64) + 0.5
    z = 1.0 - 2.0 * t / n
    rho = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * t / _GOLDEN
    cphi, sphi = np.cos(phi), np.sin(phi)
    u = np.column_stack([rho * cphi, rho * sphi, z])

    # Tangential jitter: east (well defined even next to the poles) and north.
    east = np.column_stack([-sphi, cphi, np.zeros_like(phi)])
    north = np.cross(u, east)
    step = jitter * np.sqrt(4.0 * np.pi / n)
    a = 2.0 * _unit_hash(k, 0, seed) - 1.0
    b = 2.0 * _unit_hash(k, 1, seed) - 1.0
    u = u + step * (a[:, None] * east + b[:, None] * north)
    u /= np.linalg.norm(u, axis=1, keepdims=True)

    # h(u) = amplitude * sum_i w_i cos(k_i . u + p_i); grad h = -amplitude * sum_i w_i sin(.) k_i
    arg = u @ _WAVES.T + _PHASES
    h = amplitude * (np.cos(arg) @ _WEIGHTS)
    grad = -amplitude * (np.sin(arg) * _WEIGHTS) @ _WAVES
    points = (radius * (1.0 + h))[:, None] * u

    # F(x) = |x| - R (1 + h(x/|x|)); grad F = u - (I - u u^T) grad h / (1 + h)
    tangential = grad - np.sum(grad * u, axis=1, keepdims=True) * u
    normals = u - tangential / (1.0 + h)[:, None]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals


def _vertex_dtype(normals: bool) -> np.dtype:
    names = _FLOAT_FIELDS + (_NORMAL_FIELDS if normals else ())
    return np.dtype([(name, "<f4") for name in names])


def _header_comments(path: str | os.PathLike) -> list[str] | None:
    """The comment lines of a PLY header, or None when the file is not a readable PLY."""
    try:
        with open(path, "rb") as f:
            if f.readline().rstrip(b"\r\n") != b"ply":
                return None
            comments = []
            for _ in range(200):
                line = f.readline()
                if not line:
                    return None
                line = line.decode("ascii", "replace").strip()
                if line == "end_header":
                    return comments
                if line.startswith("comment "):
                    comments.append(line[len("comment ") :])
    except OSError:
        return None
    return None


def _description(n: int, normals: bool, seed: int) -> str:
    return f"{GENERATOR_TAG} n={n} normals={'yes' if normals else 'no'} seed={seed}"


def write_bumpy_sphere(
    path: str | os.PathLike,
    n: int,
    *,
    normals: bool,
    chunk: int = DEFAULT_CHUNK,
    seed: int = 0,
    ascii: bool = False,
) -> Path:
    """Write an ``n``-point bumpy sphere as binary little-endian (or ASCII) PLY, ``chunk`` points at a time.

    Vertex properties are float32 ``x y z`` (and ``nx ny nz`` when ``normals``); the
    file has an empty face element. The file appears only when complete (the writer
    renames a temporary file at the end).

    Parameters
    ----------
    path : str or path-like
    n : int
        Number of points.
    normals : bool
        Also write the exact outward normals.
    chunk : int
        Points generated and written at a time (bounds the memory used).
    seed : int
        Jitter sequence.
    ascii : bool
        Write ASCII PLY instead.

    Returns
    -------
    Path
        ``path``.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    dtype = _vertex_dtype(normals)
    with PlyMeshWriter(path, dtype, n, ascii=ascii, comments=[_description(n, normals, seed)]) as writer:
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            pts, nrm = bumpy_sphere_chunk(start, stop, n, seed=seed)
            block = np.empty(stop - start, dtype=dtype)
            for i, name in enumerate(_FLOAT_FIELDS):
                block[name] = pts[:, i]
            if normals:
                for i, name in enumerate(_NORMAL_FIELDS):
                    block[name] = nrm[:, i]
            writer.write_vertices(block)
            logger.debug("%s: %d / %d points", path, stop, n)
    return Path(path)


def ensure_bumpy_sphere(
    cache: str | os.PathLike, n: int, *, normals: bool, seed: int = 0, ascii: bool = False
) -> Path:
    """Path of the cached ``n``-point cloud in folder ``cache``, generating it if needed.

    A file whose header does not name the current generator, count and options is
    regenerated.

    Returns
    -------
    Path
        ``cache/sphere_<label>[_normals][_ascii].ply``.
    """
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"sphere_{count_label(n)}{'_normals' if normals else ''}{'_ascii' if ascii else ''}.ply"
    comments = _header_comments(path) if path.exists() else None
    if comments is None or _description(n, normals, seed) not in comments:
        logger.info("writing %s (%d points%s)", path, n, ", with normals" if normals else "")
        write_bumpy_sphere(path, n, normals=normals, seed=seed, ascii=ascii)
    return path


# ---------------------------------------------------------------------------------
# random samples of surfaces
# ---------------------------------------------------------------------------------

#: identifies the random generators and their parameters in the PLY header
RANDOM_TAG = "hybrid_mesher benchmark cloud: random surface samples v1"

#: random cloud kinds: name -> what is sampled
RANDOM_KINDS = {
    "bunny-random": "Stanford Bunny mesh bun_zipper.ply",
    "torus-random": "torus R=1 r=0.35",
    "torus-bands": "torus R=1 r=0.35, 8 sectors, every other one at 1/4 density",
}

TORUS_R = 1.0
TORUS_TUBE = 0.35
TORUS_SECTORS = 8
TORUS_THIN_KEEP = 0.25


def mesh_surface_samples(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` independent area-uniform random points on a triangle mesh, with their face normals.

    A face is chosen with probability proportional to its area, then a point uniformly
    inside it: barycentric ``(u, v)`` uniform on the unit square, reflected to
    ``(1 - u, 1 - v)`` when ``u + v > 1``.

    Parameters
    ----------
    vertices : (m, 3) float
    faces : (f, 3) int
        Counter-clockwise seen from the side the normals should face.
    n : int
    rng : numpy.random.Generator

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit normal of each point's face.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    if not double_area.sum() > 0:
        raise ValueError("the mesh has no area to sample")
    face = rng.choice(len(f), size=n, p=double_area / double_area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1.0
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    points = a[face] + u[:, None] * (b[face] - a[face]) + w[:, None] * (c[face] - a[face])
    # faces of zero area are never chosen, so the division is safe
    normals = cross[face] / double_area[face][:, None]
    return points, normals


def torus_samples(
    n: int,
    rng: np.random.Generator,
    *,
    bands: bool = False,
    major: float = TORUS_R,
    minor: float = TORUS_TUBE,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` independent area-uniform random points on a torus around the z axis, with normals.

    Angles ``(u, v)`` are drawn uniformly and kept with probability
    ``(R + r cos v) / (R + r)`` (the area element relative to its largest value).
    With ``bands``, the ring is cut into ``TORUS_SECTORS`` equal sectors of ``u`` and a
    point in an odd sector is kept with a further probability ``TORUS_THIN_KEEP``: every
    other sector has a quarter of the density. Candidates are drawn in batches until
    ``n`` are kept, so the cloud has exactly ``n`` points.

    Parameters
    ----------
    n : int
    rng : numpy.random.Generator
    bands : bool
    major, minor : float
        ``R`` (centre of the tube to the axis) and ``r`` (tube radius).

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Outward unit normals.
    """
    rate = major / (major + minor)
    if bands:
        rate *= 0.5 * (1.0 + TORUS_THIN_KEEP)
    us, vs, have = [], [], 0
    while have < n:
        m = int(1.1 * (n - have) / rate) + 1024
        u = rng.random(m) * (2.0 * np.pi)
        v = rng.random(m) * (2.0 * np.pi)
        keep_p = (major + minor * np.cos(v)) / (major + minor)
        if bands:
            sector = np.minimum((u * (TORUS_SECTORS / (2.0 * np.pi))).astype(np.int64), TORUS_SECTORS - 1)
            keep_p = np.where(sector % 2 == 1, keep_p * TORUS_THIN_KEEP, keep_p)
        keep = rng.random(m) < keep_p
        us.append(u[keep])
        vs.append(v[keep])
        have += int(keep.sum())
    u = np.concatenate(us)[:n]
    v = np.concatenate(vs)[:n]
    cu, su, cv, sv = np.cos(u), np.sin(u), np.cos(v), np.sin(v)
    ring = major + minor * cv
    points = np.column_stack([ring * cu, ring * su, minor * sv])
    normals = np.column_stack([cv * cu, cv * su, sv])
    return points, normals


def torus_mesh(nu: int, nv: int, *, major: float = TORUS_R, minor: float = TORUS_TUBE) -> tuple[np.ndarray, np.ndarray]:
    """A closed triangulated torus on an ``nu x nv`` grid of its angles, outward (counter-clockwise).

    Returns
    -------
    vertices : (nu * nv, 3) float64
    faces : (2 * nu * nv, 3) int64
    """
    u = np.arange(nu) * (2.0 * np.pi / nu)
    v = np.arange(nv) * (2.0 * np.pi / nv)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = major + minor * np.cos(vv)
    vertices = np.column_stack([(ring * np.cos(uu)).ravel(), (ring * np.sin(uu)).ravel(), (minor * np.sin(vv)).ravel()])
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i, j = i.ravel(), j.ravel()
    i1, j1 = (i + 1) % nu, (j + 1) % nv
    a, b, c, d = i * nv + j, i1 * nv + j, i1 * nv + j1, i * nv + j1
    # u grows along the ring, v around the tube: (d/du x d/dv) points outward
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]).astype(np.int64)
    return vertices, faces


def write_cloud(
    path: str | os.PathLike, points: np.ndarray, normals: np.ndarray | None, comments: list[str]
) -> Path:
    """Write points (and normals) as binary little-endian float32 PLY; the file appears only when complete.

    Parameters
    ----------
    path : str or path-like
    points : (n, 3) float
    normals : (n, 3) float or None
    comments : list of str
        Header comment lines.
    """
    dtype = _vertex_dtype(normals is not None)
    block = np.empty(len(points), dtype=dtype)
    for i, name in enumerate(_FLOAT_FIELDS):
        block[name] = points[:, i]
    if normals is not None:
        for i, name in enumerate(_NORMAL_FIELDS):
            block[name] = normals[:, i]
    with PlyMeshWriter(path, dtype, len(points), comments=comments) as writer:
        writer.write_vertices(block)
    return Path(path)


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, comments: list[str]) -> Path:
    """Write a triangle mesh as binary little-endian PLY (float32 vertices, int32 faces)."""
    dtype = _vertex_dtype(False)
    block = np.empty(len(vertices), dtype=dtype)
    for i, name in enumerate(_FLOAT_FIELDS):
        block[name] = vertices[:, i]
    with PlyMeshWriter(path, dtype, len(vertices), comments=comments) as writer:
        writer.write_vertices(block)
        writer.write_faces(np.asarray(faces, dtype=np.int32))
    return Path(path)


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m, 3) float64 and triangles (f, 3) int64 of a PLY mesh."""
    import plyfile

    ply = plyfile.PlyData.read(str(path))
    vertex = ply["vertex"].data
    vertices = np.column_stack([np.asarray(vertex[c], dtype=np.float64) for c in ("x", "y", "z")])
    face = ply["face"].data
    name = "vertex_indices" if "vertex_indices" in face.dtype.names else face.dtype.names[0]
    lists = face[name]
    if len(lists) and not all(len(t) == 3 for t in lists):
        raise ValueError(f"{path}: not a triangle mesh")
    faces = np.array(lists.tolist(), dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def _source_id(path: Path) -> str:
    return f"{path.name}:{path.stat().st_size}"


def random_cloud_path(cache: str | os.PathLike, kind: str, n: int, normals: bool) -> Path:
    """Cache file of a random cloud: ``cache/<kind>_<label>[_normals].ply`` (``-`` becomes ``_``)."""
    return Path(cache) / f"{kind.replace('-', '_')}_{count_label(n)}{'_normals' if normals else ''}.ply"


def ensure_random_cloud(
    cache: str | os.PathLike,
    kind: str,
    n: int,
    *,
    normals: bool,
    mesh: str | os.PathLike | None = None,
    seed: int = 0,
) -> Path:
    """Path of a cached random cloud in folder ``cache``, generating it if needed.

    Parameters
    ----------
    cache : str or path-like
    kind : str
        One of :data:`RANDOM_KINDS`.
    n : int
        Number of points.
    normals : bool
        Also write the normals (the face's for the bunny, exact for the torus).
    mesh : str or path-like, optional
        The mesh sampled by ``bunny-random`` (``bun_zipper.ply``); its name and size are
        part of the cache key.
    seed : int
        Seed of the :class:`numpy.random.Generator`.

    Returns
    -------
    Path
        :func:`random_cloud_path`. A file whose header does not name the current
        generator, kind, count, normals, seed (and source mesh) is regenerated.
    """
    if kind not in RANDOM_KINDS:
        raise ValueError(f"unknown random cloud {kind!r} (choose from {', '.join(RANDOM_KINDS)})")
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    path = random_cloud_path(cache, kind, n, normals)
    desc = f"{RANDOM_TAG} kind={kind} n={n} normals={'yes' if normals else 'no'} seed={seed}"
    if kind == "bunny-random":
        if mesh is None:
            raise ValueError("bunny-random needs the mesh to sample")
        mesh = Path(mesh)
        desc += f" mesh={_source_id(mesh)}"
    comments = _header_comments(path) if path.exists() else None
    if comments is not None and desc in comments:
        return path
    logger.info("writing %s (%d points%s)", path, n, ", with normals" if normals else "")
    rng = np.random.default_rng(seed)
    if kind == "bunny-random":
        vertices, faces = read_mesh(mesh)
        pts, nrm = mesh_surface_samples(vertices, faces, n, rng)
    else:
        pts, nrm = torus_samples(n, rng, bands=kind == "torus-bands")
    write_cloud(path, pts, nrm if normals else None, [desc])
    return path


def ensure_torus_truth(cache: str | os.PathLike, nu: int = 512, nv: int = 192) -> Path:
    """Cached triangulation of the benchmark torus, the ground truth of the torus clouds.

    ``meshcheck.py --truth`` takes the truth's median vertex spacing as its F-score
    threshold, so the default grid has a spacing of about 0.012 (0.3 % of the torus's
    diagonal, as the bunny mesh's 1 mm is of the bunny's), while its chord error,
    under ``r (1 - cos(pi / nv)) = 5e-5``, stays far below the distances measured.
    """
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"torus_truth_{nu}x{nv}.ply"
    desc = f"{RANDOM_TAG} truth torus R={TORUS_R} r={TORUS_TUBE} grid={nu}x{nv}"
    comments = _header_comments(path) if path.exists() else None
    if comments is None or desc not in comments:
        logger.info("writing %s", path)
        write_mesh(path, *torus_mesh(nu, nv), [desc])
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write a benchmark point cloud as PLY.")
    parser.add_argument("count", help="number of points, e.g. 200k, 1m, 10m")
    parser.add_argument("output", help="PLY file to write")
    parser.add_argument(
        "--kind", default="sphere", choices=("sphere", *RANDOM_KINDS),
        help="bumpy-sphere lattice or a random cloud [%(default)s]",
    )
    parser.add_argument("--mesh", help="mesh sampled by --kind bunny-random (bun_zipper.ply)")
    parser.add_argument("--normals", action="store_true", help="also write normals nx ny nz")
    parser.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="points per chunk (sphere) [%(default)s]")
    parser.add_argument("--seed", type=int, default=0, help="jitter sequence or random seed [%(default)s]")
    parser.add_argument("--ascii", action="store_true", help="write ASCII instead of binary PLY (sphere)")
    args = parser.parse_args(argv)
    try:
        n = parse_count(args.count)
    except ValueError as e:
        parser.error(str(e))
    if args.kind == "sphere":
        write_bumpy_sphere(args.output, n, normals=args.normals, chunk=args.chunk, seed=args.seed, ascii=args.ascii)
        return
    if args.kind == "bunny-random" and not args.mesh:
        parser.error("--kind bunny-random needs --mesh")
    desc = f"{RANDOM_TAG} kind={args.kind} n={n} normals={'yes' if args.normals else 'no'} seed={args.seed}"
    rng = np.random.default_rng(args.seed)
    if args.kind == "bunny-random":
        pts, nrm = mesh_surface_samples(*read_mesh(args.mesh), n, rng)
    else:
        pts, nrm = torus_samples(n, rng, bands=args.kind == "torus-bands")
    write_cloud(args.output, pts, nrm if args.normals else None, [desc])


if __name__ == "__main__":
    main()
