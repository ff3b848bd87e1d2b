"""mesh_file: what goes from the input file to the output file, with the reconstruction replaced by a stub."""

from __future__ import annotations

import importlib
import json
import logging
import os

import numpy as np
import plyfile
import pytest
from helpers import sphere_cloud, vertex_array, write_ply_file

from hybrid_mesher.config import Settings
from hybrid_mesher.errors import InputError, OutputError, ReconstructionError
from hybrid_mesher.files import MeshFileStats, mesh_file
from hybrid_mesher.core import ReconstructionResult, ReconstructionStats
from hybrid_mesher.stats import RunStats

# The package re-exports the function under the module's name, so fetch the module itself.
reconstruct_module = importlib.import_module("hybrid_mesher.core")


class StubReconstruct:
    """Records its arguments; returns a fan of triangles over the first points and unit +z normals."""

    def __init__(self, error: BaseException | None = None):
        self.calls = []
        self.error = error

    def __call__(self, points, normals=None, diameter=None, *, settings=None, progress=None, workers=1, copy=True):
        self.calls.append({"points": points.copy(), "normals": normals, "settings": settings, "workers": workers})
        if self.error is not None:
            raise self.error
        n = len(points)
        k = np.arange(1, min(n, 12) - 1)
        faces = np.column_stack([np.zeros_like(k), k, k + 1]).astype(np.int32)
        out_normals = np.tile([0.0, 0.0, 1.0], (n, 1)) if normals is None else np.asarray(normals, float)
        stats = ReconstructionStats(points=n, points_used=n, triangles=len(faces))
        return ReconstructionResult(faces=faces, normals=out_normals, stats=stats)


@pytest.fixture
def stub(monkeypatch):
    s = StubReconstruct()
    monkeypatch.setattr(reconstruct_module, "reconstruct", s)
    return s


def read_output(path):
    ply = plyfile.PlyData.read(str(path))
    faces = np.vstack(ply["face"].data["vertex_indices"]) if ply["face"].count else np.zeros((0, 3), int)
    return ply["vertex"].data, faces


def test_properties_carried_over_and_normals_added(tmp_path, stub):
    points, _ = sphere_cloud(30)
    vertex = vertex_array(points, extra={"confidence": np.linspace(0, 1, 30).astype("f4"), "red": np.arange(30, dtype="u1")})
    src = write_ply_file(tmp_path / "in.ply", vertex, text=True)

    stats = mesh_file(src, tmp_path / "out.ply", Settings(diameter=0.5))

    out, faces = read_output(tmp_path / "out.ply")
    assert out.dtype.names == ("x", "y", "z", "confidence", "red", "nx", "ny", "nz")
    assert out.dtype["nx"] == np.dtype("<f4")
    for name in vertex.dtype.names:
        np.testing.assert_array_equal(out[name], vertex[name])
    np.testing.assert_array_equal(out["nz"], 1.0)
    k = np.arange(1, 11)
    np.testing.assert_array_equal(faces, np.column_stack([np.zeros_like(k), k, k + 1]))
    assert stub.calls[0]["settings"] == Settings(diameter=0.5)
    assert stub.calls[0]["normals"] is None
    assert stats.normals_added
    assert (stats.points, stats.points_used, stats.points_dropped) == (30, 30, 0)
    assert stats.triangles == len(faces) == 10
    assert stats.vertices_written == 30


def test_input_normals_are_passed_and_kept(tmp_path, stub):
    points, normals = sphere_cloud(20)
    vertex = vertex_array(points, normals)
    src = write_ply_file(tmp_path / "in.ply", vertex, byte_order=">")

    stats = mesh_file(src, tmp_path / "out.ply")

    np.testing.assert_array_equal(stub.calls[0]["normals"], normals.astype("f4"))
    out, _ = read_output(tmp_path / "out.ply")
    assert out.dtype.names == vertex.dtype.names
    np.testing.assert_array_equal(out["nx"], vertex["nx"])
    assert not stats.normals_added


def test_non_finite_points_are_dropped(tmp_path, stub, caplog):
    points, _ = sphere_cloud(12)
    points[[2, 5], [0, 1]] = [np.nan, np.inf]
    ids = np.arange(12, dtype="i4")
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points, extra={"id": ids}))

    with caplog.at_level(logging.WARNING):
        stats = mesh_file(src, tmp_path / "out.ply")

    assert len(stub.calls[0]["points"]) == 10
    assert np.isfinite(stub.calls[0]["points"]).all()
    out, faces = read_output(tmp_path / "out.ply")
    np.testing.assert_array_equal(out["id"], np.delete(ids, [2, 5]))
    assert faces.max() < 10
    assert (stats.points, stats.points_used, stats.points_dropped, stats.vertices_written) == (12, 10, 2, 10)
    assert f"{src}: 2 points with non-finite coordinates" in caplog.text


def test_stats_are_run_stats_and_serialise(tmp_path, stub):
    points, _ = sphere_cloud(20)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    stats = mesh_file(src, tmp_path / "out.ply")
    assert isinstance(stats, MeshFileStats) and isinstance(stats, RunStats)
    d = json.loads(json.dumps(stats.to_dict()))
    assert d["input"] == str(src) and d["output"] == str(tmp_path / "out.ply")
    assert set(stats.io_time_s) >= {"read", "write"}
    assert d["reconstruction"]["triangles"] == stats.triangles


def test_same_input_same_output_bytes(tmp_path, stub):
    points, _ = sphere_cloud(25)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    mesh_file(src, tmp_path / "a.ply")
    mesh_file(src, tmp_path / "b.ply")
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_ascii_output(tmp_path, stub):
    points, _ = sphere_cloud(15)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    mesh_file(src, tmp_path / "out.ply", ascii=True)
    assert (tmp_path / "out.ply").read_bytes().startswith(b"ply\nformat ascii 1.0\n")


@pytest.mark.parametrize("spelling", ["same", "dotted", "symlink"])
def test_output_must_not_be_the_input(tmp_path, stub, spelling):
    points, _ = sphere_cloud(10)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    before = src.read_bytes()
    out = {
        "same": str(src),
        "dotted": str(tmp_path / "sub" / ".." / "in.ply"),
        "symlink": str(tmp_path / "link.ply"),
    }[spelling]
    (tmp_path / "sub").mkdir()
    os.symlink(src, tmp_path / "link.ply")
    with pytest.raises(OutputError) as info:
        mesh_file(src, out)
    assert str(info.value) == f"{out}: output path is the input file"
    assert src.read_bytes() == before
    assert stub.calls == []


def test_missing_output_folder_fails_before_reading(tmp_path, stub):
    out = tmp_path / "nowhere" / "out.ply"
    with pytest.raises(OutputError) as info:
        mesh_file(tmp_path / "missing.ply", out)
    assert str(info.value) == f"{out}: output folder does not exist"


def test_reconstruction_input_error_names_the_file(tmp_path, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct", StubReconstruct(InputError("all points are identical")))
    src = write_ply_file(tmp_path / "in.ply", vertex_array(np.zeros((5, 3))))
    with pytest.raises(InputError) as info:
        mesh_file(src, tmp_path / "out.ply")
    assert str(info.value) == f"{src}: all points are identical"
    assert not (tmp_path / "out.ply").exists()


def test_failed_reconstruction_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(reconstruct_module, "reconstruct", StubReconstruct(ReconstructionError("no seed triangle")))
    points, _ = sphere_cloud(10)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    with pytest.raises(ReconstructionError) as info:
        mesh_file(src, tmp_path / "out.ply")
    assert str(info.value) == f"{src}: no seed triangle"
    assert sorted(os.listdir(tmp_path)) == ["in.ply"]


def test_workers_are_passed_to_the_reconstruction(tmp_path, stub):
    points, _ = sphere_cloud(30)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    mesh_file(src, tmp_path / "one.ply", Settings(diameter=0.5))
    mesh_file(src, tmp_path / "two.ply", Settings(diameter=0.5), workers=2)
    assert [c["workers"] for c in stub.calls] == [1, 2]


def test_the_background_warm_up_compiles_nothing_on_a_first_run(tmp_path, stub, monkeypatch):
    # with no kernels cached yet, the run compiles what it needs itself, in its own thread
    import hybrid_mesher.files as files_module
    import hybrid_mesher.kernels as kernels_module
    import hybrid_mesher.pivot as pivot_module

    asked, tried = [], []
    monkeypatch.setattr(kernels_module, "dispatcher_is_cached", lambda dispatcher: asked.append(dispatcher) or False)
    monkeypatch.setattr(pivot_module, "warm_up", lambda *args, **kwargs: tried.append(1))
    monkeypatch.setattr(files_module, "_warm_up_thread", None)
    points, _ = sphere_cloud(25)
    mesh_file(write_ply_file(tmp_path / "in.ply", vertex_array(points)), tmp_path / "a.ply")
    files_module._warm_up_thread.join(10.0)
    assert asked == [pivot_module.run_pass] and tried == []


def test_a_failing_warm_up_changes_nothing(tmp_path, stub, monkeypatch, caplog):
    # the kernels are loaded in the background while the input is read; if that fails,
    # nothing is reported and the run is the same (the pivot loads them itself)
    import threading

    import hybrid_mesher.files as files_module
    import hybrid_mesher.kernels as kernels_module
    import hybrid_mesher.pivot as pivot_module

    tried = []

    def broken():
        tried.append(1)
        raise RuntimeError("no kernels")

    monkeypatch.setattr(pivot_module, "warm_up", broken)
    monkeypatch.setattr(kernels_module, "dispatcher_is_cached", lambda dispatcher: True)
    monkeypatch.setattr(files_module, "_warm_up_thread", None)
    uncaught = []
    monkeypatch.setattr(threading, "excepthook", uncaught.append)
    points, _ = sphere_cloud(25)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    mesh_file(src, tmp_path / "a.ply")
    files_module._warm_up_thread.join(10.0)

    with caplog.at_level(logging.INFO):
        mesh_file(src, tmp_path / "b.ply")  # the warm-up is not tried again

    assert not files_module._warm_up_thread.is_alive() and files_module._warm_up_thread.daemon
    assert tried == [1] and not uncaught
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


@pytest.mark.parametrize("normals", [False, True], ids=["normals-added", "normals-given"])
def test_binary_inputs_are_read_again_for_the_output_with_the_same_bytes(tmp_path, normals):
    # a binary input's vertex rows are not kept in memory but read again when the output
    # is written: the output is the one an ASCII input (kept in memory) gives
    points, point_normals = sphere_cloud(600, jitter=0.01)
    points[::97] = np.nan  # dropped rows
    extra = {"confidence": np.linspace(0, 1, 600).astype("f4")}
    if normals:
        extra.update({name: (3.0 * point_normals[:, k]).astype("f4") for k, name in enumerate(("nx", "ny", "nz"))})
    vertex = vertex_array(points.astype("f8"), extra=extra)
    outputs = []
    for name, kw in (("ascii", {"text": True}), ("le", {}), ("be", {"byte_order": ">"})):
        src = write_ply_file(tmp_path / f"{name}.ply", vertex, **kw)
        stats = mesh_file(src, tmp_path / f"{name}.out.ply", Settings(max_hole=0))
        assert stats.vertices_written == 600 - 7 and stats.normals_added == (not normals)
        outputs.append((tmp_path / f"{name}.out.ply").read_bytes())
    assert outputs[0] == outputs[1] == outputs[2]


def test_input_changed_while_meshing_is_an_error_and_writes_nothing(tmp_path, monkeypatch):
    points, _ = sphere_cloud(40)
    src = write_ply_file(tmp_path / "in.ply", vertex_array(points))
    stub = StubReconstruct()

    def rewriting(*args, **kwargs):
        write_ply_file(src, vertex_array(points[:30]))  # another cloud in the same file
        return stub(*args, **kwargs)

    monkeypatch.setattr(reconstruct_module, "reconstruct", rewriting)
    with pytest.raises(InputError) as err:
        mesh_file(src, tmp_path / "out.ply")
    assert str(err.value) == f"{src}: the file changed while it was being meshed"
    assert os.listdir(tmp_path) == ["in.ply"]
