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

import weakref
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg.lapack import dposv, dpotrs

from d3dmm.core.contour import CandidateTable
from d3dmm.core.landmarks import check_landmarks
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import matrix_to_rotvec
from d3dmm.fit.posefit import fit_pose, pose_state, projection_jacobian
from d3dmm.optim.gauss_newton import NormalEquations, RotationBlock, State, solve


def _usable(model, landmarks):
    landmarks = check_landmarks(landmarks)
    use = model.defined_landmarks
    use = use[np.isfinite(landmarks[use]).all(axis=1)]
    if len(use) < 4:
        raise ValueError(f"landmarks: {len(use)} usable, need at least 4 the model defines")
    return landmarks, use


def mean_shape_fit(model, landmarks, iterations=4):
    """``(alpha = 0, pose)``: the mean shape posed by the landmarks (``iterations``: :func:`fit_pose`'s)."""
    landmarks, use = _usable(model, landmarks)
    return np.zeros(model.n_components), fit_pose(_plan(model, use, 0, None).mean, landmarks[use], iterations=iterations)


def landmark_linear_fit(model, landmarks, lam=4.0, n_components=None, iterations=10, pose=None, contour=None):
    """Shape and pose from 2D landmarks.

    The cost is the landmarks' squared reprojection error plus the shape prior,
    ``|x - s R[:2] (m + B a) - t|^2 + lam sum_j a_j^2 / var_j``. Shape is linear in it for a
    fixed pose, so it is solved in closed form at every pose (variable projection, Golub and
    Pereyra) and Gauss-Newton moves the pose alone, by the Schur complement of the joint
    normal equations (Kaufman's Jacobian of the projected residual): a 6 x 6 step that accounts
    for the shape's correlation with pose, where alternating the two, as Aldrian and Smith
    describe, converges slowly. It reaches the joint minimum in fewer steps than Gauss-Newton
    on shape and pose together (see ``START_ITERATIONS``), each step cheaper.

    Parameters
    ----------
    model : MorphableModel
    landmarks : (68, 2) float, px; NaN where unknown
    lam : float, px^2
        Landmark noise variance (the prior's weight).
    n_components : int, optional
    iterations : int
        Gauss-Newton steps of the pose.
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
    landmarks, use = _usable(model, landmarks)
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    plan = _plan(model, use, k, contour)
    target = landmarks[use]
    seed = pose_state(plan.mean, target) if pose is None else State(np.array([pose.log_scale, 0.0, 0.0, 0.0, pose.tx, pose.ty]), pose.rotation)
    alpha, state = _variable_projection(plan, target, lam / model.variances[:k], iterations, seed)
    full = np.zeros(model.n_components)
    full[:k] = alpha
    t = state.x[4:6]
    return full, WeakPerspectivePose(float(state.x[0]), matrix_to_rotvec(state.rotation), float(t[0]), float(t[1]), 0.0)


def _variable_projection(plan, target, prior, iterations, seed):
    """:func:`landmark_linear_fit`'s solve on a plan: ``(alpha (k,) mm, State of the pose)``.

    ``prior`` ``(k,)``: lam / variances; ``seed``: the pose's start (a :func:`pose_state`).
    """
    k, n = len(prior), len(target)
    mean, basis = plan.mean, plan.basis
    if plan.table is not None:
        mean, basis = mean.copy(), basis.copy()  # the jaw's rows change with the outline
    flat_basis = basis.reshape(3 * n, k)  # a view: it follows the jaw's rows
    no_shape = np.zeros((n, 3, 0))
    fitted = [np.zeros(k)]

    def shape_at(log_s, rot, t):
        """The best shape at this pose: ``(alpha, scaled shape block A (2L, k), Cholesky of the normal matrix)``."""
        if plan.table is not None:
            # The jaw's vertices follow the outline of the current shape at the current pose.
            local = plan.local_mean + (plan.local_flat @ fitted[0]).reshape(-1, 3)
            picked = plan.table.pick(local, rot)
            mean[plan.rows] = plan.local_mean[picked]
            basis[plan.rows] = plan.local_basis[picked]
        s = np.exp(log_s)
        a = np.matmul(rot[:2], basis).reshape(2 * n, k)  # d(image position)/d(alpha), (2L, k)
        a *= s
        b = (target - s * (mean @ rot[:2].T) - t).reshape(-1)
        if k == 0:  # the mean shape: a pose fit
            return fitted[0], a, None
        h = a.T @ a
        h.reshape(-1)[:: k + 1] += prior  # positive definite: the prior's precision is
        # LAPACK's Cholesky solve directly: numpy's and scipy's wrappers cost more than the
        # (k x k) solve itself here, and the start runs this at every step of every fit.
        factor, alpha, info = dposv(h, a.T @ b)
        if info:
            raise np.linalg.LinAlgError(f"landmark fit: the shape's normal matrix is not positive definite ({info})")
        fitted[0] = alpha
        return alpha, a, factor

    def evaluate(state):
        # Pose parameters (log s, rotation vector, t), the rotation applied on the left.
        log_s, rot, t = state.x[0], state.rotation, state.x[4:6]
        alpha, a, factor = shape_at(log_s, rot, t)
        s = np.exp(log_s)
        x = (mean + (flat_basis @ alpha).reshape(n, 3)) @ rot.T  # (L, 3), rotated shape
        r = (target - (s * x[:, :2] + t)).reshape(-1)
        j = projection_jacobian(x, s, rot, no_shape).reshape(-1, 6)
        schur = j.T @ j
        if factor is not None:
            aj = a.T @ j
            schur -= aj.T @ dpotrs(factor, aj)[0]
        return NormalEquations(schur, j.T @ r, float(r @ r + alpha @ (prior * alpha)))

    fit = solve(evaluate, seed, rotation=RotationBlock(1), iterations=iterations, tol=1e-10)
    return shape_at(fit.x[0], fit.rotation, fit.x[4:6])[0], fit  # the shape at the final pose


@dataclass(frozen=True, eq=False)
class _Plan:
    """What a landmark fit needs of the model for one landmark set, kept between fits.

    ``mean (L, 3)`` and ``basis (L, 3, k)`` are the landmarks' rows; with outline candidates,
    ``table`` indexes ``local_mean (V, 3)`` and ``local_basis (V, 3, k)`` (every candidate
    vertex; ``local_flat`` is it as ``(3 V, k)``) and ``rows (J,)`` are the jaw landmarks' rows
    in ``mean``. ``source`` is the candidates' mapping the plan was made from.
    """

    mean: np.ndarray
    basis: np.ndarray
    table: CandidateTable | None = None
    rows: np.ndarray | None = None
    local_mean: np.ndarray | None = None
    local_basis: np.ndarray | None = None
    local_flat: np.ndarray | None = None
    source: dict | None = None


_PLANS = weakref.WeakKeyDictionary()  # model -> {(landmarks, k, id of the candidates): _Plan}
_MAX_PLANS = 64  # per model: landmark sets differ only where points are missing


def _plan(model, use, k, contour):
    """The cached :class:`_Plan` of ``model`` for the landmarks ``use`` (iBUG), ``k`` components."""
    # The candidates by identity (their mapping is made once per model and kept; one changed in
    # place is not seen), checked against the plan's own reference, which also keeps that
    # identity from being reused: hashing 17 arrays' bytes cost more than a start's Gauss-Newton step.
    key = (use.tobytes(), k, None if contour is None else id(contour))
    plans = _PLANS.setdefault(model, {})
    plan = plans.get(key)
    if plan is not None and plan.source is contour:
        return plan
    source = contour
    if contour is not None:
        used = set(use.tolist())
        contour = {i: np.asarray(c) for i, c in contour.items() if i in used}
    sub = model.landmark_submodel(use, k)
    plan = _Plan(sub.mean, sub.basis.reshape(len(use), 3, k), source=source)
    if contour:
        every = np.unique(np.concatenate(list(contour.values())))
        local = model.submodel(every, k)
        # Candidates as indices into `every`.
        table = CandidateTable.of({i: np.searchsorted(every, c) for i, c in contour.items()}, local.mean)
        rows = np.array([int(np.flatnonzero(use == i)[0]) for i in table.landmarks.tolist()])
        local_basis = local.basis.reshape(len(every), 3, k)
        plan = replace(plan, table=table, rows=rows, local_mean=local.mean, local_basis=local_basis,
                       local_flat=local_basis.reshape(3 * len(every), k))
    if len(plans) >= _MAX_PLANS:
        plans.clear()
    plans[key] = plan
    return plan


START_KINDS = ("landmark_fit", "landmark_contour_fit", "mean_shape")

# The start's Gauss-Newton steps of the pose (the shape solved at each). 3 steps leave its
# landmarks within 0.42 px (median 0.03) and its shape within 0.36 standard deviations of the
# converged fit on annotated renders (measured on 20: the joint Gauss-Newton of 6 steps, the start
# before, was within 1.31 px, median 0.01, and 0.32 standard deviations), at 1.5 times less time.
START_ITERATIONS = 3
POSE_ITERATIONS = 1  # the pose only seeds the joint fit, which refines it


def cascade_start(model, landmarks, n_shape, kind="landmark_fit", sigma_mm=2.0, iterations=START_ITERATIONS):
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
    iterations : int
        The landmark fit's Gauss-Newton steps (see ``START_ITERATIONS``).

    Returns
    -------
    alpha_std : (n_shape,) float, standard deviations
    pose : WeakPerspectivePose, px
    """
    if kind not in START_KINDS:
        raise ValueError(f"cascade start: expected one of {', '.join(START_KINDS)}, got {kind!r}")
    landmarks, use = _usable(model, landmarks)
    k = min(n_shape, model.n_components)
    out = np.zeros(n_shape)
    if kind == "mean_shape":
        return out, fit_pose(_plan(model, use, 0, None).mean, landmarks[use], iterations=4)
    contour = None
    if kind == "landmark_contour_fit":
        from d3dmm.core.contour import contour_candidates

        contour = contour_candidates(model)  # cached per model
    # One plan serves both fits: its mean rows are the mean shape's (the jaw's move only in a copy).
    plan = _plan(model, use, k, contour)
    target = landmarks[use]
    seed = pose_state(plan.mean, target, iterations=POSE_ITERATIONS)
    lam = (sigma_mm * np.exp(seed.x[0])) ** 2
    alpha, state = _variable_projection(plan, target, lam / model.variances[:k], iterations, seed)
    out[:k] = alpha / model.std[:k]
    t = state.x[4:6]
    return out, WeakPerspectivePose(float(state.x[0]), matrix_to_rotvec(state.rotation), float(t[0]), float(t[1]), 0.0)
