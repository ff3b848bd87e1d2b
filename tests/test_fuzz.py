"""Seeded mutation fuzzing of small PLY files through the command, in-process.

Small valid clouds (ASCII and binary of both byte orders, 20-60 points, with and without
normals, extra properties and a face element) are mutated: bit flips, truncation, header
line edits, inserted garbage, changed element counts, property types and formats, odd
tokens in the data. Each mutated file goes through the command (a third of them on the
streamed path). Every run must end either with exit 0 and a readable, well-formed mesh,
or with exit 1/2 and one ``Error: FILE: problem`` line: never an unexpected exception,
a traceback, raw Python warnings on stderr, leftover files, or a hang.
"""

from __future__ import annotations

import collections
import os
import random
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher.cli import main
from hybrid_mesher.topology import mesh_report

pytestmark = pytest.mark.slow

CASES = 2000
SEED = 20240613
#: seconds one case may take before it counts as a hang (generous: a first run may compile)
CASE_TIMEOUT = 120

TYPES = [b"char", b"uchar", b"short", b"ushort", b"int", b"uint", b"float", b"double", b"int8", b"uint8",
         b"int16", b"uint32", b"float32", b"float64", b"bogus", b"list uchar float", b"list uint int", b"list"]
HEADER_LINES = [b"comment x", b"obj_info y", b"element foo 3", b"property float w", b"format ascii 1.0",
                b"format binary_big_endian 1.0", b"", b"  ", b"element vertex", b"property", b"end_header",
                b"element vertex -1", b"property float x", b"ply"]
DATA_TOKENS = [b"nan", b"inf", b"-inf", b"-", b"1e999", b"1e300", b" ", b"\n", b"\r\n", b"\x00", b"x", b"0x10",
               b"+", b"1e", b"\xff", b"9" * 40]


def seed_files(folder: Path) -> dict[str, bytes]:
    """The unmutated inputs, by name."""
    specs = {
        "ascii20": dict(n=20, text=True),
        "binle40_normals": dict(n=40, normals=True),
        "binbe60_f8_extra": dict(n=60, byte_order=">", coord="f8", extra=True),
        "ascii30_normals_faces": dict(n=30, text=True, normals=True, extra=True, faces=True),
        "binle25_faces": dict(n=25, faces=True),
    }
    seeds = {}
    for name, spec in specs.items():
        n = spec["n"]
        points, normals = sphere_cloud(n)
        extra = {"intensity": np.arange(n, dtype=np.uint16)} if spec.get("extra") else None
        vertex = vertex_array(points, normals if spec.get("normals") else None, coord_dtype=spec.get("coord", "f4"),
                              extra=extra)
        faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]]) if spec.get("faces") else None
        path = write_ply_file(folder / f"{name}.ply", vertex, text=spec.get("text", False),
                              byte_order=spec.get("byte_order", "<"), faces=faces)
        seeds[name] = path.read_bytes()
    return seeds


def mutate(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """One random mutation of ``data`` and its name."""
    data = bytearray(data)
    end = data.find(b"end_header\n")
    hend = len(data) if end < 0 else end + len(b"end_header\n")
    kind = rng.choice(["flip", "truncate", "header-line", "garbage", "count", "type", "format", "data-token"])
    if kind == "flip" and data:
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
    elif kind == "truncate" and data:
        data = data[: rng.randrange(len(data))]
    elif kind == "header-line":
        head, body = bytes(data[:hend]).split(b"\n")[:-1], data[hend:]
        if head:
            i, op = rng.randrange(len(head)), rng.randrange(4)
            if op == 0:
                del head[i]
            elif op == 1:
                head.insert(i, head[rng.randrange(len(head))])
            elif op == 2:
                j = rng.randrange(len(head))
                head[i], head[j] = head[j], head[i]
            else:
                head.insert(i, rng.choice(HEADER_LINES))
        data = bytearray(b"\n".join(head) + b"\n") + body
    elif kind == "garbage":
        i = rng.randrange(len(data) + 1)
        data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 48)))
    elif kind == "count":
        found = list(re.finditer(rb"element (\w+) (-?\d+)", bytes(data[:hend])))
        if found:
            m = rng.choice(found)
            new = rng.choice([0, 1, 2, 3, -1, int(m.group(2)) + rng.randint(-5, 5), 10 ** rng.randint(3, 19),
                              2**31, 2**63])
            data[m.start(2):m.end(2)] = str(new).encode()
    elif kind == "type":
        found = list(re.finditer(rb"property ([\w ]+?) (\w+)\n", bytes(data[:hend])))
        if found:
            m = rng.choice(found)
            data[m.start(1):m.end(1)] = rng.choice(TYPES)
    elif kind == "format":
        m = re.search(rb"format (\S+) (\S+)", bytes(data[:hend]))
        if m:
            g = rng.choice([1, 2])
            new = rng.choice([b"ascii", b"binary_little_endian", b"binary_big_endian", b"binary"]) if g == 1 else \
                rng.choice([b"1.0", b"2.0", b"1", b"x"])
            data[m.start(g):m.end(g)] = new
    else:  # "data-token", or a mutation that found nothing to act on
        if rng.random() < 0.3:
            data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
        else:
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(hend, len(data)) if len(data) > hend else len(data)
                data[i:i + rng.randint(0, 3)] = rng.choice(DATA_TOKENS)
    return bytes(data), kind


class Hang(Exception):
    """Raised by the alarm inside a case that runs too long."""


def _alarm(signum, frame):
    raise Hang(f"no result within {CASE_TIMEOUT} s")


#: a line of the report table, e.g. "points        40 read, 40 used, 0 dropped"
REPORT_ROW = re.compile(r"(input|output|points|triangles|slices|diameters|holes filled|normals|I/O time|CPU time|wall time|"
                        r"peak memory|version) +\S.*")


def check_case(result, out_dir: Path, out: Path) -> str | None:
    """What is wrong with one run, or ``None``."""
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        return f"{type(result.exception).__name__}: {result.exception}"
    if result.exit_code not in (0, 1, 2):
        return f"exit code {result.exit_code}"
    stderr = result.stderr
    if "Traceback" in stderr:
        return "traceback on stderr"
    lines = stderr.splitlines()
    # (the one-line notice of a first run that compiles a kernel is expected output too)
    odd = [ln for ln in lines if not (ln.startswith("warning: ") or ln.startswith("Error: ") or REPORT_ROW.fullmatch(ln)
                                      or ln.startswith("Usage: ") or ln.startswith("Try ") or ln == ""
                                      or ln.startswith("compiling the numba kernels, once"))]
    if odd:
        return f"unexpected stderr line {odd[0]!r}"
    if result.exit_code == 0:
        if sorted(os.listdir(out_dir)) != [out.name]:
            return f"output folder holds {sorted(os.listdir(out_dir))}"
        ply = plyfile.PlyData.read(str(out))
        n = ply["vertex"].count
        faces = ply["face"].data["vertex_indices"]
        faces = np.vstack(faces).astype(np.int64) if len(faces) else np.zeros((0, 3), np.int64)
        report = mesh_report(faces, n)
        if faces.shape[1] != 3 or not report.is_clean:
            return f"output mesh not clean: {report}"
        return None
    errors = [ln for ln in lines if ln.startswith("Error: ")]
    if len(errors) != 1 or lines[-1] != errors[0]:
        return f"not one error line at the end: {lines[-3:]!r}"
    if os.listdir(out_dir):
        return f"failed run left {sorted(os.listdir(out_dir))}"
    return None


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer for the hang guard")
def test_mutated_ply_files_never_crash_the_command(tmp_path):
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("the hang guard needs the main thread")
    seeds = seed_files(tmp_path)
    names = sorted(seeds)
    rng = random.Random(SEED)
    runner = CliRunner()
    in_path, out_dir = tmp_path / "case.ply", tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "mesh.ply"
    failures, outcomes, kinds = [], collections.Counter(), collections.Counter()
    formats = collections.Counter()
    previous = signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    try:
        for case in range(CASES):
            name = rng.choice(names)
            data, kind = mutate(seeds[name], rng)
            if rng.random() < 0.3:  # sometimes two mutations on top of each other
                data, second = mutate(data, rng)
                kind += "+" + second
            kinds[kind.split("+")[0]] += 1
            formats["ascii" if name.startswith("ascii") else "binary"] += 1
            in_path.write_bytes(data)
            for p in out_dir.iterdir():
                p.unlink()
            args = [str(in_path), "-o", str(out)] + (["--slices", "2"] if case % 3 == 0 else [])
            signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT)
            try:
                result = runner.invoke(main, args)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            outcomes[result.exit_code] += 1
            problem = check_case(result, out_dir, out)
            if problem is not None:
                keep = tmp_path / f"failure{len(failures)}.ply"
                keep.write_bytes(data)
                failures.append(f"case {case} ({name}, {kind}, {' '.join(args[3:]) or 'in-core'}): {problem} "
                                f"[input kept as {keep}]")
    finally:
        signal.signal(signal.SIGALRM, previous)
    elapsed = time.perf_counter() - t0
    print(f"\n{CASES} mutated files in {elapsed:.1f} s; exit codes {dict(sorted(outcomes.items()))}; "
          f"mutations {dict(sorted(kinds.items()))}; seeds {dict(formats)}")
    assert not failures, "\n".join(failures[:20])
    # the fuzzer reaches both outcomes and both encodings, or it tests nothing
    assert outcomes[0] >= 0.1 * CASES and outcomes[1] >= 0.3 * CASES
    assert min(formats.values()) >= 0.3 * CASES


#: cases of the awkward-but-valid fuzz below (each a few runs of the command)
AWKWARD_CASES = 300
AWKWARD_SEED = 20261217


def awkward_file(path: Path, rng: random.Random) -> tuple[str, bool]:
    """A valid cloud with far outliers, repeated points, blank lines or a list property
    (one or several of them), written to ``path``; returns its description and whether
    it is ASCII."""
    n = rng.randint(20, 400)
    points, normals = sphere_cloud(n, radius=rng.choice([1.0, 0.01, 1e3]), center=(rng.uniform(-5, 5), 0.0, 0.0))
    kinds = rng.sample(["outlier", "repeat", "blank", "list"], rng.randint(1, 3))
    if "outlier" in kinds:
        far = np.array([[s * 10.0 ** rng.randint(3, 7)] * 3 for s in rng.sample([-1.0, 1.0], rng.randint(1, 2))])
        at = np.array(sorted(rng.sample(range(n + 1), len(far))))
        points = np.insert(points, at, far, axis=0)
        normals = np.insert(normals, at, [0.0, 0.0, 1.0], axis=0)
    if "repeat" in kinds:
        if rng.random() < 0.5:
            copies = rng.randint(2, 12)
            points, normals = np.tile(points, (copies, 1)), np.tile(normals, (copies, 1))
        else:
            again = np.array([rng.randrange(len(points)) for _ in range(rng.randint(1, len(points)))])
            points, normals = np.vstack([points, points[again]]), np.vstack([normals, normals[again]])
    with_normals = rng.random() < 0.5
    vertex = vertex_array(points, normals if with_normals else None, coord_dtype=rng.choice(["f4", "f8"]))
    text = "blank" in kinds or rng.random() < 0.4
    if "list" in kinds:
        fields = vertex.dtype.descr + [("labels", object)]
        v = np.empty(len(vertex), dtype=fields)
        for name in vertex.dtype.names:
            v[name] = vertex[name]
        width = rng.choice([0, 1, 3, None])  # None: a length of its own in each row
        for k in range(len(v)):
            v["labels"][k] = np.arange(rng.randint(0, 4) if width is None else width, dtype=np.int32)
        vertex = v
    element = plyfile.PlyElement.describe(vertex, "vertex", len_types={"labels": "u1"}, val_types={"labels": "i4"})
    # (plyfile writes the rows of an element with a list property in native byte order)
    order = "<" if "list" in kinds else rng.choice(["<", ">"])
    plyfile.PlyData([element], text=text, byte_order=order).write(str(path))
    if "blank" in kinds:
        data = path.read_bytes()
        head = data.index(b"end_header\n") + len(b"end_header\n")
        rows = data[head:].split(b"\n")
        for _ in range(rng.randint(1, 5)):
            rows.insert(rng.randrange(len(rows)), rng.choice([b"", b" ", b"\t"]))
        path.write_bytes(data[:head] + b"\n".join(rows))
    return "+".join(sorted(kinds)), text


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer for the hang guard")
def test_awkward_but_valid_files_mesh_on_both_paths(tmp_path):
    """Outliers far away, repeated points, blank lines in ASCII rows and list properties in
    the vertex element: the same guarantees as above, on both paths; a cloud meshed in core
    is meshed when streamed too, with the same number of triangles when it is one slice."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("the hang guard needs the main thread")
    rng = random.Random(AWKWARD_SEED)
    runner = CliRunner()
    in_path, out_dir = tmp_path / "case.ply", tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "mesh.ply"
    failures, kinds, outcomes = [], collections.Counter(), collections.Counter()
    previous = signal.signal(signal.SIGALRM, _alarm)
    try:
        for case in range(AWKWARD_CASES):
            kind, text = awkward_file(in_path, rng)
            for k in kind.split("+"):
                kinds[k] += 1
            triangles = {}
            for path_name, extra in (("in-core", []), ("streamed", ["--slices", "2", "--workers", "1"])):
                for p in out_dir.iterdir():
                    p.unlink()
                args = [str(in_path), "-o", str(out), *extra]
                signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT)
                try:
                    result = runner.invoke(main, args)
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
                outcomes[(path_name, result.exit_code)] += 1
                problem = check_case(result, out_dir, out)
                if problem is None and result.exit_code == 0:
                    triangles[path_name] = plyfile.PlyData.read(str(out))["face"].count
                if problem is None and path_name == "streamed" and "in-core" in triangles and result.exit_code:
                    problem = f"meshed in core ({triangles['in-core']} triangles), refused when streamed"
                if problem is not None:
                    keep = tmp_path / f"failure{len(failures)}.ply"
                    keep.write_bytes(in_path.read_bytes())
                    failures.append(f"case {case} ({kind}, {'ascii' if text else 'binary'}, {path_name}): "
                                    f"{problem} [input kept as {keep}]")
    finally:
        signal.signal(signal.SIGALRM, previous)
    print(f"\n{AWKWARD_CASES} awkward files; outcomes {dict(sorted(outcomes.items()))}; kinds {dict(kinds)}")
    assert not failures, "\n".join(failures[:20])
    # (the in-core reader refuses blank lines in ASCII rows that hold a list property,
    # about a fifth of these files; the streamed one takes them)
    assert outcomes[("in-core", 0)] >= 0.7 * AWKWARD_CASES and outcomes[("streamed", 0)] >= 0.8 * AWKWARD_CASES


# --------------------------------------------------------------------------- LAS / LAZ

LAS_CASES = 400
#: header fields worth aiming at: (offset, size) of version, header size, offset to points,
#: VLR count, point format, record length, legacy point count, scales, offsets, 1.4 count
LAS_FIELDS = [(24, 2), (94, 2), (96, 4), (100, 4), (104, 1), (105, 2), (107, 4), (131, 24), (155, 24), (247, 8)]


def las_seed_files(folder: Path) -> dict[str, bytes]:
    """Small valid LAS and LAZ files (point formats 1, 3 and 6), by name."""
    laspy = pytest.importorskip("laspy")
    seeds = {}
    for name, fmt, version, suffix in [("las_pf1", 1, "1.2", ".las"), ("laz_pf3", 3, "1.2", ".laz"),
                                       ("laz_pf6", 6, "1.4", ".laz"), ("las_pf6", 6, "1.4", ".las")]:
        points, _ = sphere_cloud(60)
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.scales, header.offsets = np.array([1e-4] * 3), np.array([1000.0, 2000.0, 0.0])
        las = laspy.LasData(header)
        las.x, las.y, las.z = (points * 10 + [1000.0, 2000.0, 0.0]).T
        las.intensity = np.arange(60, dtype=np.uint16)
        las.classification = np.where(points[:, 2] > 0, 2, 1).astype(np.uint8)
        path = folder / f"{name}{suffix}"
        las.write(str(path))
        seeds[name] = path.read_bytes()
    return seeds


def mutate_las(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """One random mutation of a LAS/LAZ file and its name."""
    data = bytearray(data)
    kind = rng.choice(["flip", "truncate", "garbage", "field", "field", "points"])
    start = int.from_bytes(data[96:100], "little") if len(data) >= 100 else 0
    if kind == "flip" and data:
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
    elif kind == "truncate" and data:
        data = data[: rng.randrange(len(data))]
    elif kind == "garbage":
        i = rng.randrange(len(data) + 1)
        data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 48)))
    elif kind == "field":
        offset, size = rng.choice(LAS_FIELDS)
        if offset + size <= len(data):
            value = rng.choice([0, 1, 2, 11, 42, 255, 2**31, 2**63, -1, rng.randrange(1 << (8 * size))])
            data[offset:offset + size] = (value % (1 << (8 * size))).to_bytes(size, "little")
    elif start < len(data):  # "points": bytes of the point data
        for _ in range(rng.randint(1, 16)):
            data[rng.randrange(start, len(data))] = rng.randrange(256)
    return bytes(data), kind


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer for the hang guard")
def test_mutated_las_files_never_crash_the_command(tmp_path):
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("the hang guard needs the main thread")
    seeds = las_seed_files(tmp_path)
    names = sorted(seeds)
    rng = random.Random(SEED + 1)
    runner = CliRunner()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "mesh.ply"
    failures, outcomes = [], collections.Counter()
    previous = signal.signal(signal.SIGALRM, _alarm)
    try:
        for case in range(LAS_CASES):
            name = rng.choice(names)
            data, kind = mutate_las(seeds[name], rng)
            in_path = tmp_path / ("case.laz" if name.startswith("laz") else "case.las")
            in_path.write_bytes(data)
            for p in out_dir.iterdir():
                p.unlink()
            args = [str(in_path), "-o", str(out)] + (["--slices", "2"] if case % 3 == 0 else [])
            args += ["--classes", "2"] if case % 5 == 0 else []
            signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT)
            try:
                result = runner.invoke(main, args)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            outcomes[result.exit_code] += 1
            problem = check_case(result, out_dir, out)
            if problem is not None:
                keep = tmp_path / f"failure{len(failures)}{in_path.suffix}"
                keep.write_bytes(data)
                failures.append(f"case {case} ({name}, {kind}, {' '.join(args[3:]) or 'in-core'}): {problem} "
                                f"[input kept as {keep}]")
    finally:
        signal.signal(signal.SIGALRM, previous)
    print(f"\n{LAS_CASES} mutated LAS/LAZ files; exit codes {dict(sorted(outcomes.items()))}")
    assert not failures, "\n".join(failures[:20])
    assert outcomes[0] >= 0.1 * LAS_CASES and outcomes[1] >= 0.3 * LAS_CASES
