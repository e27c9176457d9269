"""Weak-perspective pose from 2D landmarks, for a given 3D shape."""

from __future__ import annotations

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import matrix_to_rotvec, rotvec_to_matrix


def _initial(points3d, points2d):
    """Affine camera by least squares, then its nearest scaled rotation."""
    a = np.column_stack([points3d, np.ones(len(points3d))])
    # Normal equations: a 4 x 4 solve is several times faster than lstsq's SVD here.
    cam = np.linalg.solve(a.T @ a, a.T @ points2d)  # (4, 2)
    m = cam[:3].T  # (2, 3) = s * R[:2]
    u, sv, vt = np.linalg.svd(m, full_matrices=False)
    rows = u @ vt
    (a0, a1, a2), (b0, b1, b2) = rows
    rot = np.array([rows[0], rows[1], [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]])
    return float(np.mean(sv)), rot, cam[3]


def fit_pose(points3d, points2d, weights=None, iterations=4):
    """The weak-perspective pose projecting ``points3d`` onto ``points2d``.

    Parameters
    ----------
    points3d : (L, 3) float, mm, model frame
    points2d : (L, 2) float, px
    weights : (L,) float, optional
    iterations : int
        Gauss-Newton refinements of the affine start.

    Returns
    -------
    WeakPerspectivePose
        With depth offset 0 (weak perspective cannot see it).
    """
    points3d = np.asarray(points3d, dtype=float)
    points2d = np.asarray(points2d, dtype=float)
    if len(points3d) < 4 or points3d.shape != (len(points2d), 3) or points2d.shape[1] != 2:
        raise ValueError(f"fit_pose: need at least 4 matching 3D (L, 3) and 2D (L, 2) points, got {points3d.shape} and {points2d.shape}")
    if not (np.all(np.isfinite(points3d)) and np.all(np.isfinite(points2d))):
        raise ValueError("fit_pose: non-finite points")
    w = np.ones(len(points3d)) if weights is None else np.asarray(weights, dtype=float)
    s, rot, t = _initial(points3d, points2d)
    log_s = np.log(max(s, 1e-12))
    sw = np.sqrt(np.repeat(w, 2))[:, None]
    # Rows alternate u, v; d pred / d (log s, omega, t) with the rotation applied on the left
    # (R <- exp(omega) R): u = [s x0, 0, s x2, -s x1, 1, 0], v = [s x1, -s x2, 0, s x0, 0, 1].
    j = np.zeros((len(points3d), 2, 6))
    j[:, 0, 4] = 1.0
    j[:, 1, 5] = 1.0
    for _ in range(iterations):
        sx = np.exp(log_s) * (points3d @ rot.T)  # (L, 3)
        r = (points2d - sx[:, :2] - t).reshape(-1)
        j[:, 0, 0], j[:, 0, 2], j[:, 0, 3] = sx[:, 0], sx[:, 2], -sx[:, 1]
        j[:, 1, 0], j[:, 1, 1], j[:, 1, 3] = sx[:, 1], -sx[:, 2], sx[:, 0]
        jw = j.reshape(-1, 6) * sw
        step = np.linalg.solve(jw.T @ jw, jw.T @ (r * sw[:, 0]))
        log_s += step[0]
        rot = rotvec_to_matrix(step[1:4]) @ rot
        t = t + step[4:6]
        if np.abs(step).max() < 1e-9:
            break
    return WeakPerspectivePose(float(log_s), matrix_to_rotvec(rot), float(t[0]), float(t[1]), 0.0)
