"""Mesh export through trimesh (PLY, OBJ, and what else trimesh writes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from d3dmm.io.fileio import atomic_path


def to_trimesh(vertices, triangles, colors=None):
    """A ``trimesh.Trimesh`` without re-processing (vertex order is correspondence).

    Parameters
    ----------
    vertices : (n, 3) float, millimetres
    triangles : (m, 3) int
    colors : (n, 3) float in [0, 1], optional
    """
    kwargs = {}
    if colors is not None:
        rgba = np.concatenate([np.clip(np.asarray(colors), 0, 1), np.ones((len(colors), 1))], axis=1)
        kwargs["vertex_colors"] = (rgba * 255).round().astype(np.uint8)
    return trimesh.Trimesh(vertices=np.asarray(vertices), faces=np.asarray(triangles), process=False, **kwargs)


def export_mesh(path, vertices, triangles, colors=None):
    """Write a mesh atomically; the file type follows the suffix (``.ply``, ``.obj``, ...)."""
    path = Path(path)
    file_type = path.suffix.lstrip(".").lower()
    if file_type not in ("ply", "obj", "stl", "off", "glb"):
        raise ValueError(f"{path}: unknown mesh type {file_type!r}; expected .ply, .obj, .stl, .off or .glb")
    mesh = to_trimesh(vertices, triangles, colors)
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type=file_type)
