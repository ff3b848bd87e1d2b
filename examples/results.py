"""Reproduce the results tables of the ball-pivoting method on the Stanford scans; write docs/results.md.

Each case runs in its own subprocess, one after the other (after an unmeasured run of
the same case that compiles and caches the kernels), and is measured by the
library's own statistics (:class:`hybrid_mesher.files.MeshFileStats`: wall, CPU and I/O
time, peak memory of the process tree). The subprocess then checks the mesh it wrote
(:func:`hybrid_mesher.topology.mesh_report`, connected components, Euler characteristic)
and renders it to ``docs/images/<case>.png`` with the small z-buffer renderer below
(numpy and numba only, written as PNG with zlib: no plotting library needed). ::

    python examples/results.py                      # all cases, writes docs/results.md
    python examples/results.py --cases bunny,dragon --markdown /tmp/results.md

The meshes go to ``--work`` (default ``/tmp/hybrid_mesher_results``), never into the
repository. The data are read from ``$HYBRID_MESHER_SHARED_DATA`` (default
``../shared/data``, see its ``PROVENANCE.md``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numba
import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("HYBRID_MESHER_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
DEFAULT_WORK = Path("/tmp/hybrid_mesher_results")
MESHCHECK = SHARED_DATA.parent / "tools" / "meshcheck.py"
RESULT_MARKER = "RESULTS_CASE "

#: surface each result is compared with (meshcheck's F-score at the truth's vertex spacing)
TRUTH = {
    "bunny_scans": "bunny/bun_zipper.ply",
    "bunny": "bunny/bun_zipper.ply",
    "dragon": "dragon/dragon_vrip_res3.ply",
    "buddha": "happy_buddha/happy_vrip_res3.ply",
    "bunny_scans_merged": "bunny/bun_zipper.ply",
}
#: name -> (input below the shared data folder, title, view yaw and pitch in degrees)
CASES = {
    "bunny_scans": ("bunny_scans/bun.conf", "Stanford bunny, 10 range scans (`bun.conf`)", -20.0, 10.0),
    "bunny": ("bunny/bun_zipper.ply", "Stanford bunny, zippered mesh vertices (`bun_zipper.ply`)", -20.0, 10.0),
    "dragon": ("dragon/dragon_vrip_res3.ply", "Stanford dragon, res3 (`dragon_vrip_res3.ply`)", -15.0, 10.0),
    "buddha": ("happy_buddha/happy_vrip_res3.ply", "Happy Buddha, res3 (`happy_vrip_res3.ply`)", 0.0, 5.0),
    "bunny_scans_merged": (
        "bunny_scans/bun.conf",
        "the 10 bunny scans merged and pivoted as one cloud (no scan-set handling)",
        -20.0,
        10.0,
    ),
}
DEFAULT_CASES = "bunny_scans,bunny,dragon,buddha,bunny_scans_merged"
IMAGE_SIZE = 480

# --------------------------------------------------------------------------- rendering


@numba.njit(cache=True)
def _raster(xy, z, vn, faces, size, depth, nbuf, back):
    """Z-buffer: nearest face per pixel centre, its interpolated normal, whether seen from behind."""
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, x1, y1, x2, y2 = xy[a, 0], xy[a, 1], xy[b, 0], xy[b, 1], xy[c, 0], xy[c, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        lo_x = max(int(math.floor(min(x0, x1, x2))), 0)
        hi_x = min(int(math.ceil(max(x0, x1, x2))), size - 1)
        lo_y = max(int(math.floor(min(y0, y1, y2))), 0)
        hi_y = min(int(math.ceil(max(y0, y1, y2))), size - 1)
        for py in range(lo_y, hi_y + 1):
            cy = py + 0.5
            for px in range(lo_x, hi_x + 1):
                cx = px + 0.5
                l0 = ((x1 - cx) * (y2 - cy) - (x2 - cx) * (y1 - cy)) / area
                l1 = ((x2 - cx) * (y0 - cy) - (x0 - cx) * (y2 - cy)) / area
                l2 = 1.0 - l0 - l1
                if l0 < 0.0 or l1 < 0.0 or l2 < 0.0:
                    continue
                d = l0 * z[a] + l1 * z[b] + l2 * z[c]
                if d > depth[py, px]:
                    depth[py, px] = d
                    for k in range(3):
                        nbuf[py, px, k] = l0 * vn[a, k] + l1 * vn[b, k] + l2 * vn[c, k]
                    # screen y points down: a face counter-clockwise towards the viewer has area < 0
                    back[py, px] = area > 0.0


def write_png(path: Path, rgb: np.ndarray) -> None:
    """8-bit RGB image (h, w, 3) uint8 as PNG (zlib only)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    png = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + png)


def render(
    points: np.ndarray, faces: np.ndarray, path: Path, *, yaw: float, pitch: float, size: int = IMAGE_SIZE
) -> None:
    """Shaded orthographic view of a mesh: smooth normals, a key light and a head light.

    Faces seen from behind (through holes, or where the orientation is wrong) are drawn
    in red, so the picture also shows holes and orientation errors.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (m, 3) int
    path : PNG to write
    yaw, pitch : float
        View rotation about the vertical (y) axis, then the horizontal one, in degrees.
    """
    ss = 2  # supersampling
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    rot = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    f = np.asarray(faces, dtype=np.int64)
    used = np.unique(f)
    q = (points - points[used].mean(axis=0)) @ rot.T
    fn = np.cross(q[f[:, 1]] - q[f[:, 0]], q[f[:, 2]] - q[f[:, 0]])
    vn = np.zeros_like(q)
    for k in range(3):
        for j in range(3):
            vn[:, j] += np.bincount(f[:, k], fn[:, j], minlength=len(q))
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    w = size * ss
    lo, hi = q[used, :2].min(axis=0), q[used, :2].max(axis=0)
    scale = 0.92 * w / (hi - lo).max()
    mid = (lo + hi) / 2
    xy = np.column_stack([(q[:, 0] - mid[0]) * scale + w / 2, w / 2 - (q[:, 1] - mid[1]) * scale])
    depth = np.full((w, w), -np.inf)
    nbuf = np.zeros((w, w, 3))
    back = np.zeros((w, w), dtype=np.bool_)
    _raster(xy, np.ascontiguousarray(q[:, 2]), vn, f, w, depth, nbuf, back)
    hit = np.isfinite(depth)
    n = nbuf / np.maximum(np.linalg.norm(nbuf, axis=2, keepdims=True), 1e-300)
    n = np.where(back[..., None], -n, n)
    light = np.array([-0.45, 0.55, 0.7])
    light /= np.linalg.norm(light)
    shade = 0.14 + 0.62 * np.clip(n @ light, 0, 1) + 0.24 * np.clip(n[..., 2], 0, 1)
    base = np.where(back[..., None], np.array([0.86, 0.33, 0.28]), np.array([0.80, 0.79, 0.76]))
    img = np.where(hit[..., None], base * shade[..., None], 1.0)
    img = img.reshape(size, ss, size, ss, 3).mean(axis=(1, 3))
    write_png(path, (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8))


# --------------------------------------------------------------------------- one case (in its subprocess)


def _components(faces: np.ndarray) -> tuple[int, float]:
    """Edge-connected components and the share of faces in the largest."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, edge = np.unique(e[:, 0] * (int(f.max()) + 1) + e[:, 1], return_inverse=True)
    order = np.argsort(edge, kind="stable")
    face = np.tile(np.arange(len(f)), 3)[order]
    same = edge[order][1:] == edge[order][:-1]
    g = coo_matrix((np.ones(int(same.sum())), (face[:-1][same], face[1:][same])), shape=(len(f), len(f)))
    count, label = connected_components(g, directed=False)
    return int(count), float(np.bincount(label).max() / len(f))


def _merged_cloud(conf: Path, out: Path, make: bool) -> int:
    """The scans of ``conf`` placed in the common frame as one PLY point cloud (written when
    ``make`` or missing, so that the measured run only reads it); returns the scan count."""
    from hybrid_mesher.io import write_mesh
    from hybrid_mesher.io.conf import read_conf
    from hybrid_mesher.scans import read_scans

    if make or not out.is_file():
        write_mesh(out, read_scans(conf).vertex, np.zeros((0, 3), np.int32))
    return len(read_conf(conf))


def run_case(name: str, work: Path, images: Path, measure: bool = True) -> dict:
    """Mesh one case with default options; return its measurements (``measure=False``: only mesh)."""
    import plyfile

    from hybrid_mesher import Settings
    from hybrid_mesher.files import mesh_file
    from hybrid_mesher.scans import is_conf, mesh_scans
    from hybrid_mesher.topology import mesh_report

    rel, title, yaw, pitch = CASES[name]
    source = SHARED_DATA / rel
    out = work / f"{name}.ply"
    scans = 1
    if name == "bunny_scans_merged":
        merged = work / "bunny_scans_merged_cloud.ply"
        scans = _merged_cloud(source, merged, make=not measure)
        source = merged
    if is_conf(source):
        stats = mesh_scans(source, out, Settings())
        scans = stats.scans
    else:
        stats = mesh_file(source, out, Settings())
    if not measure:
        return {"name": name}
    ply = plyfile.PlyData.read(str(out))
    v = ply["vertex"].data
    points = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    faces = np.vstack(ply["face"].data["vertex_indices"]).astype(np.int64)
    report = mesh_report(faces, len(points))
    used = np.unique(faces)
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    components, largest = _components(faces)
    t0 = time.perf_counter()
    render(points, faces, images / f"{name}.png", yaw=yaw, pitch=pitch)
    render_s = time.perf_counter() - t0
    check = {}
    truth = SHARED_DATA / TRUTH[name]
    if MESHCHECK.is_file() and truth.is_file():
        run = subprocess.run(
            [sys.executable, str(MESHCHECK), str(out), "--truth", str(truth), "--json"],
            capture_output=True,
            text=True,
        )
        if run.returncode == 0:
            check = json.loads(run.stdout)
    d = stats.to_dict()
    return {
        "name": name,
        "title": title,
        "input": rel,
        "points": d["points"] - d["points_dropped"],
        "scans": scans,
        "diameter": d["diameters"][0] if d["diameters"] else None,
        "diameters": d["diameters"],
        "triangles": d["triangles"],
        "peak_memory_mb": d["peak_memory_mb"],
        "io_time_s": d["io_time_s"]["read"] + d["io_time_s"]["write"],
        "cpu_time_s": d["cpu_time_s"],
        "wall_time_s": d["wall_time_s"],
        "faces_per_point": d["triangles"] / max(1, d["points"] - d["points_dropped"]),
        "vertices_used": int(len(used)),
        "edges": int(len(edges)),
        "edges_boundary": report.edges_boundary,
        "boundary_loops": report.boundary_loops,
        "edges_nonmanifold": report.edges_nonmanifold,
        "edges_orientation_conflict": report.edges_orientation_conflict,
        "faces_duplicate": report.faces_duplicate,
        "components": components,
        "largest_component": largest,
        "euler": int(len(used) - len(edges) + len(faces)),
        "scan_reconstruction": d.get("scan_reconstruction", {}),
        "render_s": render_s,
        "fscore": check.get("fscore_at_spacing"),
        "truth": TRUTH[name],
    }


def _warm_up(work: Path) -> None:
    """Compile and cache every numba kernel once (a tiny scan set), so no case pays for it."""
    from hybrid_mesher.io import write_mesh
    from hybrid_mesher.io.ply_reader import read_cloud
    from hybrid_mesher.scans import mesh_scans

    cloud = read_cloud(REPO_ROOT / "examples" / "data" / "bunny_res3.ply")
    shifted = cloud.vertex.copy()
    shifted["x"] += 1e-4  # a second "scan" a fraction of the spacing away
    a, b = work / "warm_a.ply", work / "warm_b.ply"
    write_mesh(a, cloud.vertex, np.zeros((0, 3), np.int32))
    write_mesh(b, shifted, np.zeros((0, 3), np.int32))
    mesh_scans([a, b], work / "warm_mesh.ply")
    render(np.asarray(cloud.points, np.float64), np.array([[0, 1, 2]]), work / "warm.png", yaw=0, pitch=0, size=16)


# --------------------------------------------------------------------------- the report


def _fmt_int(x) -> str:
    return f"{int(x):,}"


def _machine() -> list[tuple[str, str]]:
    import numba
    import scipy

    import hybrid_mesher

    try:
        import psutil

        ram = f"{psutil.virtual_memory().total / 2**30:.1f} GiB"
    except ImportError:  # pragma: no cover
        ram = "?"
    load = os.getloadavg() if hasattr(os, "getloadavg") else (0, 0, 0)
    return [
        ("CPU", platform.processor() or platform.machine()),
        ("cores", str(os.cpu_count())),
        ("RAM", ram),
        ("Python", platform.python_version()),
        ("numpy / scipy / numba", f"{np.__version__} / {scipy.__version__} / {numba.__version__}"),
        ("hybrid-mesher", hybrid_mesher.__version__),
        ("load average at the end (1/5/15 min)", " / ".join(f"{x:.2f}" for x in load)),
    ]


def _euler_note(results: dict[str, dict]) -> list[str]:
    lines = [
        "## Why faces per point cannot be far above 2",
        "",
        "For a triangle mesh with `V` used vertices, `E` edges, `F` faces and `B` boundary",
        "edges, counting edge-face incidences gives `3F = 2E - B` when every edge is in one or",
        "two faces (an edge-manifold mesh), so Euler's formula `V - E + F = χ` becomes",
        "",
        "    F = 2V - 2χ - B,        and for a closed surface of genus g:  F = 2V - 4 + 4g.",
        "",
        "Boundaries (`B > 0`) only lower `F/V`; it rises above 2 only through handles, four",
        "faces per handle. The meshes above, checked against that identity:",
        "",
        "| data set | V (used) | E | F | B | χ | 2V − 2χ − B | F / V |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results.values():
        v, e, f, b, chi = r["vertices_used"], r["edges"], r["triangles"], r["edges_boundary"], r["euler"]
        lines.append(
            f"| {r['name']} | {_fmt_int(v)} | {_fmt_int(e)} | {_fmt_int(f)} | {_fmt_int(b)} | {chi:,} | "
            f"{_fmt_int(2 * v - 2 * chi - b)} | {f / v:.3f} |"
        )
    dragon = results.get("dragon")
    v = dragon["points"] if dragon else 22998
    target = 45.19
    f = target * v
    g = (f - 2 * v + 4) / 4
    lines += [
        "",
        f"A faces-per-point ratio of {target} (reported for the dragon in the hybrid method's",
        f"paper) on the {_fmt_int(v)} points of the dragon file above would mean {_fmt_int(f)}",
        f"triangles. A closed manifold through those points has `2V - 4 + 4g` of them, so it",
        f"would need `g = {_fmt_int(g)}` handles, {g / v:.1f} per point, and every vertex would",
        f"sit in `3F/V = {3 * target:.0f}` triangles on average instead of about 6. A mesh of",
        "a scanned surface, whose triangles join neighbouring samples, has nowhere near that",
        "many handles; such a count can only come from faces that are not a manifold surface",
        "(edges shared by more than two triangles, stacked or duplicated layers) or from",
        "counting the faces against a subsample of the points. A manifold mesh of `V` points",
        "has `F/V ≈ 2`, less with boundaries.",
        "",
    ]
    return lines


def write_markdown(results: dict[str, dict], path: Path, command: str) -> None:
    names = [n for n in CASES if n in results]
    lines = [
        "# Results",
        "",
        "The columns of the ball-pivoting method's results tables (points, scans, ball",
        "diameter, triangles, memory, I/O time, CPU time) plus faces per point, for the",
        "Stanford scans available in the shared data (see its `PROVENANCE.md`). Every case",
        "uses the default options. Regenerate this page and the pictures with:",
        "",
        "```sh",
        command,
        "```",
        "",
        f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        "| machine |  |",
        "| --- | --- |",
    ]
    lines += [f"| {k} | {v} |" for k, v in _machine()]
    lines += [
        "",
        "## Results table",
        "",
        "| data set | points | scans | diameter | triangles | memory (MiB) | I/O time (s) | CPU time (s) "
        "| wall time (s) | faces per point |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for n in names:
        r = results[n]
        diam = f"{r['diameter'] * 1000:.3g} mm" if r["diameter"] else "-"
        lines.append(
            f"| {n} | {_fmt_int(r['points'])} | {r['scans']} | {diam} | {_fmt_int(r['triangles'])} | "
            f"{r['peak_memory_mb']:.0f} | {r['io_time_s']:.2f} | {r['cpu_time_s']:.1f} | {r['wall_time_s']:.1f} | "
            f"{r['faces_per_point']:.3f} |"
        )
    lines += [
        "",
        "For comparison, the ball-pivoting paper (Bernardini et al. 1999) meshed the bunny's",
        "10 scans, 361 K points, into 710 K triangles: 1.97 faces per point.",
        "",
        "- *points*: the input points (all finite, all written as vertices); *faces per",
        "  point*: triangles / points, as in the papers (and as `meshcheck.py` counts it).",
        "- *diameter*: the first ball diameter, chosen from the point spacing (for a scan",
        "  set: from the spacing of the one-layer points, i.e. of a single scan); the passes",
        "  grow it by 1.5 up to 2.25 times.",
        "- *memory*: peak resident memory of the process (and its children), whole run.",
        "- *I/O time*: reading the input plus writing the mesh; *CPU time*: user + system",
        "  time of the whole run, both from the library's run statistics. Each case runs",
        "  in a fresh process, after an unmeasured run of the same case (so that compiling",
        "  the kernels is not counted).",
        "",
        "## Topology",
        "",
        "| data set | vertices used | boundary edges | boundary loops | non-manifold edges "
        "| orientation conflicts | duplicate faces | components | largest component | Euler χ | F-score |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for n in names:
        r = results[n]
        lines.append(
            f"| {n} | {r['vertices_used'] / r['points']:.2%} | {_fmt_int(r['edges_boundary'])} | "
            f"{_fmt_int(r['boundary_loops'])} | {r['edges_nonmanifold']} | {r['edges_orientation_conflict']} | "
            f"{r['faces_duplicate']} | {_fmt_int(r['components'])} | {r['largest_component']:.3%} | {r['euler']:,} | "
            f"{'-' if r.get('fscore') is None else format(r['fscore'], '.4f')} |"
        )
    lines += [
        "",
        "*F-score*: `meshcheck.py --truth` (from the shared tools) at one vertex spacing of the",
        "reference surface: the zippered bunny for the bunny cases, the input's own (VRIP) mesh",
        "for the dragon and the Buddha. Only the meshes' topology and this distance check are",
        "taken from outside the library.",
    ]
    scans = results.get("bunny_scans", {}).get("scan_reconstruction")
    if scans:
        lost = scans.get("not_inserted", {})
        lost_text = ", ".join(f"{k.replace('_', ' ')} {_fmt_int(v)}" for k, v in lost.items())
        lines += [
            "",
            "## The scan set",
            "",
            "`bunny_scans` is `hybrid-mesh`'s scan-set path (`hybrid_mesher.scans.mesh_scans`):",
            "the scans are placed by `bun.conf` (`P @ R + t`), their normals come from PCA over",
            "each scan's own points turned towards its scanner, one layer is kept where scans",
            "overlap (at each spot the points of the scan that saw it most squarely), ball",
            "pivoting meshes that layer, and the other points are then inserted into the",
            "surface they lie on.",
            "",
            f"- points meshed by ball pivoting (one layer): {_fmt_int(scans['points_one_layer'])}",
            f"- points inserted afterwards: {_fmt_int(scans['points_inserted'])}",
            f"- points left out: {_fmt_int(sum(lost.values()))} ({lost_text})",
            f"- time: normals {scans['normals_time_s']:.2f} s, one layer {scans['selection_time_s']:.2f} s, "
            f"pivoting and hole filling {scans['reconstruct_time_s']:.2f} s, insertion {scans['insert_time_s']:.2f} s",
            "",
            "`bunny_scans_merged` is what plain pivoting makes of the same points merged into one",
            "cloud: the default ball (from the merged spacing, half a scan's) falls between the",
            "interleaved scans and joins their layers with tunnels (the very negative Euler",
            "characteristic: thousands of handles) and leaves many holes.",
        ]
    lines += ["", "## Pictures", ""]
    for n in names:
        lines += [f"### {n}: {results[n]['title']}", "", f"![{n}](images/{n}.png)", ""]
    lines += [
        "Shaded with smooth normals; faces seen from behind (through a hole, or wrongly",
        "oriented) are drawn red. A red patch is a region meshed inside out, consistently with",
        "its neighbours but against the normals; the rotated ball, which could carry on along",
        "the far side of a thin part, takes a triangle only when two of its three vertex normals",
        "agree with it, so what remains red on the Buddha are small pieces at its thinnest",
        "parts. The scan-set path pivots without the rotated ball, its normals facing the",
        "scanners being reliable.",
        "",
    ]
    lines += _euler_note(results)
    path.write_text("\n".join(lines))


# --------------------------------------------------------------------------- driver


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=DEFAULT_CASES, help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--markdown", type=Path, default=REPO_ROOT / "docs" / "results.md")
    ap.add_argument("--images", type=Path, default=REPO_ROOT / "docs" / "images")
    ap.add_argument("--work", type=Path, default=DEFAULT_WORK, help="folder for the meshes")
    ap.add_argument("--json", type=Path, help="also write all measurements here")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case in this process
    ap.add_argument("--warm-up", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--unmeasured", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    args.images.mkdir(parents=True, exist_ok=True)
    if args.warm_up:
        _warm_up(args.work)
        return 0
    if args.case:
        result = run_case(args.case, args.work, args.images, measure=not args.unmeasured)
        print(RESULT_MARKER + json.dumps(result), flush=True)
        return 0

    names = [n.strip() for n in args.cases.split(",") if n.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown cases: {', '.join(unknown)}")
    missing = [n for n in names if not (SHARED_DATA / CASES[n][0]).is_file()]
    if missing:
        print(f"shared data missing for {', '.join(missing)} (looked in {SHARED_DATA})", file=sys.stderr)
        return 1
    here = [sys.executable, str(Path(__file__).resolve())]
    common = ["--work", str(args.work), "--images", str(args.images)]
    subprocess.run(here + common + ["--warm-up"], check=True)
    results: dict[str, dict] = {}
    for name in names:
        print(f"{name} ...", file=sys.stderr, flush=True)
        # once unmeasured: kernels the warm-up did not reach are compiled and cached here
        subprocess.run(here + common + ["--case", name, "--unmeasured"], check=True, capture_output=True)
        run = subprocess.run(here + common + ["--case", name], check=True, capture_output=True, text=True)
        line = [x for x in run.stdout.splitlines() if x.startswith(RESULT_MARKER)][-1]
        results[name] = json.loads(line[len(RESULT_MARKER) :])
        r = results[name]
        print(
            f"  {r['points']:,} points, {r['triangles']:,} triangles, {r['faces_per_point']:.3f} per point, "
            f"cpu {r['cpu_time_s']:.1f} s, {r['peak_memory_mb']:.0f} MiB",
            file=sys.stderr,
        )
    command = "python examples/results.py"
    if args.cases != DEFAULT_CASES:
        command += f" --cases {args.cases}"
    write_markdown(results, args.markdown, command)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.markdown} and {len(results)} pictures in {args.images}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
