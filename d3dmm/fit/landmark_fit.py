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

from d3dmm.core.landmarks import check_landmarks
from d3dmm.fit.posefit import fit_pose, projection_jacobian
from d3dmm.optim.gauss_newton import GaussianPrior, Residuals, RotationBlock, State, solve


def _usable(model, landmarks):
    landmarks = check_landmarks(landmarks)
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
    from d3dmm.core.rotation import matrix_to_rotvec

    landmarks, use = _usable(model, landmarks)
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    sub = model.landmark_submodel(use, k)
    basis = sub.basis.reshape(len(use), 3, k)
    mean = sub.mean
    target = landmarks[use]
    prior = lam / model.variances[:k]
    if pose is None:
        pose = fit_pose(mean, target)
    if contour is not None:
        from d3dmm.core.contour import outline_vertices

        contour = {i: c for i, c in contour.items() if i in set(use.tolist())}
        rows_of = {i: int(np.flatnonzero(use == i)[0]) for i in contour}
        every = np.unique(np.concatenate(list(contour.values()))) if contour else np.zeros(0, int)
        local = model.submodel(every, k)
        local_basis = local.basis.reshape(-1, 3, k)
        contour = {i: np.searchsorted(every, c) for i, c in contour.items()}  # indices into `every`
        mean, basis = mean.copy(), basis.copy()

    def residuals(state):
        # Parameters (alpha, log s, rotation vector, t), the rotation applied on the left.
        alpha, log_s, rot, t = state.x[:k], state.x[k], state.rotation, state.x[k + 4 :]
        if contour:
            # The jaw's vertices follow the outline of the current shape at the current pose.
            shape = local.mean + local_basis @ alpha
            for i, j in outline_vertices(contour, shape, rot).items():
                mean[rows_of[i]] = local.mean[j]
                basis[rows_of[i]] = local_basis[j]
        s = np.exp(log_s)
        x = (mean + basis @ alpha) @ rot.T  # (L, 3), rotated shape
        r = (target - (s * x[:, :2] + t)).reshape(-1)
        return Residuals(r, projection_jacobian(x, s, rot, basis).reshape(-1, k + 6))

    start = State(np.concatenate([np.zeros(k), [pose.log_scale, 0.0, 0.0, 0.0, pose.tx, pose.ty]]), pose.rotation)
    fit = solve(residuals, start, rotation=RotationBlock(k + 1), iterations=iterations, tol=1e-10,
                prior=GaussianPrior(np.concatenate([prior, np.zeros(6)])))
    full = np.zeros(model.n_components)
    full[:k] = fit.x[:k]
    log_s, t = fit.x[k], fit.x[k + 4 :]
    return full, WeakPerspectivePose(float(log_s), matrix_to_rotvec(fit.rotation), float(t[0]), float(t[1]), 0.0)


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
