"""Coarser copies of the FR3's visual meshes for the rig's cameras.

The follower's visual meshes hold about 230k triangles, and on a software GL (Mesa, no GPU) their
vertex work is most of a small camera frame: a 64 px scene frame takes about 15 ms with the arm
and 2.5 ms without it. The cameras need the arm's silhouette and shading, not its fillets, so the
rig loads each visual mesh simplified by vertex clustering (Rossignac and Borrel 1993): vertices
are snapped to a cubic grid of ``cell`` metres, each occupied cell becomes one vertex at the mean
of its members, and triangles that collapse or repeat are dropped. The simplification is
deterministic (same files, same cell -> the same mesh), and only visual geoms (no contact, no
mass) use these meshes, so the physics is untouched.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["read_obj", "cluster_decimate", "decimated_obj"]

_SLASHED = re.compile(r"/\S*")
_NOT_NUMERIC = re.compile(r"[^0-9eE.+\- \t\r]")
_NOT_INDEX = re.compile(r"[^0-9 \t\r]")


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) float64 and triangles (M, 3) int64 (0-based) of a Wavefront OBJ file.

    Polygons are fanned into triangles; texture and normal indices (``v/vt/vn``) are ignored;
    negative (relative) indices are resolved. Raises ``ValueError`` naming the file and line on a
    malformed vertex or face.
    """
    path = Path(path)
    verts: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, 1):
            if line.startswith("v "):
                parts = line.split()
                if len(parts) < 4:
                    raise ValueError(f"{path}:{lineno}: vertex: expected 3 coordinates, found {line.strip()!r}")
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif line.startswith("f "):
                idx = []
                for tok in line.split()[1:]:
                    i = int(tok.split("/", 1)[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                if len(idx) < 3:
                    raise ValueError(f"{path}:{lineno}: face: expected >= 3 vertices, found {line.strip()!r}")
                faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: face index out of range: expected 0..{len(v) - 1}, found {f.min()}..{f.max()}")
    return v, f


def _read_triangle_obj_fast(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`read_obj` for the common case (3 coordinates a vertex, triangles with positive
    indices), in bulk; None when the file is not that case."""
    lines = path.read_text().split("\n")
    vl = [ln[2:] for ln in lines if ln.startswith("v ")]
    fl = [ln[2:] for ln in lines if ln.startswith("f ")]
    v_text = " ".join(vl)
    f_text = _SLASHED.sub("", " ".join(fl))  # "954//1" -> "954"
    if _NOT_NUMERIC.search(v_text) or _NOT_INDEX.search(f_text):
        return None
    v = np.array(v_text.split(), dtype=np.float64)
    f = np.array(f_text.split(), dtype=np.int64) - 1
    if v.size != 3 * len(vl) or f.size != 3 * len(fl) or (f.size and (f.min() < 0 or f.max() >= len(vl))):
        return None
    return v.reshape(-1, 3), f.reshape(-1, 3)


def _row_keys(a: np.ndarray) -> np.ndarray:
    """One int64 per row of a non-negative integer array (N, 3), equal exactly for equal rows."""
    a = a - a.min(0)
    span = a.max(0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        raise ValueError(f"grid too fine for this mesh: {span.tolist()} cells")
    return (a[:, 0] * span[1] + a[:, 1]) * span[2] + a[:, 2]


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering simplification on a grid of ``cell`` m (module docstring).

    vertices (N, 3) m, faces (M, 3) indices -> (vertices (N', 3), faces (M', 3)) with every kept
    triangle non-degenerate and unique (as an unordered vertex set; its orientation is kept).
    """
    if not cell > 0:
        raise ValueError(f"cell: expected a grid size > 0 m, found {cell}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _, cluster, counts = np.unique(_row_keys(np.floor(v / cell).astype(np.int64)), return_inverse=True,
                                   return_counts=True)
    cluster = cluster.reshape(-1)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, v)
    centres /= counts[:, None]
    g = cluster[f]
    ok = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
    g = g[ok]
    _, first = np.unique(_row_keys(np.sort(g, axis=1)), return_index=True)
    g = g[np.sort(first)]
    used, g = np.unique(g, return_inverse=True)
    return centres[used], g.reshape(-1, 3)


@lru_cache(maxsize=256)
def _decimated(path: str, mtime_ns: int, cell: float) -> tuple[tuple[float, ...], tuple[int, ...]]:
    mesh = _read_triangle_obj_fast(Path(path)) or read_obj(path)
    v, f = cluster_decimate(*mesh, cell)
    return tuple(v.reshape(-1).tolist()), tuple(f.reshape(-1).tolist())


def decimated_obj(path: str | Path, cell: float) -> tuple[list[float], list[int]]:
    """Flat (vertices, faces) of the OBJ file simplified on ``cell`` m, for ``MjsMesh.uservert`` /
    ``userface``; computed once per process and file version."""
    p = Path(path)
    v, f = _decimated(str(p.resolve()), p.stat().st_mtime_ns, float(cell))
    return list(v), list(f)
