"""Bounded-memory runs of the streaming path: large generated clouds under ``--memory-limit``.

Each run is one ``hybrid-mesh CLOUD -o OUT --memory-limit LIMIT`` subprocess; its whole
process tree is sampled for RSS every 20 ms (psutil) and its ``ru_maxrss`` is read when
it is reaped (see ``benchmark.run_measured``). Each output is then checked with
``meshcheck.py``. The clouds are bumpy spheres from ``clouds.py`` (smooth, closed,
without normals unless the name ends in ``-normals``; ``-ascii`` writes ASCII PLY),
cached in ``--cache``.

With ``--invariance`` it also meshes real scans with ``--slices 1``, ``4`` and ``16``
(the same default options otherwise) and compares the outputs with the one-slice mesh:
boundary edges against ``1.02 x`` those of one slice ``+ 10``, face counts within 0.5 %.

Examples::

    python examples/streaming_runs.py --runs 10m,20m,2m-ascii --invariance --markdown docs/streaming.md
    python examples/streaming_runs.py --runs 1m --memory-limit 512MB
    python examples/streaming_runs.py --runs "" --invariance
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import benchmark  # noqa: E402  (the measuring helpers live there)
import clouds  # noqa: E402

logger = logging.getLogger("streaming_runs")

_RUN = re.compile(r"(\d+(?:\.\d+)?[km]?)((?:-normals|-ascii)*)", re.IGNORECASE)
FIELDS = ("faces", "edges_boundary", "edges_nonmanifold", "edges_orientation_conflict", "faces_duplicate")


def prepare(name: str, cache: Path) -> tuple[Path, int]:
    m = _RUN.fullmatch(name.lower())
    if not m:
        raise SystemExit(f"error: unknown run {name!r} (expected e.g. 10m, 2m-ascii, 1m-normals)")
    n = clouds.parse_count(m.group(1))
    flags = m.group(2) or ""
    path = clouds.ensure_bumpy_sphere(cache, n, normals="-normals" in flags, ascii="-ascii" in flags)
    return path, n


def run(name: str, args: argparse.Namespace) -> dict[str, Any]:
    path, n = prepare(name, args.cache)
    out = args.cache / f"{path.stem}_mesh.ply"
    stats_path = args.cache / f"{path.stem}_stats.json"
    cmd = benchmark._hybrid_command() + [str(path), "-o", str(out), "--memory-limit", args.memory_limit]
    cmd += ["--stats-json", str(stats_path)]
    cmd += shlex.split(args.hybrid_args)
    measured = benchmark.run_measured(cmd, args.cache / f"{path.stem}_run", timeout=args.timeout)
    row: dict[str, Any] = {
        "run": name,
        "points": n,
        "input_mb": round(path.stat().st_size / 2**20, 1),
        "status": measured.status,
        "wall_s": round(measured.wall_s, 1),
        # the reaped child's ru_maxrss is left out: on Linux it starts from this parent's own
        # peak (inherited through fork and exec), so it says nothing about the child
        "peak_rss_mib": round(measured.peak_rss_bytes / 2**20, 1),
        "sampled_peak_mib": round(measured.peak_rss_bytes / 2**20, 1),
    }
    if measured.status != "ok":
        row["error"] = measured.stderr_tail(3)
        return row
    stats = json.loads(stats_path.read_text())
    row["triangles"] = stats["triangles"]
    row["cpu_s"] = round(stats["cpu_time_s"], 1)
    row["reported_peak_mib"] = stats["peak_memory_mb"]
    row["peak_rss_mib"] = round(max(row["peak_rss_mib"], stats["peak_memory_mb"]), 1)
    check = benchmark.meshcheck(out, args.cache / f"{path.stem}_check", args)
    if check.get("check_status") == "ok":
        row.update({k: check.get(k) for k in FIELDS})
        row["checked_by"] = "meshcheck"
    else:
        logger.warning("%s: meshcheck %s (%s); counting with hybrid_mesher.topology",
                       name, check.get("check_status"), check.get("check_error"))
        row["checked_by"] = "topology"
    # meshcheck's duplicate key (a * n + b) * n + c overflows int64 beyond ~2 M vertices, and
    # meshcheck itself may not fit large meshes: the library's own counts, memory-mapped
    report = own_report_in_subprocess(out)
    row["faces_duplicate"] = report.faces_duplicate
    if row["checked_by"] == "topology":
        row.update(faces=report.faces, edges_boundary=report.edges_boundary,
                   edges_nonmanifold=report.edges_nonmanifold,
                   edges_orientation_conflict=report.edges_orientation_conflict)
    if not args.keep:
        out.unlink(missing_ok=True)
        stats_path.unlink(missing_ok=True)
    logger.info("%s", json.dumps(row))
    return row


#: real scans meshed at several slice counts (``--invariance``), under ``--data``
INVARIANCE_SCANS = {
    "bunny": "bunny/bun_zipper.ply",
    "lone-star": "lidar_lone_star/lone-star_local_f32.ply",
}
SLICE_COUNTS = (1, 4, 16)


def run_invariance(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Each scan with every slice count; counts from meshcheck, duplicates from the library."""
    rows = []
    for name, rel in INVARIANCE_SCANS.items():
        path = args.data / rel
        if not path.is_file():
            logger.warning("%s: %s not found; skipped", name, path)
            continue
        for k in SLICE_COUNTS:
            out = args.cache / f"{name}_slices{k}.ply"
            stats_path = args.cache / f"{name}_slices{k}_stats.json"
            cmd = benchmark._hybrid_command() + [str(path), "-o", str(out), "--slices", str(k)]
            cmd += ["--stats-json", str(stats_path)] + shlex.split(args.hybrid_args)
            measured = benchmark.run_measured(cmd, args.cache / f"{name}_slices{k}_run", timeout=args.timeout)
            row: dict[str, Any] = {"scan": name, "slices": k, "status": measured.status,
                                   "wall_s": round(measured.wall_s, 1)}
            if measured.status == "ok":
                stats = json.loads(stats_path.read_text())
                row["planned"] = stats.get("slices")
                check = benchmark.meshcheck(out, args.cache / f"{name}_slices{k}_check", args)
                row.update({f: check.get(f) for f in FIELDS[:-1]})
                row["faces_duplicate"] = own_report_in_subprocess(out).faces_duplicate
                if not args.keep:
                    out.unlink(missing_ok=True)
                    stats_path.unlink(missing_ok=True)
            else:
                row["error"] = measured.stderr_tail(3)
            logger.info("%s", json.dumps(row))
            rows.append(row)
    return rows


def invariance_markdown(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "",
        "## Slice invariance",
        "",
        "The same scan meshed in 1, 4 and 16 slices (`--slices K`, otherwise default options; "
        "normals estimated). Bars: boundary edges at most 1.02 × those of one slice + 10, "
        "faces within 0.5 % of one slice's, and no non-manifold edges, orientation "
        "conflicts or duplicate faces. A slice count can be planned lower than asked when "
        "the cores would be narrower than two overlap bands.",
        "",
        "| scan | --slices | planned | wall s | faces | faces vs 1 slice | boundary edges | "
        "bar | non-manifold | orientation conflicts | duplicate faces | status |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    one = {r["scan"]: r for r in rows if r["slices"] == 1 and r["status"] == "ok"}
    for r in rows:
        base = one.get(r["scan"])
        faces_vs = bar = ""
        if base and r["status"] == "ok":
            faces_vs = f"{100.0 * (r['faces'] / base['faces'] - 1.0):+.2f} %"
            limit = 1.02 * base["edges_boundary"] + 10
            bar = f"≤ {limit:,.0f} {'ok' if r['edges_boundary'] <= limit else 'missed'}"
        lines.append(
            f"| {r['scan']} | {r['slices']} | {_fmt(r.get('planned'))} | {r['wall_s']} | {_fmt(r.get('faces'))} | "
            f"{faces_vs} | {_fmt(r.get('edges_boundary'))} | {bar} | {_fmt(r.get('edges_nonmanifold'))} | "
            f"{_fmt(r.get('edges_orientation_conflict'))} | {_fmt(r.get('faces_duplicate'))} | {r['status']} |"
        )
    return lines


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def own_report(path: Path):
    """``hybrid_mesher.topology.mesh_report`` of a binary little-endian mesh written by
    ``hybrid-mesh`` (faces are ``uchar 3`` + three ``int``), its faces read memory-mapped."""
    import numpy as np

    from hybrid_mesher.topology import mesh_report

    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline().decode("ascii").strip()
            header.append(line)
            if line == "end_header":
                break
        offset = f.tell()
    counts, vertex_size, element = {}, 0, None
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1]
            counts[element] = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            vertex_size += _PLY_SIZES[words[1]]
    faces = np.memmap(path, dtype=[("n", "u1"), ("v", "<i4", (3,))], mode="r",
                      offset=offset + counts["vertex"] * vertex_size, shape=(counts["face"],))
    return mesh_report(np.asarray(faces["v"]), counts["vertex"])


def own_report_in_subprocess(path: Path):
    """:func:`own_report` in a child process, so that this process stays small (its peak
    would otherwise be inherited by the next run's ``ru_maxrss``)."""
    import subprocess
    from types import SimpleNamespace

    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); from streaming_runs import own_report; "
        "from pathlib import Path; print(json.dumps(own_report(Path(sys.argv[2])).__dict__))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(Path(__file__).resolve().parent), str(path)],
        capture_output=True, text=True, check=True,
    ).stdout
    return SimpleNamespace(**json.loads(out.strip().splitlines()[-1]))


def markdown(
    rows: list[dict[str, Any]], args: argparse.Namespace, command: str, invariance: list[dict[str, Any]] | None = None
) -> str:
    lines = [
        "# Bounded-memory streaming runs",
        "",
        f"Made by `{command}` on {datetime.date.today().isoformat()}.",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, "
        f"{round(_total_memory() / 2**30)} GiB RAM, Python {platform.python_version()}, {platform.system()}.",
        f"Memory limit: `--memory-limit {args.memory_limit}`. Peak RSS is the larger of the peak of the whole "
        "process tree sampled every 20 ms and the peak the command reports itself.",
        "",
        "| run | points | input MB | wall s | CPU s | peak RSS MiB | triangles | boundary edges | non-manifold | "
        "orientation conflicts | duplicate faces | status |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['points']:,} | {r['input_mb']} | {r['wall_s']} | {_fmt(r.get('cpu_s'))} | "
            f"{r['peak_rss_mib']} | {_fmt(r.get('triangles'))} | "
            + " | ".join(_fmt(r.get(k)) for k in FIELDS[1:])
            + f" | {r['status']} |"
        )
    lines += [
        "",
        "The clouds are bumpy spheres without normals (estimated per slice, each slice's "
        "orientation continuing its neighbour's from the middle slice outwards), generated by "
        "`examples/clouds.py`. The slices are sized from the limit (a baseline of 220 MiB, "
        "190 MiB more per extra worker process, plus 850 bytes per point held, core and "
        "overlap), so the peak follows the slice, "
        "not the cloud: the parent process holds per point only a byte for the used-vertex "
        "mask, and the vertices are copied to the output in chunks. Non-manifold edges and "
        "orientation conflicts are counted by `meshcheck.py` where it can load the mesh, "
        "duplicate faces by `hybrid_mesher.topology.mesh_report` (the checker's face key "
        "overflows beyond about two million vertices).",
    ]
    ratio = {r["run"]: r for r in rows if r["status"] == "ok"}
    if "10m" in ratio and "20m" in ratio:
        a, b = ratio["10m"], ratio["20m"]
        lines += [
            "",
            f"20 M against 10 M points: time × {b['wall_s'] / a['wall_s']:.2f} "
            f"(CPU × {b['cpu_s'] / a['cpu_s']:.2f}), peak memory × {b['peak_rss_mib'] / a['peak_rss_mib']:.2f}.",
        ]
    if invariance:
        lines += invariance_markdown(invariance)
    return "\n".join(lines) + "\n"


def _fmt(value: Any) -> str:
    return "" if value is None else f"{value:,}" if isinstance(value, int) else str(value)


def _total_memory() -> int:
    import psutil

    return psutil.virtual_memory().total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", default="10m,20m,2m-ascii", help="comma-separated clouds [%(default)s]")
    parser.add_argument("--memory-limit", default="1GB", help="passed to hybrid-mesh [%(default)s]")
    parser.add_argument("--cache", type=Path, default=benchmark.DEFAULT_CACHE, help="cloud and output folder")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run [%(default)s]")
    parser.add_argument("--check-timeout", type=float, default=1800.0, help="seconds per meshcheck [%(default)s]")
    parser.add_argument("--meshcheck", type=Path, default=benchmark.DEFAULT_MESHCHECK)
    parser.add_argument("--hybrid-args", default="", help="extra hybrid-mesh options")
    parser.add_argument("--keep", action="store_true", help="keep the output meshes")
    parser.add_argument("--markdown", type=Path, help="write the table to this file")
    parser.add_argument("--invariance", action="store_true", help="also mesh real scans in 1, 4 and 16 slices")
    parser.add_argument("--data", type=Path, default=benchmark.SHARED_DATA, help="folder of the real scans")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args.cache.mkdir(parents=True, exist_ok=True)
    if not args.meshcheck.is_file():
        parser.error(f"meshcheck not found: {args.meshcheck}")
    rows = []
    for name in [r.strip() for r in args.runs.split(",") if r.strip()]:
        t = time.perf_counter()
        rows.append(run(name, args))
        logger.info("%s done in %.0f s", name, time.perf_counter() - t)
    invariance = run_invariance(args) if args.invariance else []
    command = "python examples/streaming_runs.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    text = markdown(rows, args, command.strip(), invariance)
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    return 0 if all(r["status"] == "ok" for r in rows + invariance) else 1


if __name__ == "__main__":
    sys.exit(main())
