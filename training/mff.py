"""Analysis-by-synthesis fitting from several image features (after Romdhani and Vetter, CVPR 2005).

The paper's generative baseline, the Multi-Features Framework, fits shape, albedo, pose and
lighting to an image by comparing a synthesis of the model with it. This is that family's
fitter, built from the same parts as the rest of d3dmm:

- pixel intensities at a fixed set of the face's vertices, visible at the current estimate
  (one ray cast per resolution level), against the model's colour there: albedo (mean plus
  its first components) times second-order spherical-harmonics shading of the current
  normals, the nine lighting coefficients per colour channel solved in closed form each
  iteration (a model without an albedo part has one constant albedo, and the per-channel
  lighting is the sample's colour gain);
- the 2D landmarks, the jaw's vertices chosen on the model's outline at the current pose;
- the model's outline against the image's edges (a truncated distance transform of Canny
  edges);
- the Gaussian priors of shape and albedo;

minimised by damped Gauss-Newton (pixel residuals robustly weighted, Huber), coarse to fine
over an image pyramid. What it models is Lambertian-like shading without cast shadows or
highlights; ``[data] specular`` and ``shadows`` give the renders both, and ``albedo_detail``
an albedo it cannot express.
"""

from __future__ import annotations

import time
import cv2
import numpy as np

from d3dmm.core.contour import contour_candidates, outline_vertices
from d3dmm.fit.posefit import projection_jacobian
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.mesh import border_vertices, vertex_normals
from d3dmm.render.renderer import MeshRenderer
from d3dmm.core.rotation import matrix_to_rotvec, rotvec_to_matrix
from d3dmm.optim.gauss_newton import GaussianPrior, NormalEquations, Residuals, State, huber_weights, iterate

SAMPLE_SEED = 7


def _bilinear(image, xy):
    """``image`` (H, W, C) sampled at ``xy`` (N, 2) px (x, y), bilinearly, clamped to the frame."""
    h, w = image.shape[:2]
    x = np.clip(xy[:, 0], 0, w - 1.001)
    y = np.clip(xy[:, 1], 0, h - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def sh_basis(normals):
    """Second-order spherical-harmonics basis of unit normals, ``(n, 9)`` (constants folded
    into the lighting coefficients)."""
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    return np.column_stack([np.ones_like(x), x, y, z, x * y, x * z, y * z, x * x - y * y, 3 * z * z - 1])


class _Level:
    """One pyramid level: the image, its gradients, and the edge distance with its gradient."""

    def __init__(self, image, factor):
        self.factor = factor
        img = image.astype(np.float32) / 255.0
        if factor > 1:
            img = cv2.resize(img, (max(img.shape[1] // factor, 8), max(img.shape[0] // factor, 8)),
                             interpolation=cv2.INTER_AREA)
        self.image = img
        self.scale = img.shape[1] / image.shape[1]  # level px per image px
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        self.stack = np.concatenate([img, gx, gy], axis=2)  # (H, W, 9)
        grey = cv2.cvtColor(np.clip(img * 255, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        edges = cv2.Canny(cv2.GaussianBlur(grey, (0, 0), 1.0), 30, 90)
        dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
        self.dist = np.stack([dist, cv2.Sobel(dist, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
                              cv2.Sobel(dist, cv2.CV_32F, 0, 1, ksize=3) / 8.0], axis=2)


class MultiFeatureFitter:
    """Analysis-by-synthesis fitting of one model to images.

    Parameters
    ----------
    model : MorphableModel
    settings : d3dmm.training.config.MffConfig
    """

    def __init__(self, model, settings):
        self.model = model
        self.settings = settings
        s = settings
        self.ks = min(s.shape_components, model.n_components)
        self.has_albedo = model.albedo_mean is not None
        self.kb = min(s.albedo_components, len(model.albedo_variances)) if self.has_albedo else 0
        face = np.flatnonzero(model.regions["face"] & ~border_vertices(model.triangles, model.n_vertices))
        rng = np.random.default_rng(SAMPLE_SEED)
        self.sampled = np.sort(rng.choice(face, min(s.vertices, len(face)), replace=False))
        self.candidates = contour_candidates(model)
        self.landmark_ids = model.landmark_ids
        self.std = model.std[: self.ks]
        self.basis = model.basis[:, : self.ks].reshape(model.n_vertices, 3, self.ks) * self.std
        if self.has_albedo:
            a_std = np.sqrt(model.albedo_variances[: self.kb])
            basis = model.albedo_basis[:, : self.kb].reshape(model.n_vertices, 3, self.kb)
            self.albedo_basis = basis[self.sampled] * a_std  # (m, 3, kb), per standard deviation
            self.albedo_mean = model.albedo_mean[self.sampled]
        else:
            self.albedo_basis = np.zeros((len(self.sampled), 3, 0))
            self.albedo_mean = np.full((len(self.sampled), 3), 0.6)

    @property
    def albedo_note(self):
        """What the fitter does for albedo, for the report."""
        if self.has_albedo:
            return f"the model's albedo mean and first {self.kb} components"
        return "one constant albedo (the model has no albedo part), with a per-channel colour gain"

    def fit(self, image, alpha, pose, landmarks, prior_sigma=None):
        """Refine a shape and pose on ``image``.

        Parameters
        ----------
        image : (H, W, 3) uint8 RGB, or (H, W) grey
        alpha : (k,) float, mm
            The start's shape (components past ``shape_components`` are kept).
        pose : WeakPerspectivePose
        landmarks : (68, 2) float, px (NaN where unknown)
        prior_sigma : (j,) float, optional
            Trust the start's first ``j`` shape coefficients to this many standard deviations:
            their prior is centred on the start with this spread (a start with a known
            error: a trained cascade's) instead of on the mean with spread 1.

        Returns
        -------
        alpha : (k,) float, mm
        pose : WeakPerspectivePose
        info : dict
            ``seconds``, ``iterations``, the final ``pixel_rms`` and ``albedo``.
        """
        alpha, poses, info = self.fit_joint([image], alpha, [pose], [landmarks], prior_sigma)
        return alpha, poses[0], info

    def fit_joint(self, images, alpha, poses, landmarks, prior_sigma=None, correlation=0.0):
        """Refine one shape and one albedo shared by K images of a face, a pose and a lighting per image.

        The albedo is the face's, so it is shared as the shape is: the appearance space is pinned
        down by the views together. Each view's terms are :meth:`fit`'s; K = 1 is :meth:`fit`.

        Parameters
        ----------
        images : list of (H, W, 3) uint8 RGB, or (H, W) grey
        alpha : (k,) float, mm
            The start's shared shape (components past ``shape_components`` are kept).
        poses : list of WeakPerspectivePose
            One per image.
        landmarks : list of (68, 2) float, px (NaN where unknown)
            One per image.
        prior_sigma : (j,) float, optional
            As :meth:`fit`'s.
        correlation : float in [0, 1]
            How alike the landmarks' errors are across the views: each view's landmark term is
            divided by ``1 + (K - 1) correlation`` (:func:`d3dmm.fit.joint.landmark_joint_fit`); the
            pixels' and edges' errors are the images' own.

        Returns
        -------
        alpha : (k,) float, mm
        poses : list of WeakPerspectivePose
        info : dict
            ``seconds``, ``iterations``, ``pixel_rms`` (the views' mean, at the end) and ``albedo``.
        """
        t0 = time.perf_counter()
        n_views = len(images)
        if n_views < 1 or len(poses) != n_views or len(landmarks) != n_views:
            raise ValueError(f"mff joint fit: expected one pose and one set of landmarks per image, got "
                             f"{n_views} images, {len(poses)} poses, {len(landmarks)} landmark sets")
        s, model = self.settings, self.model
        ks, kb = self.ks, self.kb
        alpha = np.asarray(alpha, dtype=float).copy()
        a = alpha[:ks] / self.std
        prior_mean, prior_w = np.zeros(ks), np.ones(ks)  # precision, per standardised coefficient
        if prior_sigma is not None:
            j = min(len(prior_sigma), ks)
            prior_mean[:j] = a[:j]
            prior_w[:j] = 1.0 / np.asarray(prior_sigma[:j], dtype=float) ** 2
        n_par = ks + 6 * n_views + kb
        # Step and State.x: (a, per view (log s, rotation vector, t), b), each rotation applied on the left.
        state = State(np.concatenate([a, *([p.log_scale, 0.0, 0.0, 0.0, p.tx, p.ty] for p in poses), np.zeros(kb)]),
                      np.stack([p.rotation for p in poses]))
        # The priors of the standardised shape (centred on the start where it is trusted) and albedo.
        prior = GaussianPrior(np.concatenate([prior_w, np.zeros(6 * n_views), np.ones(kb)]),
                              np.concatenate([prior_mean, np.zeros(6 * n_views + kb)]))
        views = []
        for image, lm in zip(images, landmarks):
            image = np.asarray(image)
            if image.ndim == 2:
                image = np.repeat(image[..., None], 3, axis=2)
            lm = np.asarray(lm, dtype=float)
            use = model.defined_landmarks
            views.append({"image": image, "landmarks": lm, "use": use[np.isfinite(lm[use]).all(axis=1)],
                          "level": None, "visible": None, "pixel_rms": float("nan"),
                          "landmark_weight": 1.0 / (1.0 + (n_views - 1) * correlation)})
        rest = model.instance(np.concatenate([np.zeros(ks), alpha[ks:]]))  # mean plus the kept components
        # Each view's parameters (shape, its pose, albedo) in the joint layout.
        local = [np.concatenate([np.arange(ks), ks + 6 * v + np.arange(6), ks + 6 * n_views + np.arange(kb)])
                 for v in range(n_views)]
        iterations = 0

        def terms(state):
            """Every view's terms at ``state``, summed into the joint layout (None: a view sees too little)."""
            shape = rest + self.basis @ state.x[:ks]
            b = state.x[ks + 6 * n_views :]
            H, g, cost = np.zeros((n_par, n_par)), np.zeros(n_par), 0.0
            for v, view in enumerate(views):
                o = ks + 6 * v
                out = self._view_terms(view, shape, state.x[o], state.rotation[v], state.x[o + 4 : o + 6], b)
                if out is None:
                    return None
                block = np.ix_(local[v], local[v])
                for term in out:
                    h, gv, c = term.normal()
                    H[block] += h
                    g[local[v]] += gv
                    cost += c
            return NormalEquations(H, g, cost)

        def update(state, step):
            x = state.x + step
            rotations = state.rotation.copy()
            for v in range(n_views):
                o = ks + 6 * v + 1
                rotations[v] = rotvec_to_matrix(step[o : o + 3]) @ state.rotation[v]  # left, as RotationBlock
                x[o : o + 3] = 0.0
            return State(x, rotations)

        for factor, n_iter in zip(s.levels, s.iterations):
            for view in views:
                view["level"], view["visible"] = _Level(view["image"], int(factor)), None
            for record in iterate(terms, state, iterations=int(n_iter), prior=prior, damping=1e-3, update=update):
                state = record.state
                iterations += 1
        alpha[:ks] = state.x[:ks] * self.std
        out_poses = [WeakPerspectivePose(float(state.x[ks + 6 * v]), matrix_to_rotvec(state.rotation[v]),
                                         float(state.x[ks + 6 * v + 4]), float(state.x[ks + 6 * v + 5]),
                                         pose.depth_offset) for v, pose in enumerate(poses)]
        info = {"seconds": time.perf_counter() - t0, "iterations": iterations,
                "pixel_rms": float(np.mean([view["pixel_rms"] for view in views])),
                "albedo": state.x[ks + 6 * n_views :].tolist()}
        return alpha, out_poses, info

    def _view_terms(self, view, shape, log_s, rot, t, b):
        """One view's pixels, landmarks and outline terms, their Jacobians in the view's layout
        ``(a (ks), log s, rotation vector, t, b (kb))``; None when too little of the face is visible.

        ``view`` holds the image's current pyramid ``level``, its landmarks and ``use``d rows; its
        ``visible`` vertices are found once per level, and its ``pixel_rms`` is set.
        """
        s, model, ks, kb = self.settings, self.model, self.ks, self.kb
        n_par = ks + 6 + kb
        level, landmarks, use = view["level"], view["landmarks"], view["use"]
        basis_full = self.basis  # (n, 3, ks) mm per standard deviation
        scale = np.exp(log_s)
        if view["visible"] is None:  # once per level: which sampled vertices the camera sees
            cam = shape @ rot.T
            view["visible"] = MeshRenderer(cam, model.triangles).visible(tolerance_mm=1.0)[self.sampled]
        normals = vertex_normals(shape @ rot.T, model.triangles)
        facing = normals[self.sampled, 2] < -0.1
        # Normals of the visible side face the camera (-z).
        vis = np.flatnonzero(view["visible"] & facing)
        if len(vis) < 50:
            return None
        vid = self.sampled[vis]
        x = shape[vid] @ rot.T
        uv = scale * x[:, :2] + t
        samp = _bilinear(level.stack, uv * level.scale)  # (m, 9)
        colour, grad = samp[:, :3], np.stack([samp[:, 3:6], samp[:, 6:9]], axis=2) * level.scale  # per image px
        albedo = self.albedo_mean[vis] + self.albedo_basis[vis] @ b  # (m, 3)
        shading_basis = sh_basis(normals[vid])
        light = _solve_lighting(albedo, shading_basis, colour)  # (9, 3)
        shading = shading_basis @ light  # (m, 3)
        r_pix = colour - albedo * shading  # (m, 3)
        sigma = 1.4826 * np.median(np.abs(r_pix)) + 1e-3
        w_pix = huber_weights(r_pix, s.huber, sigma) * (s.pixel_weight / sigma**2)
        view["pixel_rms"] = float(np.sqrt(np.mean(r_pix**2)))
        # d(projection)/d(params), per vertex (m, 2, ks + 6)
        jg = projection_jacobian(x, scale, rot, basis_full[vid])
        # pixels: r = I(u) - A S, J = -dr: -dI/du du/dgeo for the geometry, S times the basis for b
        j_pix = -np.einsum("mcd,mdp->mcp", grad, jg)  # (m, 3, ks + 6)
        j_alb = self.albedo_basis[vis] * shading[:, :, None]  # (m, 3, kb)
        jp = np.concatenate([j_pix, j_alb], axis=2).reshape(-1, n_par)
        out = [Residuals(r_pix.reshape(-1), jp, w_pix.reshape(-1))]
        # landmarks, the jaw on the current outline
        ids = self.landmark_ids[use].copy()
        outline = outline_vertices(self.candidates, shape, rot)
        for row, i in enumerate(use):
            if int(i) in outline:
                ids[row] = outline[int(i)]
        xl = shape[ids] @ rot.T
        r_lm = (landmarks[use] - (scale * xl[:, :2] + t)).reshape(-1)
        jl = projection_jacobian(xl, scale, rot, basis_full[ids])
        sigma_lm = s.landmark_sigma_mm * scale / np.sqrt(view["landmark_weight"])
        jl = np.concatenate([jl, np.zeros((len(ids), 2, kb))], axis=2).reshape(-1, n_par)
        out.append(NormalEquations(jl.T @ jl / sigma_lm**2, jl.T @ r_lm / sigma_lm**2, r_lm @ r_lm / sigma_lm**2))
        # the outline against the image's edges: its distance to them, whose target is 0
        cids = np.array(sorted(outline.values()), dtype=np.int64)  # none on a model without a jaw
        xc = shape[cids] @ rot.T
        uc = scale * xc[:, :2] + t
        d = _bilinear(level.dist, uc * level.scale)  # level px
        near = d[:, 0] < s.contour_truncate_px
        if near.any():
            jc = projection_jacobian(xc[near], scale, rot, basis_full[cids[near]])
            jc = np.einsum("md,mdp->mp", d[near, 1:] * level.scale, jc)  # level px per param
            jc = np.concatenate([jc, np.zeros((int(near.sum()), kb))], axis=1)
            wc = 1.0 / (s.contour_sigma_px ** 2)
            r_c = -d[near, 0]
            out.append(NormalEquations(wc * jc.T @ jc, wc * jc.T @ r_c, wc * (r_c @ r_c)))
        return out


def _solve_lighting(albedo, shading_basis, colour, ridge=1e-4):
    """Per channel the nine lighting coefficients that best explain ``colour``, ``(9, 3)``."""
    out = np.empty((9, 3))
    for c in range(3):
        m = shading_basis * albedo[:, c : c + 1]
        h = m.T @ m
        h[np.diag_indices(9)] += ridge * len(m)
        out[:, c] = np.linalg.solve(h, m.T @ colour[:, c])
    return out
