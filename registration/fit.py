"""Fitting the morphable model to 3D points: similarity pose plus prior-regularised shape.

Minimises ``sum_i w_i r_i^T M_i r_i + lam |alpha / sigma|^2`` with ``r_i = s R (mean_i + B_i alpha)
+ t - y_i`` by Gauss-Newton on shape and similarity together (:mod:`d3dmm.optim.gauss_newton`),
from the given fit or the mean shape's Umeyama similarity. ``M_i`` is the identity, or
``a I + n n^T`` about a normal ``n``: point to plane (scan matches), or point to line in the
image (``a = 0``, ``n`` in the image plane: an outline point, its depth free). ``lam`` is the
variance of the points' noise in mm^2, so the shape estimate is the MAP one under the model's
Gaussian prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import matrix_to_rotvec
from d3dmm.core.similarity import similarity
from d3dmm.optim.gauss_newton import GaussianPrior, NormalEquations, RotationBlock, State, solve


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
        if ids is None:
            shape = model.instance(self.alpha)
        else:  # only their rows of the basis: the landmark and outline terms ask for a few each step
            shape = model.submodel(np.asarray(ids).reshape(-1), len(self.alpha)).shape(self.alpha)
        return self.scale * shape @ self.rotation.T + self.translation

    def pose(self, pixels_per_mm):
        """The same placement as a weak-perspective pose for an orthographic camera."""
        return WeakPerspectivePose(
            float(np.log(self.scale * pixels_per_mm)), matrix_to_rotvec(self.rotation),
            float(self.translation[0] * pixels_per_mm), float(self.translation[1] * pixels_per_mm),
            float(self.translation[2]),
        )


def _gram(model, ids, basis, w, k):
    """``B_ids^T W B_ids``. The whole basis is orthonormal (its Gram matrix is I), so when
    most vertices are present once with unit weight, I minus the absent vertices' part
    (plus the other entries' own part) is cheaper than the product."""
    n = model.n_vertices
    unit = w == 1.0
    unit_ids = ids[unit]
    present = np.zeros(n, dtype=bool)
    present[unit_ids] = True
    if len(unit_ids) <= n // 2 or present.sum() != len(unit_ids):
        return basis.T @ (basis * np.repeat(w, 3)[:, None])
    absent = np.flatnonzero(~present)
    rest = model.submodel(absent, k).basis
    gram = np.eye(k) - rest.T @ rest
    if not unit.all():
        other = basis.reshape(-1, 3, k)[~unit].reshape(-1, k)
        gram += other.T @ (other * np.repeat(w[~unit], 3)[:, None])
    return gram


def _skew_columns(x):
    """(m, 3, 3): for each point x, the Jacobian of ``w cross x`` with respect to w, i.e. ``-[x]_x``."""
    out = np.zeros((len(x), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = x[:, 2], -x[:, 1]
    out[:, 1, 0], out[:, 1, 2] = -x[:, 2], x[:, 0]
    out[:, 2, 0], out[:, 2, 1] = x[:, 1], -x[:, 0]
    return out


def fit_model(model, ids, targets, weights=None, lam=1.0, n_components=None, iterations=5, init=None,
              allow_scale=True, normals=None, tangent_weight=0.1):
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
    normals : (m, 3) float, optional
        Unit surface normals at the targets (camera frame). Given, the residual counts
        in full along the normal and times ``tangent_weight`` along the surface
        (point-to-plane): the model may slide along the scan to where its shape fits,
        instead of copying the matches' tangential placement.
        A row of zeros keeps that point's residual isotropic (a landmark among scan matches).
    tangent_weight : float or (m,) float
        Weight of the residual's part across ``normals`` (along the surface) relative to its
        part along them (with ``normals``), per point if an array. 0 with a normal in the
        image plane (z = 0) makes a point-to-line term in the image: an outline point, whose
        depth the image does not give (its target's z is then ignored).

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
    sub = model.submodel(ids, k)
    basis, mean = sub.basis, sub.mean
    # Per point the metric w (a I + b n n^T) on the residual: isotropic (a 1, b 0), or along a
    # normal n (b 1) with a = tangent_weight across it (point to plane; 0: point to line).
    iso, along = np.ones(len(ids)), np.zeros(len(ids))
    axis_cam = np.zeros((len(ids), 3))
    if normals is not None:
        normals = np.asarray(normals, dtype=float)
        if normals.shape != targets.shape:
            raise ValueError(f"fit_model normals: expected shape {targets.shape}, got {normals.shape}")
        tangent = np.broadcast_to(np.asarray(tangent_weight, dtype=float), (len(ids),))
        plane = np.any(normals != 0, axis=1)
        iso[plane], along[plane], axis_cam[plane] = tangent[plane], 1.0, normals[plane]
    w_iso, w_n = w * iso, w * along
    w3 = np.repeat(w_iso, 3)
    # The scan matches share one weight (their tangent weight), factored out so that _gram's
    # fast path serves them.
    values, counts = np.unique(iso[iso > 0], return_counts=True)
    common = float(values[np.argmax(counts)]) if len(values) else 1.0
    gram = common * _gram(model, ids, basis, w_iso / common, k)
    directional = np.any(w_n != 0)
    prior = lam / model.variances[:k]
    alpha = np.zeros(k)
    if init is not None:
        m = min(k, len(init.alpha))
        alpha[:m] = init.alpha[:m]
    if init is not None:
        # From the given placement: a similarity to these targets would copy their tangential
        # placement (closest points keep the start's), which point to plane is meant to undo.
        s, rot, t = (init.scale if allow_scale else 1.0), init.rotation, init.translation
    else:
        # Points without an isotropic part (outline points, depth unknown) stay out of the start's similarity.
        w_sim = np.where(iso > 0, w, 0.0) if np.any(iso > 0) else w
        s, rot, t = similarity(mean + (basis @ alpha).reshape(-1, 3), targets, w_sim, allow_scale)
    n_pose = 7 if allow_scale else 6

    # Step: (alpha, omega, tau[, sigma]), the model-frame increment x <- exp(sigma) exp([omega]) x + tau.
    # State.x: alpha, 0 in omega's slots, the camera-frame translation in tau's and the scale in sigma's
    # (without scale, s stays the rigid similarity's 1).
    rotation = RotationBlock(k, side="right")

    def placement(state):
        """``(s, R, t)`` of ``state``."""
        return state.x[k + 6] if allow_scale else 1.0, state.rotation, state.x[k + 3 : k + 6]

    def normal_equations(state):
        alpha = state.x[:k]
        s, rot, t = placement(state)
        x = mean + (basis @ alpha).reshape(-1, 3)
        local = ((targets - t) @ rot) / s  # targets in the model frame
        r = (local - x).reshape(-1)
        pose_j = np.concatenate([_skew_columns(x), np.broadcast_to(np.eye(3), (len(x), 3, 3))], axis=2)
        if allow_scale:
            pose_j = np.concatenate([pose_j, x[:, :, None]], axis=2)
        pose_j = pose_j.reshape(-1, n_pose)
        h = np.zeros((k + n_pose, k + n_pose))
        wp = pose_j * w3[:, None]
        h[:k, :k] = gram
        h[:k, k:] = basis.T @ wp
        h[k:, k:] = pose_j.T @ wp
        g = np.concatenate([basis.T @ (w3 * r), wp.T @ r])
        cost = r @ (w3 * r)
        if directional:
            # The directional part of the metric as one extra row per point (n in the model frame).
            n_local = axis_cam @ rot
            nb = np.einsum("mc,mck->mk", n_local, basis.reshape(-1, 3, k))
            npj = np.einsum("mc,mcp->mp", n_local, pose_j.reshape(-1, 3, n_pose))
            rn = np.sum(n_local * r.reshape(-1, 3), axis=1)
            h[:k, :k] += nb.T @ (nb * w_n[:, None])
            h[:k, k:] += nb.T @ (npj * w_n[:, None])
            h[k:, k:] += npj.T @ (npj * w_n[:, None])
            g += np.concatenate([nb.T @ (w_n * rn), npj.T @ (w_n * rn)])
            cost += rn @ (w_n * rn)
        h[k:, :k] = h[:k, k:].T
        return NormalEquations(h, g, cost)

    def prior_precision(state):
        # The data term is in model mm; dividing the prior by s^2 keeps lam in camera mm^2.
        return np.concatenate([prior / placement(state)[0] ** 2, np.zeros(n_pose)])

    def move(state, step):
        # The model-frame increment mapped back to the camera: the rotation composed on the right.
        s, rot, t = placement(state)
        x = state.x.copy()
        x[:k] = x[:k] + step[:k]
        x[k + 3 : k + 6] = t + s * rot @ step[k + 3 : k + 6]
        if allow_scale:
            x[k + 6] = s * np.exp(step[k + 6])
        return State(x, rotation.compose(rot, step))

    start = State(np.concatenate([alpha, np.zeros(3), t, [s] if allow_scale else []]), rot)
    fit = solve(normal_equations, start, iterations=iterations, prior=GaussianPrior(prior_precision), update=move)
    s, rot, t = placement(fit)
    return ModelFit(alpha=fit.x[:k].copy(), scale=float(s), rotation=rot, translation=t.copy())
