"""Fitting the morphable model to 3D points: similarity pose plus prior-regularised shape.

Minimises ``sum_i w_i |s R (mean_i + B_i alpha) + t - y_i|^2 + lam |alpha / sigma|^2`` by
alternating the similarity (Umeyama, closed form) and the shape (a ridge system in
the model frame). ``lam`` is the variance of the points' noise in mm^2, so the shape
estimate is the MAP one under the model's Gaussian prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d3dmm.pose import WeakPerspectivePose
from d3dmm.rotation import matrix_to_rotvec, rotvec_to_matrix


@dataclass(frozen=True, eq=False)
class ModelFit:
    """A model instance placed by a similarity in the camera frame.

    Attributes
    ----------
    alpha : (k,) float, mm (the model's first k components)
    scale : float
        Camera mm per model mm.
    rotation : (3, 3) float
    translation : (3,) float, mm
    """

    alpha: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def vertices(self, model, ids=None):
        """Posed vertices ``(n, 3)`` (or those of ``ids``), camera-frame mm."""
        shape = model.instance(self.alpha)
        if ids is not None:
            shape = shape[ids]
        return self.scale * shape @ self.rotation.T + self.translation

    def pose(self, pixels_per_mm):
        """The same placement as a weak-perspective pose for an orthographic camera."""
        return WeakPerspectivePose(
            float(np.log(self.scale * pixels_per_mm)), matrix_to_rotvec(self.rotation),
            float(self.translation[0] * pixels_per_mm), float(self.translation[1] * pixels_per_mm),
            float(self.translation[2]),
        )


def similarity(source, target, weights=None, allow_scale=True):
    """Weighted similarity ``(s, R, t)`` moving ``source`` (m, 3) onto ``target`` (m, 3) (Umeyama)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    cs, ct = source - mu_s, target - mu_t
    cov = (ct * w[:, None]).T @ cs
    u, d, vt = np.linalg.svd(cov)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ sign @ vt
    var_s = float(w @ np.sum(cs**2, axis=1))
    scale = float(np.trace(np.diag(d) @ sign) / var_s) if allow_scale else 1.0
    return scale, rotation, mu_t - scale * rotation @ mu_s


def _gram(model, ids, basis, w3, k, uniform):
    """``B_ids^T W B_ids``. The whole basis is orthonormal (its Gram matrix is I), so with
    uniform weights and most vertices present, I minus the absent vertices' part is cheaper."""
    n = model.n_vertices
    present = np.zeros(n, dtype=bool)
    present[ids] = True
    if uniform and len(ids) > n // 2 and present.sum() == len(ids):
        absent = np.flatnonzero(~present)
        rows = (3 * absent[:, None] + np.arange(3)).reshape(-1)
        rest = model.basis[rows, :k]
        return np.eye(k) - rest.T @ rest
    return basis.T @ (basis * w3[:, None])


def _skew_columns(x):
    """(m, 3, 3): for each point x, the Jacobian of ``w cross x`` with respect to w, i.e. ``-[x]_x``."""
    out = np.zeros((len(x), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = x[:, 2], -x[:, 1]
    out[:, 1, 0], out[:, 1, 2] = -x[:, 2], x[:, 0]
    out[:, 2, 0], out[:, 2, 1] = x[:, 1], -x[:, 0]
    return out


def fit_model(model, ids, targets, weights=None, lam=1.0, n_components=None, iterations=5, init=None,
              allow_scale=True):
    """Fit shape and similarity pose to target points of some vertices.

    Gauss-Newton on shape and pose together, with residuals taken in the model frame
    (where the shape's Jacobian is the constant basis, so its Gram matrix is computed
    once); alternating pose and shape instead converges far too slowly, because shape
    components and pose are correlated.

    Parameters
    ----------
    model : MorphableModel
    ids : (m,) int
        Vertex ids.
    targets : (m, 3) float, camera-frame mm
    weights : (m,) float, optional
    lam : float, mm^2
        Prior weight (the targets' noise variance); larger keeps the shape nearer the mean.
    n_components : int, optional
        Shape components fitted (default all).
    iterations : int
        Gauss-Newton steps.
    init : ModelFit, optional
        Start (default: the mean shape placed by a similarity).
    allow_scale : bool

    Returns
    -------
    ModelFit
    """
    ids = np.asarray(ids)
    targets = np.asarray(targets, dtype=float)
    if len(ids) < 3:
        raise ValueError(f"fit_model: need at least 3 target points, got {len(ids)}")
    k = model.n_components if n_components is None else min(n_components, model.n_components)
    w = np.ones(len(ids)) if weights is None else np.asarray(weights, dtype=float)
    rows = (3 * ids[:, None] + np.arange(3)).reshape(-1)
    basis = model.basis[rows, :k]
    mean = model.mean[ids]
    w3 = np.repeat(w, 3)
    gram = _gram(model, ids, basis, w3, k, uniform=weights is None)
    prior = lam / model.variances[:k]
    alpha = np.zeros(k)
    if init is not None:
        m = min(k, len(init.alpha))
        alpha[:m] = init.alpha[:m]
    s, rot, t = similarity(mean + (basis @ alpha).reshape(-1, 3), targets, w, allow_scale)
    n_pose = 7 if allow_scale else 6
    for _ in range(iterations):
        x = mean + (basis @ alpha).reshape(-1, 3)
        local = ((targets - t) @ rot) / s  # targets in the model frame
        r = (local - x).reshape(-1)
        pose_j = np.concatenate([_skew_columns(x), np.broadcast_to(np.eye(3), (len(x), 3, 3))], axis=2)
        if allow_scale:
            pose_j = np.concatenate([pose_j, x[:, :, None]], axis=2)
        pose_j = pose_j.reshape(-1, n_pose)
        wp = pose_j * w3[:, None]
        h = np.zeros((k + n_pose, k + n_pose))
        # The data term is in model mm; dividing the prior by s^2 keeps lam in camera mm^2.
        h[:k, :k] = gram + np.diag(prior / s**2)
        h[:k, k:] = basis.T @ wp
        h[k:, :k] = h[:k, k:].T
        h[k:, k:] = pose_j.T @ wp
        g = np.concatenate([basis.T @ (w3 * r) - prior / s**2 * alpha, wp.T @ r])
        step = np.linalg.solve(h, g)
        alpha = alpha + step[:k]
        omega, tau = step[k : k + 3], step[k + 3 : k + 6]
        sigma = step[k + 6] if allow_scale else 0.0
        # x_new = exp(sigma) (I + [omega]x) x + tau in the model frame, mapped back to the camera.
        t = t + s * rot @ tau
        rot = rot @ rotvec_to_matrix(omega)
        s = s * np.exp(sigma)
    return ModelFit(alpha=alpha, scale=float(s), rotation=rot, translation=t)
