"""The compiled kernels on a first run: what gets compiled, what is said, and a cache that cannot be written.

The first-run tests start a fresh interpreter on a copy of the package without any
cache, in which every numba cache folder is made unwritable (writing the test file that
numba and the package write into a cache folder fails, as on a read-only installation
with an unwritable home; CI runs as root, where permissions cannot simulate that), and count the compilations through numba's event
API (``numba.core.event``).
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner

from helpers import EXAMPLE_CLOUD

import hybrid_mesher
from hybrid_mesher.cli import main
from hybrid_mesher.kernels import CompileReport, compile_report, dispatcher_cache_folder, dispatcher_is_cached

# Runs the command in a fresh interpreter with every numba cache folder unwritable and
# writes the compilations, per kernel, as JSON.
_DRIVER = textwrap.dedent(
    """
    import collections, json, sys, tempfile
    import numba.core.event as event

    def unwritable(*args, dir=None, **kwargs):
        raise PermissionError(13, "Permission denied", dir)

    # how numba (and the package) tell whether a cache folder can be written
    tempfile.TemporaryFile = unwritable
    compiled = collections.Counter()

    class Count(event.Listener):
        def on_start(self, ev):
            f = ev.data["dispatcher"].py_func
            compiled[f.__module__ + "." + f.__qualname__] += 1

        def on_end(self, ev):
            pass

    event.register("numba:compile", Count())
    from hybrid_mesher.cli import main

    try:
        main(sys.argv[2:], prog_name="hybrid-mesh")
    except SystemExit as e:
        code = e.code
    with open(sys.argv[1], "w") as f:
        json.dump({"code": code, "compiled": compiled}, f)
    """
)


def _with_radial_normals(src: Path, dst: Path) -> None:
    """The example cloud with normals pointing away from its centroid (any normals do: which
    kernels compile does not depend on their values)."""
    vertex = plyfile.PlyData.read(str(src))["vertex"].data
    xyz = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)
    n = xyz - xyz.mean(axis=0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = np.empty(len(vertex), vertex.dtype.descr + [("nx", "f4"), ("ny", "f4"), ("nz", "f4")])
    for name in vertex.dtype.names:
        out[name] = vertex[name]
    out["nx"], out["ny"], out["nz"] = n.T
    plyfile.PlyData([plyfile.PlyElement.describe(out, "vertex")]).write(str(dst))


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """The example cloud with normals, ``--max-hole 0``, on a cache-less copy of the package
    where nothing can be cached: (exit code, stderr, compilations per kernel, work folder)."""
    work = tmp_path_factory.mktemp("first_run")
    shutil.copytree(Path(hybrid_mesher.__file__).parent, work / "src" / "hybrid_mesher", ignore=shutil.ignore_patterns("__pycache__"))
    cloud = work / "bunny_normals.ply"
    _with_radial_normals(EXAMPLE_CLOUD, cloud)
    (work / "driver.py").write_text(_DRIVER)
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["PYTHONPATH"] = str(work / "src")
    result = subprocess.run(
        [sys.executable, str(work / "driver.py"), str(work / "counts.json"), str(cloud), "-o", str(work / "mesh.ply"), "--max-hole", "0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=work,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr
    record = json.loads((work / "counts.json").read_text())
    return record["code"], result.stderr, record["compiled"], work


def test_first_run_compiles_neither_normals_nor_hole_filling(first_run):
    _, _, compiled, _ = first_run
    modules = {name.rsplit(".", 1)[0] for name in compiled}
    assert "hybrid_mesher.pivot.passes" in modules  # the pivot was compiled, from nothing
    # (the packages' modules, the boundary walk of hole filling in topology)
    assert not {m for m in modules if m.startswith(("hybrid_mesher.normals", "hybrid_mesher.holes"))}
    assert "hybrid_mesher.topology._walk_cycles" not in compiled
    # (the point-insertion kernels, shared with scan sets, compile when some point was left
    # unreached: inserting those is a stage of every in-core run)


def test_first_run_compiles_each_kernel_once(first_run):
    _, _, compiled, _ = first_run
    pivot = {name: n for name, n in compiled.items() if name.startswith("hybrid_mesher.pivot.")}
    assert len(pivot) >= 20  # (the pivot's kernels and helpers)
    # one specialisation per kernel and helper, in every module (pivot, geometry, hashing,
    # insertion): call sites agree on their integer types
    ours = {name: n for name, n in compiled.items() if name.startswith("hybrid_mesher.")}
    assert {name: n for name, n in ours.items() if n != 1} == {}


def test_run_without_any_writable_cache_completes_with_one_warning(first_run):
    code, stderr, _, work = first_run
    assert code == 0
    warnings = [line for line in stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, stderr
    assert "compiled for this run only" in warnings[0] and "NUMBA_CACHE_DIR" in warnings[0]
    assert "Traceback" not in stderr
    mesh = plyfile.PlyData.read(str(work / "mesh.ply"))
    assert mesh["face"].count > 3000


def test_first_run_says_once_that_it_compiles(first_run):
    _, stderr, _, _ = first_run
    lines = [line for line in stderr.splitlines() if "compiling the numba kernels" in line]
    assert lines == ["compiling the numba kernels, once (not cached: no writable folder) ..."]


def test_no_compile_line_when_nothing_is_compiled(tmp_path):
    cloud = tmp_path / "bunny_normals.ply"
    _with_radial_normals(EXAMPLE_CLOUD, cloud)
    runner = CliRunner()
    args = [str(cloud), "-o", str(tmp_path / "mesh.ply"), "--max-hole", "0"]
    runner.invoke(main, args)  # compiles or loads the kernels, in this process
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "compiling" not in result.stderr
    assert "triangles" in result.stderr  # (the report is there: stderr is the one looked at)


def test_compile_report_plain_stream_gets_one_line():
    stream = io.StringIO()
    report = CompileReport(stream)
    for _ in range(5):
        report.started("/cache/folder")
    report.close()
    assert stream.getvalue() == "compiling the numba kernels, once (cached in /cache/folder) ...\n"


def test_compile_line_names_the_kernels_cache_folder_not_a_helpers(tmp_path, monkeypatch):
    # a cached kernel calling a helper that is not cached (as the package's helpers are):
    # the line says where the kernel goes, whichever compilation comes first
    (tmp_path / "tiny_kernels.py").write_text(
        textwrap.dedent(
            """
            import numba

            @numba.njit(cache=False, no_cpython_wrapper=True)
            def helper(x):
                return x + 1

            @numba.njit(cache=True)
            def kernel(x):
                return helper(x) * 2
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    import tiny_kernels

    folder = dispatcher_cache_folder(tiny_kernels.kernel)  # (the tmp folder, or NUMBA_CACHE_DIR)
    assert folder is not None
    stream = io.StringIO()
    with compile_report(CompileReport(stream)) as report:
        assert tiny_kernels.kernel(np.int64(3)) == 8
    assert report.count >= 2
    assert stream.getvalue() == f"compiling the numba kernels, once (cached in {folder}) ...\n"


_IS_CACHED_DRIVER = textwrap.dedent(
    """
    import json, sys
    import numba
    from hybrid_mesher.kernels import dispatcher_is_cached

    @numba.njit(cache=True)
    def kernel(x):
        return x + 1

    @numba.njit(cache=False)
    def uncached(x):
        return x + 1

    before = dispatcher_is_cached(kernel)
    kernel(1), uncached(1)
    print(json.dumps([before, dispatcher_is_cached(kernel), dispatcher_is_cached(uncached)]))
    """
)


def test_dispatcher_is_cached_once_its_kernel_compiled_into_the_cache(tmp_path):
    # a fresh interpreter, with a cache folder of its own (numba opens a dispatcher's
    # cache when the function is defined)
    (tmp_path / "is_cached.py").write_text(_IS_CACHED_DRIVER)
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "cache")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(hybrid_mesher.__file__).parents[1]), str(tmp_path)])
    result = subprocess.run([sys.executable, str(tmp_path / "is_cached.py")], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == [False, True, False]
    assert list((tmp_path / "cache").rglob("is_cached.kernel-*.nbi"))  # (where it was looked for)


def test_dispatcher_is_cached_when_it_cannot_be_told():
    assert dispatcher_is_cached(object()) is True


def test_compile_report_on_a_terminal_counts_then_keeps_one_line():
    stream, shown = io.StringIO(), []
    clock = iter(np.arange(0.0, 100.0, 0.5)).__next__
    report = CompileReport(stream, show=shown.append, clock=clock)
    for _ in range(4):
        report.started(None)
    assert shown[0] == "compiling the numba kernels, once (not cached: no writable folder): 1 compiled, 0 s"
    assert shown[-1].startswith("compiling the numba kernels, once (not cached: no writable folder): 4 compiled")
    report.close()
    assert shown[-1] == ""  # the live line is blanked, then written for good
    assert re.fullmatch(r"compiling the numba kernels, once \(not cached: no writable folder\): 4 compiled in \d+ s\n", stream.getvalue())


def test_compile_report_says_nothing_without_compilations():
    stream, shown = io.StringIO(), []
    CompileReport(stream, show=shown.append).close()
    assert stream.getvalue() == "" and shown == []


def test_warm_up_passes_are_not_logged_as_the_run_s(caplog):
    from hybrid_mesher.files import _warm_up_pivot
    from hybrid_mesher.pivot import ball_pivot

    caplog.set_level(logging.INFO, logger="hybrid_mesher")
    _warm_up_pivot()  # what mesh_file runs in a background thread
    assert not [r for r in caplog.records if r.getMessage().startswith("pass diameter")]
    # only the warm-up is silenced: a pivot of the run itself still logs its passes
    t = np.linspace(0.0, 1.0, 5)
    grid = np.stack(np.meshgrid(t, t), axis=-1).reshape(-1, 2)
    points = np.column_stack([grid, np.zeros(len(grid))])
    ball_pivot(points, np.tile([0.0, 0.0, 1.0], (len(grid), 1)), [0.5])
    passes = [r.getMessage() for r in caplog.records if r.getMessage().startswith("pass diameter")]
    assert len(passes) == 1 and passes[0].startswith("pass diameter 0.5: ")


def test_warm_up_command_fills_nothing_but_the_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["--warm-up"])
    assert result.exit_code == 0, result.output
    assert re.search(r"^\d+ kernels ready \(\d+ compilations\) in [\d.]+ s; ", result.stderr, flags=re.M)
    assert list(tmp_path.iterdir()) == []


def test_warm_up_refuses_inputs(tmp_path):
    result = CliRunner().invoke(main, ["--warm-up", str(EXAMPLE_CLOUD)])
    assert result.exit_code == 2
    assert "--warm-up takes no INPUT or -o" in result.stderr
