"""Fragments: small pieces connected to nothing else are dissolved into the surface beside them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from helpers import plane_grid_mesh

from hybrid_mesher.core import insert_unreached, take_fragments
from hybrid_mesher.fragments import FRAGMENT_MAX_FACES, fragment_faces
from hybrid_mesher.topology import mesh_report


def _plane(k: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """A k x k lattice of the unit square at z = 0 and its 2 (k - 1)^2 faces, facing +z."""
    return plane_grid_mesh(np.linspace(0.0, 1.0, k))


def _with_triangle(points, faces, corners):
    """``points`` and ``faces`` plus one lone triangle on three new points."""
    n = len(points)
    return np.vstack([points, corners]), np.vstack([faces, [[n, n + 1, n + 2]]])


def test_pieces_of_a_few_faces_are_fragments_and_the_rest_is_not():
    points, faces = _plane()
    pts, f = _with_triangle(points, faces, [[2.0, 2.0, 0.0], [2.1, 2.0, 0.0], [2.0, 2.1, 0.0]])
    # a second piece of just over the limit: a strip of FRAGMENT_MAX_FACES + 1 faces
    n = len(pts)
    strip_points = np.array([[3.0 + 0.1 * (i // 2), 0.1 * (i % 2), 0.0] for i in range(FRAGMENT_MAX_FACES + 3)])
    strip = np.array([[n + i, n + i + 1, n + i + 2] if i % 2 == 0 else [n + i + 1, n + i, n + i + 2]
                      for i in range(FRAGMENT_MAX_FACES + 1)])
    pts, f = np.vstack([pts, strip_points]), np.vstack([f, strip])
    mask = fragment_faces(f, len(pts))
    assert mask.tolist() == [False] * len(faces) + [True] + [False] * len(strip)


def test_a_small_mesh_has_no_fragments():
    points, faces = _plane(5)
    pts, f = _with_triangle(points, faces, [[2.0, 2.0, 0.0], [2.1, 2.0, 0.0], [2.0, 2.1, 0.0]])
    assert not fragment_faces(f, len(pts)).any()


def test_a_fragment_on_the_surface_is_dissolved_into_it_and_one_off_it_is_kept():
    points, faces = _plane()
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    spacing = 1.0 / 29
    # a lone triangle lying in the plane, inside cells of the lattice
    on = np.array([[0.31, 0.32, 0.0], [0.31 + 0.4 * spacing, 0.32, 0.0], [0.31, 0.32 + 0.4 * spacing, 0.0]]) + [0.1 * spacing, 0.1 * spacing, 0.0]
    # and one far above it
    off = on + [0.3, 0.3, 0.5]
    pts, f = _with_triangle(points, faces, on)
    pts, f = _with_triangle(pts, f, off)
    nrm = np.vstack([normals, np.tile([0.0, 0.0, 1.0], (6, 1))])
    rest, fragments = take_fragments(f.copy(), len(pts))
    assert len(fragments) == 2
    out, inserted = insert_unreached(pts, nrm, rest, 0.5 * spacing, fragments)
    n = len(points)
    report = mesh_report(out, len(pts))
    assert report.is_clean, report
    assert inserted == 3
    # the triangle on the plane is part of the plane now: one piece with it
    graph = coo_matrix((np.ones(2 * len(out)), (out[:, [0, 0]].ravel(), out[:, [1, 2]].ravel())), shape=(len(pts),) * 2)
    _, label = connected_components(graph, directed=False)
    assert label[n] == label[n + 1] == label[n + 2] == label[0]
    # the one off the surface stays as it was, a piece of its own
    assert [n + 3, n + 4, n + 5] in out.tolist()
    assert label[n + 3] != label[0]
    assert len(out) == len(faces) + 2 * 3 + 1


@pytest.mark.parametrize("block", [1, 3, 7, 1 << 16])
def test_rows_kept_in_place_are_those_of_a_mask_in_order(monkeypatch, block):
    import hybrid_mesher.topology as topology

    monkeypatch.setattr(topology, "_COMPACT_ROWS", block)
    rng = np.random.default_rng(4)
    rows = rng.integers(0, 1000, size=(50, 3)).astype(np.int32)
    for keep in (rng.random(50) < 0.7, np.ones(50, bool), np.zeros(50, bool), np.arange(50) >= 45):
        expected = rows[keep]
        work = rows.copy()
        kept = topology.keep_rows_in_place(work, keep)
        np.testing.assert_array_equal(kept, expected)
        assert len(kept) == 0 or np.shares_memory(kept, work)  # no copy of the rows
