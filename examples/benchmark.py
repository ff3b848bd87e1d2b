"""Benchmark ``hybrid-mesh`` against the ball pivoting of Open3D and PyMeshLab.

Every tool runs in its own subprocess, one after the other, on the same clouds:

* ``hybrid``: the ``hybrid-mesh`` command, end to end (interpreter start included),
  with its default options (it chooses its ball diameters from the cloud);
* ``open3d``: Open3D's ``create_from_point_cloud_ball_pivoting`` with radii
  ``[r, 2r, 4r]``, after ``estimate_normals`` + ``orient_normals_consistent_tangent_plane``
  when the cloud has no normals;
* ``meshlab``: PyMeshLab's ``generate_surface_reconstruction_ball_pivoting``, run
  three times with ball radius ``r``, ``2r`` and ``4r`` (each pass keeps the faces of
  the previous one), after ``compute_normal_for_point_clouds`` when the cloud has no
  normals.

``r`` is ``--radius-factor`` (1.5) times the median nearest-neighbour distance of the
cloud, rounded to two significant digits (1.5 mm on the Stanford Bunny). The parent samples the RSS
of the child's whole process tree every 20 ms (psutil) and reads the child's
``ru_maxrss`` when it reaps it (``os.wait4``, the per-child form of
``getrusage(RUSAGE_CHILDREN)``). Each output is then checked by ``meshcheck.py --json``,
with ``--truth`` the surface a random cloud was sampled from.

The clouds (``examples/clouds.py``): *random* clouds, independent area-uniform samples
of a surface (``bunny-random-1m[-normals]`` from the bunny mesh, ``torus-random-200k``,
``torus-bands-200k``: any count can be given, e.g. ``torus-random-20k``), which are the
headline; *lattices*, the evenly spaced bumpy sphere (``1m``, ``1m-normals``, ``10m``),
which flatter ball pivoting; and the real scans (``bunny``, ``lidar``). A separate line
times the hole filling alone (``examples/hole_fill_benchmark.py``).

Open3D and PyMeshLab are imported only inside the peer subprocesses; a peer that is
not installed is skipped. Examples::

    python examples/benchmark.py --markdown docs/benchmarks.md
    python examples/benchmark.py --clouds torus-random-20k,bunny --tools hybrid --hole-fill 100k
    python examples/benchmark.py --clouds 1m --tools hybrid,meshlab --timeout 900 --hole-fill 0
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import importlib.util
import json
import logging
import os
import platform
import re
import resource
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

# Only the standard library at module level: the peer runners execute this file in
# their subprocess, and their time and memory should be those of the peer alone.

logger = logging.getLogger("benchmark")

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("HYBRID_MESHER_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
DEFAULT_CACHE = Path("/tmp/hybrid_mesher_bench")
DEFAULT_MESHCHECK = SHARED_DATA.parent / "tools" / "meshcheck.py"

#: the real scans: name -> path below the shared data folder
REAL_CLOUDS = {
    "bunny": "bunny/bun_zipper.ply",
    "lidar": "lidar_lone_star/lone-star_local_f32.ply",
}
#: small cloud for the unmeasured warm-up runs
WARMUP_CLOUD = REPO_ROOT / "examples" / "data" / "bunny_res3.ply"
#: the random clouds lead (the headline), then a lattice and the scans
DEFAULT_CLOUDS = "bunny-random-1m,bunny-random-1m-normals,torus-random-200k,torus-bands-200k,1m-normals,bunny,lidar"
#: the mesh the ``bunny-random`` clouds are sampled from, below the shared data folder
BUNNY_MESH = "bunny/bun_zipper.ply"
HOLE_FILL_SCRIPT = REPO_ROOT / "examples" / "hole_fill_benchmark.py"
TOOLS = ("hybrid", "open3d", "meshlab")
#: tool -> module that must be importable for the tool to run
PEER_MODULES = {"open3d": "open3d", "meshlab": "pymeshlab"}
#: the peers' ball radii, as multiples of the smallest one
RADIUS_STEPS = (1.0, 2.0, 4.0)
RESULT_MARKER = "BENCH_RESULT "
#: meshcheck fields collected for the table
CHECK_FIELDS = (
    "faces",
    "vertices",
    "edges_boundary",
    "edges_nonmanifold",
    "edges_orientation_conflict",
    "boundary_loops",
    "vertices_used_fraction",
)
#: meshcheck fields with ``--truth``, for the accuracy table
TRUTH_FIELDS = ("chamfer_over_diag", "hausdorff_over_diag", "fscore_at_spacing", "recall_at_spacing")
_MIB = 2**20
_SYNTHETIC = re.compile(r"(\d+(?:\.\d+)?[km]?)(-normals)?", re.IGNORECASE)
_RANDOM = re.compile(r"(bunny-random|torus-random|torus-bands)-(\d+(?:\.\d+)?[km]?)(-normals)?", re.IGNORECASE)
#: cloud kind -> how the markdown tables label it, in table order
KIND_LABELS = {"random": "random", "scan": "scan", "lattice": "lattice"}


# ---------------------------------------------------------------------------------
# peer runners (executed in the subprocess: ``benchmark.py _peer TOOL ...``)
# ---------------------------------------------------------------------------------


def _emit(result: dict[str, Any]) -> None:
    print(RESULT_MARKER + json.dumps(result), flush=True)


def _peer_open3d(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    import open3d as o3d

    res: dict[str, Any] = {"import_s": time.perf_counter() - t_start}
    t0 = time.perf_counter()
    pcd = o3d.io.read_point_cloud(args.input)
    res["read_s"] = time.perf_counter() - t0
    res["points"] = len(pcd.points)
    if len(pcd.points) == 0:
        raise SystemExit(f"{args.input}: Open3D read no points")
    if args.normals == "estimate" or not pcd.has_normals():
        t = time.perf_counter()
        pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamKNN(knn=args.k))
        res["normals_s"] = time.perf_counter() - t
        t = time.perf_counter()
        pcd.orient_normals_consistent_tangent_plane(args.k)
        res["orient_s"] = time.perf_counter() - t
        res["normals_source"] = "estimated"
    else:
        res["normals_source"] = "input"
    radii = o3d.utility.DoubleVector(args.radii)
    t = time.perf_counter()
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, radii)
    res["reconstruct_s"] = time.perf_counter() - t
    res["triangles"] = len(mesh.triangles)
    t = time.perf_counter()
    ok = o3d.io.write_triangle_mesh(
        args.output, mesh, write_ascii=False, compressed=False, write_vertex_colors=False, write_triangle_uvs=False
    )
    res["write_s"] = time.perf_counter() - t
    if not ok:
        raise SystemExit(f"{args.output}: Open3D could not write the mesh")
    res["total_s"] = time.perf_counter() - t0
    return res


def _peer_meshlab(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    import pymeshlab

    res: dict[str, Any] = {"import_s": time.perf_counter() - t_start}
    # PureValue was called AbsoluteValue before pymeshlab 2023.12
    absolute = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    t0 = time.perf_counter()
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(args.input)
    m = ms.current_mesh()
    if m.face_number() > 0:
        # MeshLab computes vertex normals from the faces of a mesh file (the bunny
        # is one): keep the points only, and their normals only if the file has them.
        kwargs = {"vertex_matrix": m.vertex_matrix()}
        if args.normals == "input":
            kwargs["v_normals_matrix"] = m.vertex_normal_matrix()
        ms.clear()
        ms.add_mesh(pymeshlab.Mesh(**kwargs))
        res["faces_dropped"] = True
    res["read_s"] = time.perf_counter() - t0
    res["points"] = ms.current_mesh().vertex_number()
    if args.normals == "estimate":
        t = time.perf_counter()
        # one filter estimates and orients (no separate orientation step)
        ms.compute_normal_for_point_clouds(k=args.k, smoothiter=0)
        res["normals_s"] = time.perf_counter() - t
        res["normals_source"] = "estimated"
    else:
        res["normals_source"] = "input"
    t = time.perf_counter()
    for radius in args.radii:
        # deletefaces=False: each larger ball continues from the previous faces
        ms.generate_surface_reconstruction_ball_pivoting(ballradius=absolute(radius), deletefaces=False)
    res["reconstruct_s"] = time.perf_counter() - t
    res["triangles"] = ms.current_mesh().face_number()
    t = time.perf_counter()
    ms.save_current_mesh(args.output, binary=True, save_vertex_color=False, save_vertex_quality=False)
    res["write_s"] = time.perf_counter() - t
    res["total_s"] = time.perf_counter() - t0
    return res


_PEERS = {"open3d": _peer_open3d, "meshlab": _peer_meshlab}


def _peer_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="benchmark.py _peer")
    parser.add_argument("tool", choices=sorted(_PEERS))
    parser.add_argument("input")
    parser.add_argument("output")
    parser.add_argument("--radii", required=True, type=lambda s: [float(v) for v in s.split(",")])
    parser.add_argument("--normals", choices=("input", "estimate"), required=True)
    parser.add_argument("--k", type=int, default=16)
    args = parser.parse_args(argv)
    _emit(_PEERS[args.tool](args))
    return 0


# ---------------------------------------------------------------------------------
# measuring a subprocess
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class Measured:
    """One subprocess run: how it ended, its wall time and its peak memory."""

    status: str  # "ok", "failed", "crashed", "timeout"
    returncode: int | None
    wall_s: float
    peak_rss_bytes: int  # largest sampled RSS sum over the process tree
    maxrss_bytes: int | None  # ru_maxrss of the reaped child; None when it may be the parent's
    samples: int
    stdout_path: str
    stderr_path: str

    def stderr_tail(self, lines: int = 1) -> str:
        try:
            text = Path(self.stderr_path).read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])


def _kill_tree(pid: int) -> None:
    import psutil

    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        children = []
    try:
        os.killpg(pid, signal.SIGKILL)  # the child leads its own session and group
    except OSError:
        pass
    for child in children:  # in case one left the group
        try:
            child.kill()
        except psutil.Error:
            pass


def run_measured(
    cmd: list[str], log_stem: Path, *, timeout: float, interval: float = 0.02, env: dict[str, str] | None = None
) -> Measured:
    """Run ``cmd``, sampling its process tree's RSS every ``interval`` s; kill it after ``timeout`` s.

    Standard output and error go to ``<log_stem>.out`` and ``<log_stem>.err``.
    """
    import psutil

    from hybrid_mesher.stats import TreeRss

    # appended, not with_suffix: "bunny.hybrid" and "bunny.open3d" must not share "bunny.out"
    out_path, err_path = log_stem.parent / (log_stem.name + ".out"), log_stem.parent / (log_stem.name + ".err")
    logger.info("$ %s", shlex.join(cmd))
    # Linux carries the high-water mark of the memory a child starts from (this
    # process's) into the child's ru_maxrss across fork and exec: below this process's
    # own peak, the child's figure says nothing about the child
    own_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1 if sys.platform == "darwin" else 1024)
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, start_new_session=True, env=env)
        try:
            root = psutil.Process(proc.pid)
            peak, samples, timed_out = 0, 0, False
            # (its descendants searched for now and then: a search reads every process of the
            # system, and at every sample would take a tenth of a core from the run measured)
            tree_rss = TreeRss(root)
            while True:
                peak = max(peak, tree_rss())
                samples += 1
                pid, wstatus, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() - t0 > timeout:
                    timed_out = True
                    _kill_tree(proc.pid)
                    pid, wstatus, usage = os.wait4(proc.pid, 0)
                    break
                time.sleep(interval)
        except BaseException:
            _kill_tree(proc.pid)
            proc.wait()
            raise
        wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(wstatus)
    proc.returncode = code  # reaped here: keep Popen from waiting again
    if timed_out:
        status = "timeout"
    elif code == 0:
        status = "ok"
    elif code < 0:
        status = "crashed"
    else:
        status = "failed"
    maxrss: int | None = usage.ru_maxrss * (1 if sys.platform == "darwin" else 1024)
    if maxrss <= own_peak:
        maxrss = None
    return Measured(status, code, wall, peak, maxrss, samples, str(out_path), str(err_path))


# ---------------------------------------------------------------------------------
# clouds
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class Cloud:
    name: str
    path: Path | None
    points: int = 0
    has_normals: bool = False
    spacing: float = 0.0
    radius: float = 0.0
    problem: str = ""
    kind: str = "scan"  # "random", "scan" or "lattice"
    truth: Path | None = None  # the surface it was sampled from, for meshcheck --truth

    @property
    def label(self) -> str:
        return f"{self.name} ({KIND_LABELS[self.kind]})"

    @property
    def radii(self) -> list[float]:
        return [_round_sig(self.radius * s, 6) for s in RADIUS_STEPS]


def _round_sig(value: float, digits: int) -> float:
    return float(f"{value:.{digits}g}")


def _clouds_module():
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    import clouds

    return clouds


def median_spacing(path: Path, *, max_points: int = 2_000_000, queries: int = 200_000) -> tuple[int, bool, float]:
    """Point count, presence of normals and median nearest-neighbour distance of a PLY cloud.

    Clouds of more than ``max_points`` are measured on the contiguous block of
    ``max_points`` in the middle of the file (on a Fibonacci-lattice sphere that is
    an equatorial band; on a scan, a run of neighbouring scan lines), querying its
    middle half only, so that the block's own border does not count.
    """
    import numpy as np
    import plyfile
    from scipy.spatial import cKDTree

    vertex = plyfile.PlyData.read(str(path), mmap="r")["vertex"]
    names = vertex.data.dtype.names
    n = len(vertex.data)
    has_normals = all(c in names for c in ("nx", "ny", "nz"))
    lo, hi = 0, n
    if n > max_points:
        lo = (n - max_points) // 2
        hi = lo + max_points
    block = np.column_stack([np.asarray(vertex.data[c][lo:hi], dtype=np.float64) for c in ("x", "y", "z")])
    block = block[np.isfinite(block).all(axis=1)]
    m = len(block)
    q = block[m // 4 : m - m // 4] if n > max_points else block
    q = q[:: max(1, len(q) // queries)]
    dist = cKDTree(block).query(q, k=2, workers=-1)[0][:, 1]
    return n, has_normals, float(np.median(dist))


def cloud_kind(name: str) -> str:
    """``"random"``, ``"scan"`` or ``"lattice"`` for a cloud name accepted by ``--clouds``."""
    key = name.lower()
    if key in REAL_CLOUDS:
        return "scan"
    return "random" if _RANDOM.fullmatch(key) else "lattice"


def prepare_clouds(names: list[str], cache: Path, data: Path, radius_factor: float) -> list[Cloud]:
    """Generate (or find in ``cache``) and measure the clouds; the random ones come first."""
    names = sorted(names, key=lambda name: cloud_kind(name) != "random")
    out = []
    for name in names:
        key = name.lower()
        kind = cloud_kind(name)
        truth = None
        if key in REAL_CLOUDS:
            path = data / REAL_CLOUDS[key]
            if not path.is_file():
                out.append(Cloud(name, None, problem=f"missing: {path}", kind=kind))
                continue
        elif kind == "random":
            m = _RANDOM.fullmatch(key)
            clouds = _clouds_module()
            n = clouds.parse_count(m.group(2))
            source = m.group(1)
            t = time.perf_counter()
            if source == "bunny-random":
                truth = data / BUNNY_MESH
                if not truth.is_file():
                    out.append(Cloud(name, None, problem=f"missing: {truth}", kind=kind))
                    continue
            else:
                truth = clouds.ensure_torus_truth(cache)
            path = clouds.ensure_random_cloud(cache, source, n, normals=bool(m.group(3)), mesh=truth)
            logger.info("%s: %s ready in %.1f s", name, path, time.perf_counter() - t)
        else:
            m = _SYNTHETIC.fullmatch(key)
            clouds = _clouds_module()
            n = clouds.parse_count(m.group(1))
            t = time.perf_counter()
            path = clouds.ensure_bumpy_sphere(cache, n, normals=bool(m.group(2)))
            logger.info("%s: %s ready in %.1f s", name, path, time.perf_counter() - t)
        n, has_normals, spacing = median_spacing(path)
        radius = _round_sig(radius_factor * spacing, 2)
        out.append(Cloud(name, path, n, has_normals, spacing, radius, kind=kind, truth=truth))
        logger.info("%s: %d points, normals %s, spacing %.4g, r %.4g", name, n, has_normals, spacing, radius)
    return out


# ---------------------------------------------------------------------------------
# running the tools
# ---------------------------------------------------------------------------------


def _hybrid_command() -> list[str]:
    # the console script installed with this interpreter, as in a virtual environment;
    # a version manager's shim found first on PATH would add its own start-up to the time
    beside = Path(sys.executable).parent / "hybrid-mesh"
    if beside.is_file() and os.access(beside, os.X_OK):
        return [str(beside)]
    exe = shutil.which("hybrid-mesh")
    return [exe] if exe else [sys.executable, "-m", "hybrid_mesher"]


def tool_command(tool: str, cloud: Cloud, output: Path, args: argparse.Namespace) -> list[str]:
    if tool == "hybrid":
        # default options: the command picks its own ball diameters from the cloud;
        # -v adds the line with the read / reconstruct / write times (stderr only)
        cmd = _hybrid_command() + [str(cloud.path), "-o", str(output), "-v"]
        return cmd + shlex.split(args.hybrid_args)
    return [
        sys.executable,
        str(Path(__file__).resolve()),
        "_peer",
        tool,
        str(cloud.path),
        str(output),
        "--radii",
        ",".join(f"{r:.6g}" for r in cloud.radii),
        "--normals",
        "input" if cloud.has_normals else "estimate",
        "--k",
        str(args.normal_k),
    ]


def _parse_peer_result(stdout_path: str) -> dict[str, Any]:
    try:
        lines = Path(stdout_path).read_text(errors="replace").splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if line.startswith(RESULT_MARKER):
            return json.loads(line[len(RESULT_MARKER) :])
    return {}


#: rows of the report table hybrid-mesh ends with, e.g. "points        1,889 read, ..."
_REPORT_POINTS = re.compile(r"^points +([0-9,]+) read,")
_REPORT_TRIANGLES = re.compile(r"^triangles +([0-9,]+) \(")
_REPORT_WALL = re.compile(r"^wall time +([0-9.]+) s\s*$")
_REPORT_DIAMETERS = re.compile(r"^diameters +(\S.*?)\s*$")
#: the -v line with the stage times, e.g. "(read 0.01 s, reconstruct 0.45 s, write 0.00 s)"
_STAGES = re.compile(r"\(read ([0-9.]+) s, reconstruct ([0-9.]+) s, write ([0-9.]+) s\)\s*$")


def _parse_hybrid_summary(stderr_path: str) -> dict[str, Any]:
    try:
        lines = Path(stderr_path).read_text(errors="replace").splitlines()
    except OSError:
        return {}
    out: dict[str, Any] = {}
    for line in reversed(lines):
        for key, pattern, kind in (("points", _REPORT_POINTS, int), ("triangles", _REPORT_TRIANGLES, int),
                                   ("total_s", _REPORT_WALL, float)):
            m = pattern.search(line)
            if m and key not in out:
                out[key] = kind(m.group(1).replace(",", ""))
        m = _REPORT_DIAMETERS.search(line)
        if m and "diameters" not in out:
            out["diameters"] = m.group(1)
        m = _STAGES.search(line)
        if m and "reconstruct_s" not in out:
            out.update(read_s=float(m.group(1)), reconstruct_s=float(m.group(2)), write_s=float(m.group(3)))
    return out


def meshcheck(mesh: Path, log_stem: Path, args: argparse.Namespace, truth: Path | None = None) -> dict[str, Any]:
    cmd = [sys.executable, str(args.meshcheck), str(mesh), "--json"]
    if truth is not None:
        cmd += ["--truth", str(truth)]
    run = run_measured(cmd, log_stem, timeout=args.check_timeout)
    if run.status != "ok":
        return {"check_status": run.status, "check_error": run.stderr_tail()}
    try:
        report = json.loads(Path(run.stdout_path).read_text().strip().splitlines()[-1])
    except (ValueError, IndexError) as e:
        return {"check_status": "failed", "check_error": f"unreadable meshcheck output: {e}"}
    out = {k: report.get(k) for k in CHECK_FIELDS}
    out.update({k: report[k] for k in TRUTH_FIELDS if k in report})
    out["check_status"] = "ok"
    out["check_s"] = round(run.wall_s, 3)
    return out


def warm_up(args: argparse.Namespace) -> None:
    """Run each tool once, unmeasured, on the small example cloud.

    The first run after an install compiles and caches ``hybrid_mesher``'s numba
    kernels (several seconds) and loads the peers' libraries from disk; neither
    belongs in the measurements.
    """
    path = WARMUP_CLOUD
    if not path.is_file():
        path = _clouds_module().ensure_bumpy_sphere(args.cache, 2000, normals=False)
    n, has_normals, spacing = median_spacing(path)
    cloud = Cloud("warmup", path, n, has_normals, spacing, _round_sig(args.radius_factor * spacing, 2))
    folder = args.cache / "warmup"
    folder.mkdir(parents=True, exist_ok=True)
    for tool in args.tools:
        module = PEER_MODULES.get(tool)
        if module and importlib.util.find_spec(module) is None:
            continue
        cmd = tool_command(tool, cloud, folder / f"{tool}.ply", args)
        run = run_measured(cmd, folder / tool, timeout=args.timeout)
        logger.info("warm-up %s: %s in %.2f s", tool, run.status, run.wall_s)
        if run.status != "ok":
            print(f"warning: warm-up run of {tool} {run.status}: {run.stderr_tail()}", file=sys.stderr)


def run_one(tool: str, cloud: Cloud, args: argparse.Namespace) -> dict[str, Any]:
    row: dict[str, Any] = {"cloud": cloud.name, "kind": cloud.kind, "points": cloud.points, "tool": tool}
    module = PEER_MODULES.get(tool)
    if module and importlib.util.find_spec(module) is None:
        row.update(status="skipped", note=f"{module} not installed")
        return row
    if tool != "hybrid" and cloud.points > args.peer_max_points:
        row.update(status="skipped", note=f"over --peer-max-points {args.peer_max_points:,}")
        return row
    out_dir, log_dir = args.cache / "out", args.cache / "logs"
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir.mkdir(parents=True, exist_ok=True)
    output = out_dir / f"{cloud.name}.{tool}.ply"
    output.unlink(missing_ok=True)  # never check a stale mesh
    cmd = tool_command(tool, cloud, output, args)
    row["command"] = shlex.join(cmd)
    run = run_measured(cmd, log_dir / f"{cloud.name}.{tool}", timeout=args.timeout)
    row.update(
        status=run.status,
        returncode=run.returncode,
        wall_s=round(run.wall_s, 3),
        peak_mb=round(run.peak_rss_bytes / _MIB, 1),
        maxrss_mb=None if run.maxrss_bytes is None else round(run.maxrss_bytes / _MIB, 1),
        rss_samples=run.samples,
    )
    inner = _parse_hybrid_summary(run.stderr_path) if tool == "hybrid" else _parse_peer_result(run.stdout_path)
    for key in ("total_s", "import_s", "read_s", "normals_s", "orient_s", "reconstruct_s", "write_s"):
        if key in inner:
            row[key] = round(float(inner[key]), 3)
    for key in ("triangles", "normals_source", "faces_dropped", "diameters"):
        if key in inner:
            row[key] = inner[key]
    if run.status == "timeout":
        row["note"] = f"killed after {args.timeout:g} s"
    elif run.status != "ok":
        what = f"signal {-run.returncode}" if run.status == "crashed" else f"exit {run.returncode}"
        row["note"] = f"{what}: {run.stderr_tail()}"[:300]
    if run.status == "ok" and not output.is_file():
        row.update(status="failed", note="no output file")
    if row["status"] == "ok":
        row.update(meshcheck(output, log_dir / f"{cloud.name}.{tool}.meshcheck", args, cloud.truth))
        if args.delete_outputs:
            output.unlink(missing_ok=True)
    print(_console_line(row), flush=True)
    return row


def run_hole_fill(points: int, args: argparse.Namespace) -> dict[str, Any]:
    """Run ``examples/hole_fill_benchmark.py`` in a subprocess and collect its result.

    Only its ``fill_holes`` call is timed (``fill_s``, ``loops_per_s``); ``wall_s`` and
    ``peak_mb`` also cover building the mesh and cutting the holes.
    """
    log_dir = args.cache / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(HOLE_FILL_SCRIPT), "--points", str(points), "--json"]
    run = run_measured(cmd, log_dir / "hole_fill", timeout=args.timeout)
    res: dict[str, Any] = {"points": points, "command": shlex.join(cmd)}
    res.update(_parse_peer_result(run.stdout_path))
    res.update(status=run.status, wall_s=round(run.wall_s, 3), peak_mb=round(run.peak_rss_bytes / _MIB, 1))
    if run.status == "ok" and "holes_filled" not in res:
        res["status"] = "failed"
    if res["status"] != "ok":
        res["note"] = run.stderr_tail()[:300]
    print(hole_fill_line(res), flush=True)
    return res


def hole_fill_line(res: dict[str, Any]) -> str:
    """``hole filling: N small loops, M filled, X loops/s`` (or why there is no figure)."""
    if res.get("status") != "ok":
        return f"hole filling: {res.get('status')} ({res.get('note', '')})"
    return (
        f"hole filling: {res['loops']:,} small loops, {res['holes_filled']:,} filled,"
        f" {res['loops_per_s']:,.0f} loops/s"
    )


# ---------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------

COLUMNS = [
    ("cloud", "cloud"),
    ("tool", "tool"),
    ("status", "status"),
    ("wall_s", "wall s"),
    ("total_s", "in-process s"),
    ("normals_s", "normals s"),
    ("orient_s", "orient s"),
    ("reconstruct_s", "reconstruct s"),
    ("peak_mb", "peak MB"),
    ("maxrss_mb", "maxrss MB"),
    ("faces", "triangles"),
    ("edges_boundary", "boundary edges"),
    ("boundary_loops", "boundary loops"),
    ("edges_nonmanifold", "non-manifold edges"),
    ("edges_orientation_conflict", "orientation conflicts"),
    ("vertices_used_fraction", "vertices used"),
]


def _cell(row: dict[str, Any], key: str) -> str:
    value = row.get(key)
    if key == "cloud" and row.get("kind") in KIND_LABELS:
        return f"{value} ({KIND_LABELS[row['kind']]})"
    if key == "faces" and value is None:
        value = row.get("triangles")
    if value is None:
        return "-"
    if key == "status" and value != "ok" and row.get("note"):
        return f"{value} ({row['note']})" if value == "skipped" else str(value)
    if isinstance(value, float):
        if key == "vertices_used_fraction":
            return f"{value:.6f}"
        return f"{value:.2f}" if key.endswith("_s") else f"{value:.0f}"
    if isinstance(value, int) and key != "returncode":
        return f"{value:,}"
    return str(value)


def _console_line(row: dict[str, Any]) -> str:
    return "  ".join(f"{label}={_cell(row, key)}" for key, label in COLUMNS)


def text_table(rows: list[dict[str, Any]]) -> str:
    header = [label for _, label in COLUMNS]
    body = [[_cell(r, key) for key, _ in COLUMNS] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


def markdown_table(header: list[str], body: list[list[str]], right: frozenset[int] | set[int] = frozenset()) -> str:
    align = ["---:" if i in right else "---" for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict[str, str]:
    import psutil

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else ()
    return {
        "CPU": cpu,
        "cores": f"{psutil.cpu_count(logical=True)} logical, {psutil.cpu_count(logical=False)} physical",
        "RAM": f"{psutil.virtual_memory().total / 2**30:.1f} GiB",
        "OS": platform.platform(),
        "Python": platform.python_version(),
        "numpy": _version("numpy"),
        "scipy": _version("scipy"),
        "numba": _version("numba"),
        "hybrid-mesher": _version("hybrid-mesher"),
        "open3d": _version("open3d"),
        "pymeshlab": _version("pymeshlab"),
        "load average at start (1/5/15 min)": " / ".join(f"{v:.2f}" for v in load) or "unknown",
    }


def _method(args: argparse.Namespace) -> str:
    f = f"{args.radius_factor:g}"
    radii = ", ".join(f"{args.radius_factor * k:g}" for k in RADIUS_STEPS)
    return f"""\
## Method

Each tool runs in its own subprocess, one run at a time, on the same PLY file.

- **hybrid**: the `hybrid-mesh` command end to end (the console script installed
  with the interpreter running the benchmark), interpreter start and imports
  included, with its default options (it chooses its ball diameters from the
  cloud's spacing; the clouds table shows them) and `-v` (for the stage times).
  Normals are the file's when it has them, otherwise the command estimates them.
  Each tool first runs once, unmeasured, on `examples/data/bunny_res3.ply`, so that
  `hybrid-mesh`'s compiled kernels are cached and the libraries are in the page
  cache, as in any run after the first.
- **open3d**: `open3d.io.read_point_cloud`; when the file has no normals,
  `estimate_normals(KDTreeSearchParamKNN(k))` then
  `orient_normals_consistent_tangent_plane(k)`; then
  `TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, [r, 2r, 4r])`; then
  `write_triangle_mesh` (binary).
- **meshlab**: PyMeshLab `load_new_mesh` (a file that also holds faces, like the
  bunny, is reduced to its points, since MeshLab would otherwise derive normals from
  those faces); when the file has no normals, `compute_normal_for_point_clouds(k)`
  (estimates and orients in one filter); then
  `generate_surface_reconstruction_ball_pivoting` three times with ball radius `r`,
  `2r` and `4r` (default clustering 20 % and crease angle 90 degrees; each pass
  keeps the faces of the previous one); then `save_current_mesh` (binary).

The peers are skipped on clouds of more than `--peer-max-points` (2 million by
default): Open3D needs about 2.5 GB and two minutes per million points without
normals here, MeshLab minutes per million.

`r` is {f} times the cloud's median nearest-neighbour distance (`--radius-factor`),
rounded to two significant digits: the peers' radii are {radii} times the median
spacing. `k` is the number of neighbours for normal estimation (16, as `hybrid-mesh`
uses). On a random cloud the median nearest-neighbour distance is about half the
mean spacing of a lattice of the same density, so the same factor gives a smaller
ball relative to the gaps a ball must cross.

Clouds (`examples/clouds.py`, float32 binary PLY, cached in `--cache`):

- **random** (the headline): independent, area-uniform random samples of a surface,
  from a seeded generator. `bunny-random-N`: faces of the Stanford Bunny mesh
  (`bunny/bun_zipper.ply`) chosen with probability proportional to their area,
  uniform barycentric coordinates; `-normals`: each sample carries its face's unit
  normal. `torus-random-N`: a torus of radii 1 and 0.35 (angles drawn uniformly and
  kept with probability proportional to the area element). `torus-bands-N`: the same
  torus cut into 8 equal sectors around its axis, every other sector sampled at a
  quarter of the density of the others (N points in all). The torus clouds have no
  normals: every tool estimates them. Each mesh of a random cloud is also compared with
  the surface sampled (`meshcheck.py --truth`: the bunny mesh, or a 512 x 192
  triangulation of the torus).
- **lattice**: a bumpy sphere of radius 1 (a Fibonacci lattice with a small
  deterministic jitter, radius varying by up to 6 %), with exact normals in the
  `-normals` variants. Evenly spaced points are the easy case for ball pivoting.
- **scan**: the real scans `bunny` (the vertices of `bun_zipper.ply`) and `lidar`.

Columns:

- **wall s**: wall time of the subprocess, from start to exit (interpreter start,
  imports, reading, meshing, writing), measured by the parent.
- **in-process s**: reading + normals + meshing + writing, measured inside the
  process (for `hybrid-mesh`, the wall time of its end-of-run report).
- **normals s**, **orient s**: the peers' normal estimation and orientation, only
  when the file has no normals (MeshLab does both in one filter).
- **reconstruct s**: for the peers, the ball-pivoting call(s) alone; for
  `hybrid-mesh`, its `reconstruct` stage (from the `-v` output), which also holds its
  normal estimation when the file has no normals, and the hole filling.
- **peak MB**: largest sum of RSS over the subprocess and its descendants, sampled
  every 20 ms with psutil. **maxrss MB**: the child's `ru_maxrss` (from `wait4`),
  a cross-check that catches peaks between two samples; `-` when it is not above the
  harness's own peak, since Linux starts a child's `ru_maxrss` from the memory of the
  process that started it. Both include the interpreter
  and the imported libraries, which dominate on small clouds (on a 20k-point cloud
  about 190 MB for `hybrid-mesh`, 250 MB for Open3D and 90 MB for PyMeshLab).
- **triangles** ... **vertices used**: from `meshcheck.py --json` on the output:
  `faces`, `edges_boundary`, `boundary_loops`, `edges_nonmanifold` (edges in more
  than two faces), `edges_orientation_conflict` (directed edges used twice) and
  `vertices_used_fraction` (vertices in at least one face).
- Accuracy: `meshcheck.py --truth`: 200,000 random points on the mesh and on the
  true surface each; chamfer (mean of the two mean distances) and Hausdorff distance
  over the diagonal of the true surface's bounding box; F-score and recall at a
  threshold of the true mesh's median vertex spacing.

Hole filling (`examples/hole_fill_benchmark.py`): the `--hole-fill` point bumpy-sphere
lattice is triangulated as the convex hull of its directions (closed, oriented), then
small holes are cut at random, each its own simple loop of 3 to 24 edges with a ring of
untouched vertices around it: single faces, vertex stars, the stars of an edge's two
ends, and two-ring disks. Only `hybrid_mesher.holes.fill_holes(points, normals, faces,
max_hole_edges=24)` is timed, after an unmeasured call on a small mesh; loops/s is
loops filled divided by that time.

Ratios: hybrid's wall time (the whole `hybrid-mesh` process) over Open3D's own work:
its ball pivoting alone on a cloud with normals; normal estimation, orientation and
ball pivoting on a cloud without. The whole-process ratio and the peak-memory ratio
are beside it.
"""


def _ok(rows: list[dict[str, Any]], cloud: str, tool: str) -> dict[str, Any] | None:
    for r in rows:
        if r.get("cloud") == cloud and r.get("tool") == tool and r.get("status") == "ok":
            return r
    return None


def _ratio(a: Any, b: Any) -> str:
    return f"{a / b:.2f}" if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b > 0 else "-"


def open3d_work_s(row: dict[str, Any], has_normals: bool) -> float | None:
    """Open3D's own work: ball pivoting, plus normal estimation and orientation when the file has no normals."""
    keys = ("reconstruct_s",) if has_normals else ("normals_s", "orient_s", "reconstruct_s")
    if any(row.get(k) is None for k in keys):
        return None
    return float(sum(row[k] for k in keys))


def accuracy_section(rows: list[dict[str, Any]]) -> list[str]:
    body = [
        [
            _cell(r, "cloud"),
            r["tool"],
            f"{r['chamfer_over_diag']:.3g}",
            f"{r['hausdorff_over_diag']:.3g}",
            f"{r['fscore_at_spacing']:.4f}" if r.get("fscore_at_spacing") is not None else "-",
            f"{r['recall_at_spacing']:.4f}" if r.get("recall_at_spacing") is not None else "-",
        ]
        for r in rows
        if r.get("chamfer_over_diag") is not None
    ]
    if not body:
        return []
    return [
        "## Accuracy against the sampled surface",
        "",
        markdown_table(
            ["cloud", "tool", "chamfer / diagonal", "Hausdorff / diagonal", "F-score", "recall"], body, right={2, 3, 4, 5}
        ),
        "",
    ]


def ratio_section(rows: list[dict[str, Any]], clouds: list[Cloud]) -> list[str]:
    """Hybrid against Open3D on each random cloud, and a random cloud against the lattice of its size."""
    body = []
    for c in clouds:
        h, o = _ok(rows, c.name, "hybrid"), _ok(rows, c.name, "open3d")
        if c.kind != "random" or h is None:
            continue
        work = open3d_work_s(o, c.has_normals) if o else None
        body.append(
            [
                c.label,
                "BPA" if c.has_normals else "normals + orientation + BPA",
                f"{h['wall_s']:.2f}",
                "-" if work is None else f"{work:.2f}",
                _ratio(h["wall_s"], work),
                _ratio(h["wall_s"], o and o.get("wall_s")),
                _ratio(h.get("peak_mb"), o and o.get("peak_mb")),
            ]
        )
    pairs = []
    for c in clouds:
        m = _RANDOM.fullmatch(c.name.lower())
        if not m or m.group(1) != "bunny-random" or not m.group(3):
            continue
        lattice = next((d for d in clouds if d.kind == "lattice" and d.name.lower() == f"{m.group(2)}-normals"), None)
        if lattice is None:
            continue
        for tool in ("hybrid", "open3d"):
            r, l = _ok(rows, c.name, tool), _ok(rows, lattice.name, tool)
            if r and l:
                pairs.append([tool, c.label, lattice.label, f"{r['wall_s']:.2f}", f"{l['wall_s']:.2f}",
                              _ratio(r["wall_s"], l["wall_s"])])
    if not body and not pairs:
        return []
    out = ["## Ratios", ""]
    if body:
        out += [
            "hybrid-mesh's whole run against Open3D on each random cloud (below 1: hybrid-mesh is faster",
            "or smaller).",
            "",
            markdown_table(
                ["cloud", "Open3D work timed", "hybrid wall s", "Open3D work s", "hybrid wall / Open3D work",
                 "hybrid wall / Open3D wall", "hybrid peak / Open3D peak"],
                body,
                right={2, 3, 4, 5, 6},
            ),
            "",
        ]
    if pairs:
        out += [
            "Random samples against the lattice of the same size, both with normals (wall time of the",
            "whole process):",
            "",
            markdown_table(["tool", "random cloud", "lattice", "random wall s", "lattice wall s", "random / lattice"],
                           pairs, right={3, 4, 5}),
            "",
        ]
    return out


def hole_fill_section(args: argparse.Namespace) -> list[str]:
    res = getattr(args, "hole_fill_result", None)
    if not res:
        return []
    out = ["## Hole filling", "", f"**{hole_fill_line(res)}**", ""]
    if res.get("status") == "ok":
        kinds = ", ".join(f"{v:,} {k}" for k, v in res.get("kinds", {}).items())
        out += [
            markdown_table(
                ["sphere points", "faces with holes", "loops", "loop edges", "filled", "fill_holes s", "loops/s",
                 "loops left", "process wall s", "process peak MB"],
                [[f"{res['points']:,}", f"{res['faces']:,}", f"{res['loops']:,}",
                  f"{res['loop_edges_min']}-{res['loop_edges_max']}", f"{res['holes_filled']:,}",
                  f"{res['fill_s']:.2f}", f"{res['loops_per_s']:,.0f}", f"{res['loops_left']:,}",
                  f"{res['wall_s']:.1f}", f"{res['peak_mb']:.0f}"]],
                right=set(range(10)),
            ),
            "",
            f"Holes cut: {kinds}. The process time and memory also cover building the mesh and",
            "cutting the holes; only `fill_holes` is in the loops/s.",
            "",
        ]
    return out


def write_markdown(
    path: Path, rows: list[dict[str, Any]], clouds: list[Cloud], info: dict[str, str], command: str, args
) -> None:
    parts = ["# Benchmarks", ""]
    if args.note:
        parts += [f"**{args.note}**", ""]
    parts += [
        "`hybrid-mesh` against the ball pivoting of Open3D and PyMeshLab on the same clouds.",
        "The random clouds (independent random samples of a surface) are the headline; the",
        "lattices (evenly spaced points, the easy case for ball pivoting) and the real scans",
        "follow. Regenerate this page with the command below (choose clouds with `--clouds`,",
        f"e.g. `--clouds {DEFAULT_CLOUDS}`, the default).",
        "",
        "## Run",
        "",
        "```sh",
        command,
        "```",
        "",
        f"Date: {time.strftime('%Y-%m-%d %H:%M %Z')}.",
        "",
        markdown_table(["machine", ""], [[k, v] for k, v in info.items()]),
        "",
        "## Clouds and parameters",
        "",
    ]
    chosen = {r["cloud"]: r["diameters"] for r in rows if r.get("tool") == "hybrid" and r.get("diameters")}
    body = []
    for c in clouds:
        if c.path is None:
            body.append([c.label, c.problem, "-", "-", "-", "-", "-", "-"])
            continue
        try:
            shown = str(c.path.relative_to(SHARED_DATA))
        except ValueError:
            shown = c.path.name
        body.append(
            [
                c.label,
                f"`{shown}`",
                f"{c.points:,}",
                "yes" if c.has_normals else "no",
                f"{c.spacing:.4g}",
                f"{c.radius:.4g}",
                ", ".join(f"{r:.4g}" for r in c.radii),
                chosen.get(c.name, "-"),
            ]
        )
    parts += [
        markdown_table(
            ["cloud", "file", "points", "normals", "median spacing", "r", "peer radii", "hybrid diameters (its choice)"],
            body,
            right={2, 4, 5},
        ),
        "",
        "Random clouds: independent area-uniform samples of the bunny mesh or of a torus;",
        "lattices: the evenly spaced bumpy sphere (see Method).",
        "",
        "## Results",
        "",
        markdown_table(
            [label for _, label in COLUMNS],
            [[_cell(r, key) for key, _ in COLUMNS] for r in rows],
            right=set(range(3, len(COLUMNS))),
        ),
        "",
    ]
    parts += accuracy_section(rows) + ratio_section(rows, clouds) + hole_fill_section(args)
    notes = [r for r in rows if r.get("status") not in ("ok", "skipped") and r.get("note")]
    notes += [r for r in rows if r.get("check_status") not in (None, "ok")]
    if notes:
        parts += ["Failures:", ""]
        for r in notes:
            text = r.get("note") or f"meshcheck {r.get('check_status')}: {r.get('check_error', '')}"
            parts.append(f"- {r['cloud']} / {r['tool']}: {r['status']}: {text}")
        parts.append("")
    if args.hybrid_args:
        parts += [f"Extra `hybrid-mesh` options: `{args.hybrid_args}`.", ""]
    parts += [_method(args)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))


# ---------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------


def _split_list(text: str, allowed: tuple[str, ...] | None, what: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"no {what} given")
    for item in items:
        if allowed is not None and item not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {what} {item!r} (choose from {', '.join(allowed)})")
        if allowed is None and item.lower() not in REAL_CLOUDS:
            m = _SYNTHETIC.fullmatch(item)
            r = _RANDOM.fullmatch(item)
            try:
                if not (m or r):
                    raise ValueError("not a count")
                _clouds_module().parse_count(m.group(1) if m else r.group(2))
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"unknown cloud {item!r}: {', '.join(REAL_CLOUDS)}, a random cloud like bunny-random-1m-normals,"
                    " torus-random-200k, torus-bands-200k, or a lattice count like 200k, 1m, 10m-normals"
                ) from None
    return items


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Benchmark hybrid-mesh against Open3D and PyMeshLab ball pivoting.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--clouds",
        default=DEFAULT_CLOUDS,
        type=lambda s: _split_list(s, None, "cloud"),
        help="comma-separated: random clouds bunny-random-N, torus-random-N, torus-bands-N (N a count "
        "like 20k or 1m; bunny-random-N-normals with face normals), lattices given by their point count "
        "(200k, 1m, 10m; add -normals for exact normals), and the scans bunny, lidar",
    )
    p.add_argument(
        "--hole-fill", default="1m", metavar="POINTS",
        help="points of the sphere of the hole-filling line (examples/hole_fill_benchmark.py); 0 to skip it",
    )
    p.add_argument(
        "--tools", default=",".join(TOOLS), type=lambda s: _split_list(s, TOOLS, "tool"), help="tools to run"
    )
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per run before the process tree is killed")
    p.add_argument(
        "--peer-max-points", type=int, default=2_000_000,
        help="skip the peers on larger clouds (Open3D needs over 2 GB and minutes per million points) [%(default)s]",
    )
    p.add_argument("--check-timeout", type=float, default=1800.0, help="seconds per meshcheck run")
    p.add_argument("--hybrid-args", default="", help="extra hybrid-mesh options, as one shell-quoted string")
    p.add_argument("--radius-factor", type=float, default=1.5, help="peers' smallest ball radius / median spacing")
    p.add_argument("--normal-k", type=int, default=16, help="neighbours for the peers' normal estimation")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="synthetic clouds, outputs and logs")
    p.add_argument("--data", type=Path, default=SHARED_DATA, help="folder of the real scans")
    p.add_argument("--meshcheck", type=Path, default=DEFAULT_MESHCHECK, help="mesh checker script")
    p.add_argument("--markdown", type=Path, help="write the report as a markdown page")
    p.add_argument("--json", type=Path, help="write all measurements as JSON")
    p.add_argument("--note", default="", help="a line shown in bold at the top of the markdown page")
    p.add_argument(
        "--no-warmup", action="store_true", help="skip the unmeasured first run of each tool on a tiny cloud"
    )
    p.add_argument("--delete-outputs", action="store_true", help="remove each output mesh once checked")
    p.add_argument("-v", "--verbose", action="store_true", help="log the commands and progress")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_peer"]:
        return _peer_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    if not args.meshcheck.is_file():
        print(f"error: meshcheck not found: {args.meshcheck}", file=sys.stderr)
        return 2
    hole_fill_points = 0
    if args.hole_fill.strip() not in ("0", ""):
        try:
            hole_fill_points = _clouds_module().parse_count(args.hole_fill)
        except ValueError as e:
            print(f"error: --hole-fill: {e}", file=sys.stderr)
            return 2
    args.cache.mkdir(parents=True, exist_ok=True)
    command = "python " + shlex.join([os.path.relpath(__file__, os.getcwd())] + argv)
    info = machine_info()
    clouds = prepare_clouds(args.clouds, args.cache, args.data, args.radius_factor)
    if not args.no_warmup:
        warm_up(args)
    rows: list[dict[str, Any]] = []
    for cloud in clouds:
        if cloud.path is None:
            print(f"{cloud.name}: {cloud.problem}", file=sys.stderr)
            rows += [{"cloud": cloud.name, "tool": t, "status": "skipped", "note": cloud.problem} for t in args.tools]
            continue
        for tool in args.tools:
            rows.append(run_one(tool, cloud, args))
    # the hole filling is hybrid-mesh's own: no line when hybrid is not among the tools
    run_fill = hole_fill_points and "hybrid" in args.tools
    args.hole_fill_result = run_hole_fill(hole_fill_points, args) if run_fill else None
    if hasattr(os, "getloadavg"):
        info["load average at end (1/5/15 min)"] = " / ".join(f"{v:.2f}" for v in os.getloadavg())
    print()
    print(text_table(rows))
    if args.hole_fill_result:
        print(hole_fill_line(args.hole_fill_result))
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "command": command,
                    "machine": info,
                    "clouds": [
                        dataclasses.asdict(c) | {"path": str(c.path), "truth": c.truth and str(c.truth), "radii": c.radii}
                        for c in clouds
                    ],
                    "runs": rows,
                    "hole_fill": args.hole_fill_result,
                },
                indent=1,
            )
        )
    if args.markdown:
        write_markdown(args.markdown, rows, clouds, info, command, args)
        print(f"\nwrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
