"""Mesh topology: face adjacency, the oriented-manifold check and the boundary walk."""

from __future__ import annotations

import numpy as np

from hybrid_mesher.topology import boundary_walk, face_adjacency, half_edge_twins, is_oriented_manifold

# a closed tetrahedron, every face counter-clockwise seen from outside
TETRA = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
TETRA_POINTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def test_face_adjacency_of_a_closed_mesh_links_every_edge_both_ways():
    adj = face_adjacency(TETRA, 4)
    assert adj.dtype == np.int32 and (adj >= 0).all()
    for f in range(len(TETRA)):
        for k in range(3):
            g = adj[f, k]
            a, b = TETRA[f, k], TETRA[f, (k + 1) % 3]
            # the face across holds the edge the other way, and points back
            j = [i for i in range(3) if TETRA[g, i] == b and TETRA[g, (i + 1) % 3] == a]
            assert len(j) == 1 and adj[g, j[0]] == f


def test_face_adjacency_leaves_open_and_conflicting_edges_unlinked():
    open_fan = TETRA[:3]
    adj = face_adjacency(open_fan, 4)
    assert (adj == -1).sum() == 3  # the three edges of the missing face
    flipped = TETRA.copy()
    flipped[3] = flipped[3, ::-1]  # same direction as its neighbours on all three edges
    adj = face_adjacency(flipped, 4)
    assert (adj[3] == -1).all()
    assert face_adjacency(np.zeros((0, 3), np.int64), 0).shape == (0, 3)


def _twins_by_counting_keys(faces: np.ndarray, n: int) -> np.ndarray:
    """half_edge_twins written out from the definition: directed keys counted, one by one."""
    keys = [(int(f[k]), int(f[(k + 1) % 3])) for f in faces for k in range(3)]  # h = 3 f + k
    out = np.full(len(keys), -1)
    for h, (a, b) in enumerate(keys):
        back = [g for g, key in enumerate(keys) if key == (b, a)]
        if keys.count((a, b)) == 1 and len(back) == 1:
            out[h] = back[0]
    return out.reshape(-1, 3)


def test_half_edge_twins_match_a_count_of_the_directed_keys():
    # small random soups: open edges, conflicts, edges in three faces, repeated vertices
    rng = np.random.default_rng(7)
    linked = 0
    for trial in range(200):
        n = int(rng.integers(3, 9))
        faces = rng.integers(0, n, (int(rng.integers(1, 16)), 3))
        expected = _twins_by_counting_keys(faces, n)
        got = half_edge_twins(faces, n)
        assert np.array_equal(got, expected), faces
        assert np.array_equal(face_adjacency(faces, n), np.where(expected >= 0, expected // 3, -1))
        linked += int((expected >= 0).sum())
    assert linked > 100  # (the soups do link edges: the comparison is not all -1)


def test_oriented_manifold_check():
    assert is_oriented_manifold(TETRA, 4)
    flipped = TETRA.copy()
    flipped[0] = flipped[0, ::-1]
    assert not is_oriented_manifold(flipped, 4)
    fin = np.concatenate([TETRA, [[0, 2, 4]]])  # a third face on edge 0-2
    assert not is_oriented_manifold(fin, 5)


def test_boundary_walk_of_a_grid_with_a_hole_is_one_loop_around_the_hole_and_one_rim():
    t = np.arange(4.0)
    xy = np.stack(np.meshgrid(t, t, indexing="ij"), axis=-1).reshape(-1, 2)
    points = np.column_stack([xy, np.zeros(len(xy))])
    faces = []
    for i in range(3):
        for j in range(3):
            if (i, j) == (1, 1):
                continue  # the hole: the centre square
            a, b, c, d = 4 * i + j, 4 * (i + 1) + j, 4 * (i + 1) + j + 1, 4 * i + j + 1
            faces += [[a, b, c], [a, c, d]]
    b = boundary_walk(points, np.array(faces))
    sizes = np.diff(b.cycle_starts)
    assert b.cycle_closed.all() and sorted(sizes.tolist()) == [4, 12]
    hole = np.flatnonzero(sizes == 4)[0]
    e = b.cycle_edges[b.cycle_starts[hole] : b.cycle_starts[hole + 1]]
    assert set(b.b_from[e].tolist()) == {5, 6, 9, 10}
    # each walked edge continues where the previous one ends
    assert (b.b_to[e] == np.roll(b.b_from[e], -1)).all()
