"""Rigid ICP (rotation and translation, no scale) of a fitted surface onto a scan.

The evaluation's second view: the NoW and MICC benchmarks align a fit rigidly to the
scan before measuring, which isolates the shape from the pose error that dominates
depth RMSE under weak perspective.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from d3dmm.core.similarity import similarity


def rigid_icp(source, target, iterations=30, trim=0.9, tolerance_mm=1e-4, tree=None):
    """The rigid motion moving ``source`` points onto the surface sampled by ``target``.

    Point-to-point ICP with trimming: each iteration matches every source point to its
    closest target point, keeps the ``trim`` fraction of closest matches (the rest are
    where the surfaces do not overlap) and solves for the best rotation (Kabsch, via
    the project's one :func:`d3dmm.core.similarity.similarity`).

    Parameters
    ----------
    source : (n, 3) float, mm
    target : (m, 3) float, mm
    iterations : int
    trim : float in (0, 1]
    tolerance_mm : float
        Stop when the motion of an iteration moves no point more than this.
    tree : scipy.spatial.cKDTree, optional
        A tree of ``target`` already built (a target aligned to many times).

    Returns
    -------
    rotation : (3, 3) float
    translation : (3,) float, mm
        ``source @ rotation.T + translation`` is the aligned source.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if len(source) < 3 or len(target) < 3:
        raise ValueError(f"rigid_icp: need at least 3 source and target points, got {len(source)} and {len(target)}")
    if not 0 < trim <= 1:
        raise ValueError(f"rigid_icp trim: expected a fraction in (0, 1], got {trim}")
    tree = cKDTree(target) if tree is None else tree
    rotation, translation = np.eye(3), np.zeros(3)
    keep = max(3, int(round(trim * len(source))))
    for _ in range(iterations):
        moved = source @ rotation.T + translation
        distance, index = tree.query(moved)
        use = np.argpartition(distance, keep - 1)[:keep]
        _, r, t = similarity(moved[use], target[index[use]], allow_scale=False)
        rotation, translation = r @ rotation, r @ translation + t
        if np.max(np.linalg.norm(moved @ r.T + t - moved, axis=1)) < tolerance_mm:
            break
    return rotation, translation
