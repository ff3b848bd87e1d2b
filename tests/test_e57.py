"""E57 input: the scans of one file with their poses, meshed as a scan set facing each scanner."""

from __future__ import annotations

import builtins
import os
from pathlib import Path

import numpy as np
import plyfile
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from hybrid_mesher.cli import main
from hybrid_mesher.errors import InputError
from hybrid_mesher.io.e57 import read_e57
from hybrid_mesher.scans import read_scans
from hybrid_mesher.topology import mesh_report

pye57 = pytest.importorskip("pye57")

#: scanners on a ring around the unit sphere, 4 units from its centre, at different heights
SCANNERS = np.array([[4.0, 0.0, 0.5], [-4.0, 0.3, -0.4], [0.2, 4.0, 0.0]])


def sphere_scans(n: int = 2400, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per scanner: the points of the unit sphere it sees well (``n . view > 0.3``), sampled
    independently for each scan so that overlapping scans interleave, and its rotation."""
    rng = np.random.default_rng(seed)
    scans = []
    for s in SCANNERS:
        k = np.arange(n) + rng.uniform(0.2, 0.8, n)
        z = 1 - 2 * k / n
        r = np.sqrt(np.maximum(0, 1 - z * z))
        phi = 2 * np.pi * k / ((1 + 5**0.5) / 2) + rng.uniform(0, 2 * np.pi)
        p = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
        view = s - p
        p = p[np.einsum("ij,ij->i", p, view / np.linalg.norm(view, axis=1)[:, None]) > 0.3]
        scans.append((p, Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()))
    return scans


def write_e57(path: Path, scans, with_intensity: bool = True) -> Path:
    """Each scan in its own frame (the scanner at the origin) with its pose ``p = R q + t``."""
    with pye57.E57(str(path), mode="w") as e57:
        for (p, R), t in zip(scans, SCANNERS):
            local = (p - t) @ R  # q = R^T (p - t), as rows
            data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]}
            if with_intensity:
                data["intensity"] = np.linspace(0, 1, len(p)).astype(np.float32)
            x, y, z, w = Rotation.from_matrix(R).as_quat()
            e57.write_scan_raw(data, rotation=np.array([w, x, y, z]), translation=t)
    return path


def test_read_e57_places_every_scan(tmp_path):
    scans = sphere_scans()
    path = write_e57(tmp_path / "site.e57", scans)
    got = read_e57(path)
    assert [s.label for s in got] == [f"{path}#{i}" for i in range(len(scans))]
    for s, (p, _), t in zip(got, scans, SCANNERS):
        # pye57 stores single precision: about 1e-7 of the local coordinates
        np.testing.assert_allclose(s.pose.to_common(s.cloud.points), p, atol=1e-5)
        np.testing.assert_allclose(s.pose.translation, t)
    sset = read_scans([path])
    assert len(sset.scans) == 3 and len(sset) == sum(len(p) for p, _ in scans)
    # the scanner of each E57 scan is its frame's origin: a position, not a direction
    np.testing.assert_allclose(sset.scanners, np.column_stack([SCANNERS, np.ones(3)]))


def test_e57_meshes_as_a_scan_set_facing_each_scanner(tmp_path):
    scans = sphere_scans()
    path = write_e57(tmp_path / "site.e57", scans)
    out = tmp_path / "mesh.ply"
    r = CliRunner().invoke(main, [str(path), "-o", str(out)])
    assert r.exit_code == 0, r.output
    ply = plyfile.PlyData.read(str(out))
    v = ply["vertex"].data
    faces = np.vstack(ply["face"].data["vertex_indices"])
    report = mesh_report(faces, len(v))
    assert report.edges_nonmanifold == 0 and report.edges_orientation_conflict == 0
    assert len(faces) > 1.5 * len(v)
    assert "intensity" in v.dtype.names
    # vertices are written scan after scan; each normal faces its own scanner
    xyz = np.column_stack([v["x"], v["y"], v["z"]])
    nrm = np.column_stack([v["nx"], v["ny"], v["nz"]])
    owner = np.repeat(np.arange(3), [len(p) for p, _ in scans])
    towards = np.einsum("ij,ij->i", nrm, SCANNERS[owner] - xyz)
    assert (towards > 0).all()
    # and so outwards, which the scanners' own side of the sphere is
    assert (np.einsum("ij,ij->i", nrm, xyz) > 0.5).mean() > 0.99
    assert [c for c in ply.comments if c.startswith("scan ")] == [
        f"scan site.e57#{i} {len(p)} points" for i, (p, _) in enumerate(scans)
    ]


def test_e57_errors(tmp_path, monkeypatch):
    bad = tmp_path / "bad.e57"
    bad.write_bytes(b"ASTM-E57" + b"\0" * 200)
    r = CliRunner().invoke(main, [str(bad), "-o", str(tmp_path / "o.ply")])
    assert r.exit_code == 1 and r.output.startswith(f"Error: {bad}: not a readable E57 file: ")
    assert len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, [str(bad), "-o", str(tmp_path / "o.ply"), "--slices", "2"])
    assert r.exit_code == 2 and "scan sets are meshed in core" in r.output
    assert sorted(os.listdir(tmp_path)) == ["bad.e57"]

    real_import = builtins.__import__

    def no_pye57(name, *args, **kwargs):
        if name == "pye57" or name.startswith("pye57."):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pye57)
    with pytest.raises(InputError, match=r"^.*bad\.e57: reading E57 needs pye57: pip install 'hybrid-mesher\[e57\]'$"):
        read_e57(bad)
