"""Landmark-based baselines the discriminative fitter is compared with.

- :func:`landmark_linear_fit`: pose from the landmarks, then shape by prior-regularised
  linear least squares on the 2D landmarks (Aldrian and Smith, PAMI 2013), alternated a
  few times. ``lam`` is the landmarks' noise variance in px^2.
- :func:`mean_shape_fit`: the mean shape with the landmark pose.
"""

from __future__ import annotations

import numpy as np

from d3dmm.posefit import fit_pose


def _usable(model, landmarks):
    landmarks = np.asarray(landmarks, dtype=float)
    if landmarks.shape != (68, 2):
        raise ValueError(f"landmarks: expected shape (68, 2), got {landmarks.shape}")
    use = model.defined_landmarks
    use = use[np.isfinite(landmarks[use]).all(axis=1)]
    if len(use) < 4:
        raise ValueError(f"landmarks: {len(use)} usable, need at least 4 the model defines")
    return landmarks, use


def mean_shape_fit(model, landmarks):
    """``(alpha = 0, pose)``: the mean shape posed by the landmarks."""
    landmarks, use = _usable(model, landmarks)
    return np.zeros(model.n_components), fit_pose(model.landmarks()[use], landmarks[use])


def landmark_linear_fit(model, landmarks, lam=4.0, n_components=None, iterations=10):
    """Shape and pose from 2D landmarks.

    The pose starts from the mean shape. Shape (linear in the landmarks for a fixed pose,
    regularised by the prior) and pose are then refined together by Gauss-Newton:
    alternating the two, as Aldrian and Smith describe, converges slowly, because shape
    components and pose are correlated.

    Parameters
    ----------
    model : MorphableModel
    landmarks : (68, 2) float, px; NaN where unknown
    lam : float, px^2
        Landmark noise variance (the prior's weight).
    n_components : int, optional
    iterations : int

    Returns
    -------
    alpha : (k,) float, mm (all model components; those not fitted are 0)
    pose : WeakPerspectivePose
    """
    from d3dmm.pose import WeakPerspectivePose
    from d3dmm.rotation import matrix_to_rotvec, rotvec_to_matrix

    landmarks, use = _usable(model, landmarks)
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    sub = model.landmark_submodel(use, k)
    basis = sub.basis.reshape(len(use), 3, k)
    mean = sub.mean
    target = landmarks[use]
    prior = lam / model.variances[:k]
    pose = fit_pose(mean, target)
    log_s, rot, t = pose.log_scale, pose.rotation, np.array([pose.tx, pose.ty])
    alpha = np.zeros(k)
    n = len(use)
    for _ in range(iterations):
        s = np.exp(log_s)
        x = (mean + basis @ alpha) @ rot.T  # (L, 3), rotated shape
        r = (target - (s * x[:, :2] + t)).reshape(-1)
        j = np.zeros((n, 2, k + 6))
        j[:, :, :k] = s * np.einsum("ij,ljk->lik", rot[:2], basis)
        j[:, 0, k], j[:, 1, k] = s * x[:, 0], s * x[:, 1]
        j[:, 0, k + 1 : k + 4] = s * np.stack([np.zeros(n), x[:, 2], -x[:, 1]], axis=1)
        j[:, 1, k + 1 : k + 4] = s * np.stack([-x[:, 2], np.zeros(n), x[:, 0]], axis=1)
        j[:, 0, k + 4], j[:, 1, k + 5] = 1.0, 1.0
        j = j.reshape(-1, k + 6)
        h = j.T @ j
        h[np.arange(k), np.arange(k)] += prior
        g = j.T @ r
        g[:k] -= prior * alpha
        step = np.linalg.solve(h, g)
        alpha = alpha + step[:k]
        log_s += step[k]
        rot = rotvec_to_matrix(step[k + 1 : k + 4]) @ rot
        t = t + step[k + 4 :]
        if np.abs(step).max() < 1e-10:
            break
    full = np.zeros(model.n_components)
    full[:k] = alpha
    return full, WeakPerspectivePose(float(log_s), matrix_to_rotvec(rot), float(t[0]), float(t[1]), 0.0)
