"""Which way a mesh of an open scan faces, and how far any orientation of it could go.

For a triangle mesh (PLY, as ``hybrid-mesh`` writes it) this reports:

* the area fraction of the faces whose geometric normal (from the vertex order) has
  z > 0, *faces up*;
* the *orientation bound*: the same fraction when every connected component (faces
  joined by shared edges) is turned to whichever side faces up over more of its area.
  A consistently oriented component can only be turned over as a whole, so no rule
  that orients components (rather than making other faces) reaches more;
* the largest components by the area they have facing down;
* faces up by height above the lowest face in the same square cell (``--cell``, 1 m by
  default): the ground against what stands on it (walls, trunks, crowns);
* with ``--cloud``, the F-score of the mesh against its input cloud at the cloud's
  median spacing, as ``meshcheck.py --truth`` computes it (200,000 points sampled on
  the mesh, seed 0) with the cloud's points standing for the truth samples.

Run as a script::

    python examples/facing.py MESH.ply [--cloud CLOUD.ply] [--cell 1.0] [--json]
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np
import plyfile
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

logger = logging.getLogger("facing")

#: height bands (above the lowest face of the cell) faces up is reported for
BANDS = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, np.inf))
#: points sampled on the mesh for the F-score (as meshcheck.py does)
SAMPLES = 200_000


def read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) float64 and triangles (m, 3) int64 of a PLY file."""
    ply = plyfile.PlyData.read(path)
    v = ply["vertex"]
    points = np.column_stack([np.asarray(v[c], np.float64) for c in "xyz"])
    if "face" not in ply or ply["face"].count == 0:
        return points, np.zeros((0, 3), np.int64)
    data = ply["face"].data
    name = "vertex_indices" if "vertex_indices" in data.dtype.names else "vertex_index"
    return points, np.vstack(data[name]).astype(np.int64)


def face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(m,) int: the component of each face, faces joined by a shared (undirected) edge."""
    m = len(faces)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = edges[:, 0] * n_vertices + edges[:, 1]
    face = np.tile(np.arange(m), 3)
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    graph = coo_matrix((np.ones(int(same.sum())), (face[order][:-1][same], face[order][1:][same])), shape=(m, m))
    return connected_components(graph, directed=False)[1]


def fscore_against_cloud(points: np.ndarray, faces: np.ndarray, cloud: np.ndarray) -> dict[str, float]:
    """Precision, recall and F-score of the mesh against the cloud at its median spacing."""
    rng = np.random.default_rng(0)
    a, b, c = (points[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pick = rng.choice(len(faces), size=SAMPLES, p=area / area.sum())
    u, v = rng.random(SAMPLES), rng.random(SAMPLES)
    over = u + v > 1
    u[over], v[over] = 1 - u[over], 1 - v[over]
    samples = a[pick] + u[:, None] * (b[pick] - a[pick]) + v[:, None] * (c[pick] - a[pick])
    tau = float(np.median(cKDTree(cloud).query(cloud, k=2)[0][:, 1]))
    precision = float(np.mean(cKDTree(cloud).query(samples)[0] < tau))
    recall = float(np.mean(cKDTree(samples).query(cloud)[0] < tau))
    f = 2 * precision * recall / max(precision + recall, 1e-12)
    return {"spacing": tau, "precision": round(precision, 5), "recall": round(recall, 5), "fscore": round(f, 5)}


def facing_report(points: np.ndarray, faces: np.ndarray, cell: float = 1.0, top: int = 5) -> dict:
    """The figures of the module's docstring (all but the F-score) as a dict.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (m, 3) int64
    cell : float
        Side of the square cells the height above the lowest face is measured in.
    top : int
        Components listed, those with the most area facing down first.
    """
    a, b, c = (points[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    up = cross[:, 2] > 0
    total = float(area.sum())
    label = face_components(faces, len(points))
    comp_area = np.bincount(label, area)
    comp_up = np.bincount(label, area * up)
    comp_faces = np.bincount(label)
    down = comp_area - comp_up
    worst = np.argsort(-down, kind="stable")[:top]
    centre = (a + b + c) / 3
    ij = np.floor((centre[:, :2] - centre[:, :2].min(axis=0)) / cell).astype(np.int64)
    cells, inverse = np.unique(ij, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    lowest = np.full(len(cells), np.inf)
    np.minimum.at(lowest, inverse, centre[:, 2])
    height = centre[:, 2] - lowest[inverse]
    bands = []
    for lo, hi in BANDS:
        s = (height >= lo) & (height < hi)
        bands.append({
            "above": lo, "below": hi, "area_share": float(area[s].sum() / total),
            "faces_up": float(area[s & up].sum() / max(area[s].sum(), 1e-300)),
        })
    return {
        "faces": len(faces),
        "area": total,
        "faces_up": float(area[up].sum() / total),
        "orientation_bound": float(np.maximum(comp_up, down).sum() / total),
        "components": int(len(comp_area)),
        "most_area_down": [
            {"faces": int(comp_faces[i]), "area_share": float(comp_area[i] / total),
             "faces_up": float(comp_up[i] / comp_area[i]), "share_of_area_down": float(down[i] / max(down.sum(), 1e-300))}
            for i in worst
        ],
        "by_height": bands,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mesh")
    parser.add_argument("--cloud", help="the input cloud: also report the F-score against it")
    parser.add_argument("--cell", type=float, default=1.0, help="cell side for the height above the ground")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    points, faces = read_mesh(args.mesh)
    if len(faces) == 0:
        raise SystemExit(f"Error: {args.mesh}: no faces")
    report = facing_report(points, faces, args.cell)
    if args.cloud:
        report.update(fscore_against_cloud(points, faces, read_mesh(args.cloud)[0]))
    if args.json:
        print(json.dumps(report))
        return
    logger.info("faces up %.2f %%, orientation bound %.2f %% (%d components, %d faces)",
                100 * report["faces_up"], 100 * report["orientation_bound"], report["components"], report["faces"])
    for c in report["most_area_down"]:
        logger.info("  component of %d faces: %.1f %% of the area, %.1f %% of it up, %.1f %% of all the area facing down",
                    c["faces"], 100 * c["area_share"], 100 * c["faces_up"], 100 * c["share_of_area_down"])
    for band in report["by_height"]:
        logger.info("  %g-%g above the cell's lowest face: %.1f %% of the area, %.1f %% of it up",
                    band["above"], band["below"], 100 * band["area_share"], 100 * band["faces_up"])
    if args.cloud:
        logger.info("F-score against the cloud %.4f (precision %.4f, recall %.4f, spacing %.4g)",
                    report["fscore"], report["precision"], report["recall"], report["spacing"])


if __name__ == "__main__":
    main()
