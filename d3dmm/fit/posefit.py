"""Weak-perspective pose from 2D landmarks, for a given 3D shape, and the projection's Jacobian
(shared by every Gauss-Newton fit to image positions)."""

from __future__ import annotations

import math

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import matrix_to_rotvec
from d3dmm.optim.gauss_newton import Residuals, RotationBlock, State, solve, solve_linear


def _initial(points3d, points2d):
    """Affine camera by least squares, then its nearest scaled rotation."""
    a = np.column_stack([points3d, np.ones(len(points3d))])
    # Normal equations: a 4 x 4 solve is several times faster than lstsq's SVD here.
    cam = solve_linear(a.T @ a, a.T @ points2d)  # (4, 2)
    rows, scale = nearest_rows(cam[:3].T)
    (a0, a1, a2), (b0, b1, b2) = rows
    rot = np.array([rows[0], rows[1], [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]])
    return scale, rot, cam[3]


def nearest_rows(m):
    """The orthonormal rows nearest a ``(2, 3)`` matrix (its polar factor, ``U V^T`` of its SVD)
    and the mean of its two singular values.

    In closed form: the polar factor is ``(M M^T)^(-1/2) M``, and a 2 x 2 matrix ``A`` with
    determinant ``d`` has the square root ``(A + sqrt(d) I) / sqrt(tr A + 2 sqrt(d))``, the
    denominator being the sum of the singular values of ``M``. numpy's SVD costs several times
    more for this one small matrix, which every fit's start decomposes.
    """
    (p, q, r), (u, v, w) = m.tolist()
    a, b, c = p * p + q * q + r * r, p * u + q * v + r * w, u * u + v * v + w * w
    root_det = math.sqrt(max(a * c - b * b, 0.0))
    total = math.sqrt(a + c + 2.0 * root_det)  # sigma_1 + sigma_2
    if not root_det > 1e-6 * (a + c):  # (nearly) rank 1: the SVD picks a second row itself
        u_, sv, vt = np.linalg.svd(m, full_matrices=False)
        return u_ @ vt, float(np.mean(sv))
    # (A + sqrt(d) I) / total is A's square root; its inverse, times M.
    s00, s01, s11 = (a + root_det) / total, b / total, (c + root_det) / total
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    rows = np.array([[i00 * p + i01 * u, i00 * q + i01 * v, i00 * r + i01 * w],
                     [i01 * p + i11 * u, i01 * q + i11 * v, i01 * r + i11 * w]])
    return rows, total / 2.0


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
    fit = pose_state(points3d, points2d, weights, iterations)
    log_s, t = fit.x[0], fit.x[4:6]
    return WeakPerspectivePose(float(log_s), matrix_to_rotvec(fit.rotation), float(t[0]), float(t[1]), 0.0)


def pose_state(points3d, points2d, weights=None, iterations=4):
    """:func:`fit_pose` of checked points as a Gauss-Newton :class:`State` ``(log s, 0, 0, 0, tx, ty)``
    with its rotation matrix (for a fit that continues from it)."""
    w = np.ones(len(points3d)) if weights is None else np.asarray(weights, dtype=float)
    s, rot, t = _initial(points3d, points2d)
    sw = np.sqrt(np.repeat(w, 2))[:, None]
    basis = np.zeros((len(points3d), 3, 0))  # no shape parameters: the Jacobian's pose columns only

    def residuals(state):
        # Parameters (log s, rotation vector, t), the rotation applied on the left (R <- exp(w) R).
        log_s, rot, t = state.x[0], state.rotation, state.x[4:6]
        x = points3d @ rot.T
        scale = np.exp(log_s)
        r = (points2d - scale * x[:, :2] - t).reshape(-1)
        j = projection_jacobian(x, scale, rot, basis).reshape(-1, 6)
        return Residuals(r * sw[:, 0], j * sw)  # square-root weights on both

    start = State(np.array([math.log(max(s, 1e-12)), 0.0, 0.0, 0.0, t[0], t[1]]), rot)
    return solve(residuals, start, rotation=RotationBlock(1), iterations=iterations, tol=1e-9)


def projection_jacobian(x, scale, rotation, basis):
    """d(image position)/d(shape coefficients, log scale, rotation vector, translation).

    For the pose update ``R <- exp([w]) R`` of a weak-perspective projection ``s (R v)[:2] + t``.

    Parameters
    ----------
    x : (m, 3) float, mm
        The points rotated, ``v @ R.T``.
    scale : float, px/mm
    rotation : (3, 3) float
    basis : (m, 3, k) float
        The points' shape basis (mm per coefficient); ``k = 0`` for the pose alone.

    Returns
    -------
    (m, 2, k + 6) float
        Filled in place (this runs at every fit's start: no temporaries).
    """
    m, k = len(x), basis.shape[2]
    j = np.zeros((m, 2, k + 6))
    if k:
        np.matmul(rotation[:2], basis, out=j[:, :, :k])  # (2, 3) @ (m, 3, k)
        j[:, :, :k] *= scale
    sx = scale * x
    j[:, 0, k], j[:, 1, k] = sx[:, 0], sx[:, 1]
    j[:, 0, k + 2], j[:, 0, k + 3] = sx[:, 2], -sx[:, 1]
    j[:, 1, k + 1], j[:, 1, k + 3] = -sx[:, 2], sx[:, 0]
    j[:, 0, k + 4], j[:, 1, k + 5] = 1.0, 1.0
    return j
