"""Shape and pose from 2D landmarks: the landmark-based baselines and the cascade's start.

- :func:`landmark_linear_fit`: pose from the landmarks, then shape by prior-regularised
  linear least squares on the 2D landmarks (Aldrian and Smith, PAMI 2013). ``lam`` is the
  landmarks' noise variance in px^2.
- :func:`mean_shape_fit`: the mean shape with the landmark pose.
- :func:`cascade_start`: where the cascade starts from the landmarks, as the paper has it
  ("the landmarks ... initialize pose and shape parameters"): the landmark fit, its prior
  weighted by a landmark noise given in mm so that it holds at any image scale.
"""

from __future__ import annotations

import numpy as np

from d3dmm.fit.posefit import fit_pose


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


def landmark_linear_fit(model, landmarks, lam=4.0, n_components=None, iterations=10, pose=None, contour=None):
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
    pose : WeakPerspectivePose, optional
        The mean shape's pose from these landmarks (:func:`mean_shape_fit`), when known.
    contour : dict of int -> (c,) int, optional
        Outline candidates (:func:`d3dmm.core.contour.contour_candidates`): each iteration, the jaw
        landmarks' vertices are chosen again on the current shape's outline at the current
        pose (the contour-aware fit); else every landmark keeps its model vertex.

    Returns
    -------
    alpha : (k,) float, mm (all model components; those not fitted are 0)
    pose : WeakPerspectivePose
    """
    from d3dmm.core.pose import WeakPerspectivePose
    from d3dmm.core.rotation import matrix_to_rotvec, rotvec_to_matrix

    landmarks, use = _usable(model, landmarks)
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    sub = model.landmark_submodel(use, k)
    basis = sub.basis.reshape(len(use), 3, k)
    mean = sub.mean
    target = landmarks[use]
    prior = lam / model.variances[:k]
    if pose is None:
        pose = fit_pose(mean, target)
    log_s, rot, t = pose.log_scale, pose.rotation, np.array([pose.tx, pose.ty])
    alpha = np.zeros(k)
    if contour is not None:
        from d3dmm.core.contour import outline_vertices

        contour = {i: c for i, c in contour.items() if i in set(use.tolist())}
        rows_of = {i: int(np.flatnonzero(use == i)[0]) for i in contour}
        every = np.unique(np.concatenate(list(contour.values()))) if contour else np.zeros(0, int)
        local = model.submodel(every, k)
        local_basis = local.basis.reshape(-1, 3, k)
        contour = {i: np.searchsorted(every, c) for i, c in contour.items()}  # indices into `every`
        mean, basis = mean.copy(), basis.copy()
    for _ in range(iterations):
        if contour:
            # The jaw's vertices follow the outline of the current shape at the current pose.
            shape = local.mean + local_basis @ alpha
            for i, j in outline_vertices(contour, shape, rot).items():
                mean[rows_of[i]] = local.mean[j]
                basis[rows_of[i]] = local_basis[j]
        s = np.exp(log_s)
        x = (mean + basis @ alpha) @ rot.T  # (L, 3), rotated shape
        r = (target - (s * x[:, :2] + t)).reshape(-1)
        j = projection_jacobian(x, s, rot, basis).reshape(-1, k + 6)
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
        The points' shape basis (mm per coefficient).

    Returns
    -------
    (m, 2, k + 6) float
        Filled in place (this runs at every fit's start: no temporaries).
    """
    m, k = len(x), basis.shape[2]
    j = np.zeros((m, 2, k + 6))
    np.matmul(rotation[:2], basis, out=j[:, :, :k])  # (2, 3) @ (m, 3, k)
    j[:, :, :k] *= scale
    sx = scale * x
    j[:, 0, k], j[:, 1, k] = sx[:, 0], sx[:, 1]
    j[:, 0, k + 2], j[:, 0, k + 3] = sx[:, 2], -sx[:, 1]
    j[:, 1, k + 1], j[:, 1, k + 3] = -sx[:, 2], sx[:, 0]
    j[:, 0, k + 4], j[:, 1, k + 5] = 1.0, 1.0
    return j


START_KINDS = ("landmark_fit", "landmark_contour_fit", "mean_shape")


def cascade_start(model, landmarks, n_shape, kind="landmark_fit", sigma_mm=2.0):
    """The cascade's starting estimate from 2D landmarks.

    Parameters
    ----------
    model : MorphableModel
    landmarks : (68, 2) float, px; NaN where unknown
    n_shape : int
        Shape coefficients the cascade regresses.
    kind : {"landmark_fit", "landmark_contour_fit", "mean_shape"}
        ``landmark_fit``: :func:`landmark_linear_fit` of the first ``n_shape`` components;
        ``landmark_contour_fit``: the same with the jaw on the model's outline (for landmarks
        annotated as people do, whose jaw points follow the outline); ``mean_shape``: the
        mean shape with the landmark pose (fitter files that do not record their start).
    sigma_mm : float, mm
        The landmarks' noise on the face (``landmark_fit``): the prior's weight is
        ``(sigma_mm * s)^2`` px^2, with ``s`` the mean shape's pose scale in px per mm.

    Returns
    -------
    alpha_std : (n_shape,) float, standard deviations
    pose : WeakPerspectivePose, px
    """
    alpha, pose = mean_shape_fit(model, landmarks)
    k = min(n_shape, model.n_components)
    if kind in ("landmark_fit", "landmark_contour_fit"):
        contour = None
        if kind == "landmark_contour_fit":
            from d3dmm.core.contour import contour_candidates

            contour = contour_candidates(model)  # cached per model
        alpha, pose = landmark_linear_fit(model, landmarks, lam=(sigma_mm * np.exp(pose.log_scale)) ** 2,
                                          n_components=k, pose=pose,
                                          contour=contour)
    elif kind != "mean_shape":
        raise ValueError(f"cascade start: expected one of {', '.join(START_KINDS)}, got {kind!r}")
    out = np.zeros(n_shape)
    out[:k] = alpha[:k] / model.std[:k]
    return out, pose
