"""Several images of one face fitted jointly: one shape for all, a pose per image.

- :func:`landmark_joint_fit`: the landmark fit of :mod:`d3dmm.fit.landmark_fit` with the shape
  shared by ``K`` views, through the same Gauss-Newton core (:mod:`d3dmm.optim.gauss_newton`): the
  parameters are ``(alpha (k,), then per view log s, rotation vector, t)``; each view's landmark
  residuals, whitened by its landmark noise ``(sigma_mm s_v)^2`` px^2, are one term; the shape's
  prior is the model's. The jaw follows each view's outline as in the contour-aware fit.
- :func:`cascade_joint`: the cascade from that start, every stage run on each view in its own
  canonical frame, the poses updated per view and the shape by the mean of the views' shape
  updates -- the stage applied to the views' pooled (averaged) features, since it is linear.
"""

from __future__ import annotations

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from d3dmm.fit.posefit import fit_pose, projection_jacobian
from d3dmm.optim.gauss_newton import GaussianPrior, Residuals, State, solve


def _view_points(model, landmarks):
    lm = np.asarray(landmarks, dtype=float)
    use = model.defined_landmarks
    use = use[np.isfinite(lm[use]).all(axis=1)]
    if len(use) < 4:
        raise ValueError(f"landmarks: {len(use)} usable in a view, need at least 4 the model defines")
    return use, lm[use]


def landmark_joint_fit(model, landmarks, sigma_mm=2.0, n_components=None, iterations=10, contour=None, lam=None,
                       correlation=0.0):
    """One shape and a pose per view from the views' 2D landmarks.

    Parameters
    ----------
    model : MorphableModel
    landmarks : sequence of (68, 2) float, px; NaN where unknown
        One per view (K >= 1).
    sigma_mm : float, mm
        The landmarks' noise on the face: view ``v``'s residuals weigh ``1 / (sigma_mm s_v)^2``
        with ``s_v`` its mean-shape pose scale (px/mm), as :func:`d3dmm.fit.landmark_fit.cascade_start`.
    n_components : int, optional
    iterations : int
    contour : dict of int -> (c,) int, optional
        Outline candidates (:func:`d3dmm.core.contour.contour_candidates`): the jaw follows each view's outline.
    lam : float, px^2, optional
        The landmark noise variance in every view instead (the weight ``1 / lam``, as
        :func:`d3dmm.fit.landmark_fit.landmark_linear_fit`'s ``lam``).
    correlation : float in [0, 1]
        The correlation of a landmark's errors across the views (a detector or annotator errs
        alike on one face): each view's weight is divided by ``1 + (K - 1) correlation``, so K
        views weigh as ``K / (1 + (K - 1) correlation)`` independent ones (their effective number)
        and the shape's prior keeps its weight against errors that do not average out. 0: the
        views' errors are independent.

    Returns
    -------
    alpha : (n_components of the model,) float, mm
    poses : list of WeakPerspectivePose
    """
    if len(landmarks) < 1:
        raise ValueError("joint fit: expected at least one view's landmarks")
    if not 0.0 <= correlation <= 1.0:
        raise ValueError(f"joint fit: correlation: expected a value in [0, 1], got {correlation}")
    shared = 1.0 + (len(landmarks) - 1) * correlation
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    views = []
    for lm in landmarks:
        use, target = _view_points(model, lm)
        sub = model.landmark_submodel(use, k)
        pose = fit_pose(sub.mean, target)
        views.append({"use": use, "target": target, "mean": sub.mean.copy(), "basis": sub.basis.reshape(len(use), 3, k),
                      "pose": pose,
                      "weight": 1.0 / (shared * (lam if lam is not None else (sigma_mm * pose.scale) ** 2))})
    if contour is not None:
        from d3dmm.core.contour import outline_vertices

        every = np.unique(np.concatenate(list(contour.values())))
        local = model.submodel(every, k)
        local_basis = local.basis.reshape(-1, 3, k)
        local_contour = {i: np.searchsorted(every, c) for i, c in contour.items()}
    n = k + 6 * len(views)

    def residuals(state):
        alpha = state.x[:k]
        terms = []
        if contour is not None:
            shape = local.mean + local_basis @ alpha
        for v, view in enumerate(views):
            o = k + 6 * v
            rot = state.rotation[v]
            mean, basis = view["mean"], view["basis"]
            if contour is not None:
                rows = {int(i): r for r, i in enumerate(view["use"])}
                for i, j in outline_vertices(local_contour, shape, rot).items():
                    if i in rows:
                        mean[rows[i]] = local.mean[j]
                        basis[rows[i]] = local_basis[j]
            s = np.exp(state.x[o])
            x = (mean + basis @ alpha) @ rot.T
            r = (view["target"] - (s * x[:, :2] + state.x[o + 4 : o + 6])).reshape(-1)
            jv = projection_jacobian(x, s, rot, basis).reshape(-1, k + 6)
            J = np.zeros((len(r), n))
            J[:, :k] = jv[:, :k]
            J[:, o : o + 6] = jv[:, k:]
            w = np.sqrt(view["weight"])
            terms.append(Residuals(w * r, w * J))
        return terms

    def update(state, step):
        x = state.x + step
        rotations = state.rotation.copy()
        for v in range(len(views)):
            o = k + 6 * v
            rotations[v] = rotvec_to_matrix(step[o + 1 : o + 4]) @ state.rotation[v]  # the left side, as RotationBlock
            x[o + 1 : o + 4] = 0.0
        return State(x, rotations)

    x0 = np.zeros(n)
    for v, view in enumerate(views):
        p = view["pose"]
        x0[k + 6 * v : k + 6 * v + 6] = [p.log_scale, 0.0, 0.0, 0.0, p.tx, p.ty]
    start = State(x0, np.stack([view["pose"].rotation for view in views]))
    precision = np.concatenate([1.0 / model.variances[:k], np.zeros(6 * len(views))])
    fit = solve(residuals, start, iterations=iterations, tol=1e-10, prior=GaussianPrior(precision), update=update)
    alpha = np.zeros(model.n_components)
    alpha[:k] = fit.x[:k]
    poses = [WeakPerspectivePose(float(fit.x[k + 6 * v]), matrix_to_rotvec(fit.rotation[v]),
                                 float(fit.x[k + 6 * v + 4]), float(fit.x[k + 6 * v + 5]), 0.0)
             for v in range(len(views))]
    return alpha, poses


# The joint start's shape components: pooled over views, the landmarks' systematic (annotation)
# error does not average out, and 40 components fit it (synthetic 3-view sets, 6 identities:
# depth RMSE of the pooled landmark fit 3.35 mm with 20, 5.48 mm with 40; single views 6.2 and 6.5).
JOINT_START_COMPONENTS = 20
# How alike a landmark's errors are across the views of one face (landmark_joint_fit's correlation):
# a detector or annotator errs alike on one face, and with independent views the joint start weighs
# K views' errors K times and fits what does not average out. Chosen on synthetic 5-view sets of
# data seeds 11 and 17 (not the benchmark's 5), depth RMSE of ours_joint K = 3 / K = 5: 0: 4.44 / 4.53
# and 3.63 / 3.71 mm (K = 5 the worse); 0.75 (seed 17): 3.30 / 3.17; 1: 3.95 / 3.86 and 3.23 / 3.10
# (single views 4.79 and 4.36). 1: the K views' landmarks weigh as one view's, combined across poses.
VIEW_ERROR_CORRELATION = 1.0


def cascade_joint(fitter, images, landmarks, stages=None, start_components=JOINT_START_COMPONENTS,
                  correlation=VIEW_ERROR_CORRELATION):
    """The fitter's cascade on K views of one face: one shape, a pose per view.

    Parameters
    ----------
    fitter : Fitter
    images : sequence of (H, W) or (H, W, 3) arrays (checked)
    landmarks : sequence of (68, 2) float, px
    stages : int, optional
        The cascade's first stages to run (default all).
    start_components : int
        Shape components of the joint landmark start (the cascade's others start at 0).
    correlation : float in [0, 1]
        The landmark errors' correlation across views in the joint start (:func:`landmark_joint_fit`).

    Returns
    -------
    list of FitResult
        One per view, all with the same ``alpha``.
    """
    from d3dmm.fit.cascade import to_canonical_pose
    from d3dmm.fit.result import FitResult

    model, c = fitter.model, fitter.cascade
    contour = None
    if fitter.start.kind == "landmark_contour_fit":
        from d3dmm.core.contour import contour_candidates

        contour = contour_candidates(model)
    alpha, poses = landmark_joint_fit(model, landmarks, fitter.start.sigma_mm, min(start_components, c.n_shape),
                                      contour=contour, correlation=correlation)
    alpha_std = alpha[: c.n_shape] / model.std[: c.n_shape]
    constants = fitter._constants
    views = []
    for image, pose, lm in zip(images, poses, landmarks):
        frame = c.frame(pose)
        views.append((frame, c.feature_image(frame.warp(image)), frame.to_canonical(np.asarray(lm)[c.landmarks]),
                      to_canonical_pose(pose, frame).vector))
    for stage in c.stages[: len(c.stages) if stages is None else stages]:
        updates = [stage.predict(c.sample(hog, constants, np.concatenate([alpha_std, p]), lm_c))
                   for _, hog, lm_c, p in views]
        alpha_std = alpha_std + np.mean([u[: c.n_shape] for u in updates], axis=0)
        views = [(f, h, l, p + u[c.n_shape :]) for (f, h, l, p), u in zip(views, updates)]
    full = np.zeros(model.n_components)
    full[: c.n_shape] = alpha_std * model.std[: c.n_shape]
    jaw = "outline" if fitter.start.kind == "landmark_contour_fit" else "vertices"
    out = []
    for (frame, _, _, p), lm in zip(views, landmarks):
        _, pose = c.to_image(np.concatenate([alpha_std, p])[None], frame)
        out.append(FitResult(full, WeakPerspectivePose.from_vector(pose[0]), model, lm, method="ours_joint", jaw=jaw))
    return out
