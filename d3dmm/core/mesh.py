"""Triangle-mesh geometry: edges, open-border vertices and vertex normals."""

from __future__ import annotations

import numpy as np


def triangle_edges(triangles):
    """Every triangle's three edges, each with its lower vertex first.

    Parameters
    ----------
    triangles : (m, 3) int

    Returns
    -------
    (3 m, 2) int
        Edge ``k m + i`` is triangle ``i``'s edge from corner ``k`` to corner ``k + 1``
        (mod 3); an edge two triangles share appears twice.
    """
    t = np.asarray(triangles)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    return e


def mesh_edges(triangles):
    """Unique undirected edges ``(e, 2)`` of a triangle mesh, lower vertex first, sorted by rows."""
    return np.unique(triangle_edges(triangles), axis=0)


def border_vertices(triangles, n_vertices):
    """(n_vertices,) bool: the vertices on the mesh's open border (an edge of one triangle only)."""
    unique, counts = np.unique(triangle_edges(triangles), axis=0, return_counts=True)
    out = np.zeros(n_vertices, bool)
    out[unique[counts == 1].ravel()] = True
    return out


def vertex_normals(vertices, triangles):
    """Area-weighted unit vertex normals, ``(n, 3)``, by the right-hand rule."""
    v = np.asarray(vertices, dtype=float)
    t = np.asarray(triangles)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    # bincount accumulates many times faster than np.add.at.
    corners = t.reshape(-1)
    out = np.stack([np.bincount(corners, np.repeat(face[:, c], 3), minlength=len(v)) for c in range(3)], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)
