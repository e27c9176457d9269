"""The discriminative cascade's run-time side (equation 11: ``P_t = P_(t-1) + R_t F(I, P_(t-1))``).

Parameters ``P`` are the first ``n_shape`` shape coefficients in standard deviations
and the weak-perspective pose vector, expressed in a canonical frame: the image is
resampled once, from the initial pose, so the face has a fixed scale
(``canonical_scale`` px/mm) and sits at the centre of a ``size`` px square. Features
are HOG at the projections of the model's landmarks under the current parameters
(zeroed where the current pose turns a landmark away from the camera), and the
initial landmarks minus the current projections, which carry where the detector
saw the face.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from d3dmm.fit.canonical import Frame
from d3dmm.fit.features import Features
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.mesh import vertex_normals
from d3dmm.core.rotation import rotvec_to_matrix
from d3dmm.optim import descent


def to_canonical_pose(pose, frame):
    """A pose in image pixels as the same pose in the canonical frame."""
    return WeakPerspectivePose(pose.log_scale + np.log(frame.scale), pose.rotvec,
                               frame.scale * pose.tx + frame.offset[0], frame.scale * pose.ty + frame.offset[1],
                               pose.depth_offset)


@dataclass(eq=False)
class Cascade:
    """A trained cascade of linear regressors.

    Attributes
    ----------
    n_shape : int
        Shape coefficients regressed (standard deviations).
    landmarks : (L,) int
        iBUG indices of the model landmarks sampled.
    stages : list of LinearRegressor
        Per stage, features ``(d,)`` to the parameter update ``(n_shape + 6,)``.
    size : int
        The canonical image's side, px.
    canonical_scale : float, px/mm
    features : d3dmm.fit.features.Features
        What is sampled at the projected landmarks (HOG by default), with its own parameters.
    """

    n_shape: int
    landmarks: np.ndarray
    stages: list = field(default_factory=list)
    size: int = 128
    canonical_scale: float = 0.6
    features: Features = field(default_factory=Features)

    def feature_image(self, canonical, compact=False):
        """The per-image feature source of a canonical image."""
        return self.features.source(canonical, compact)

    def frame(self, pose):
        """The canonical frame set by an (initial) pose."""
        a = self.canonical_scale / pose.scale
        return Frame(a, (self.size / 2 - a * pose.tx, self.size / 2 - a * pose.ty), self.size)

    def prepare(self, model):
        """Per-model constants: the landmarks' mean, standardised basis rows and normals on the mean."""
        if np.any(model.landmark_ids[self.landmarks] < 0):
            raise ValueError("cascade: the model does not define every landmark the cascade samples")
        sub = model.landmark_submodel(self.landmarks, self.n_shape)
        normals = vertex_normals(model.mean, model.triangles)[sub.vertex_ids]
        return sub.mean, sub.standardised_basis(), normals

    def project(self, constants, params):
        """Projected landmarks (L, 2) and visibility (L,) for canonical parameters ``params``."""
        mean, basis, normals = constants
        shape = mean + (basis @ params[: self.n_shape]).reshape(-1, 3)
        p = params[self.n_shape :]
        rotation = rotvec_to_matrix(p[1:4])  # once for both uses (as WeakPerspectivePose.project)
        visible = normals @ rotation[2] < 0
        return np.exp(p[0]) * (shape @ rotation[:2].T) + p[4:6], visible

    def sample(self, hog, constants, params, initial_landmarks):
        """(d,) float: masked features at the projected landmarks, then the initial-landmark residuals
        (0 where an initial landmark is unknown)."""
        points, visible = self.project(constants, params)
        d = self.features.at(hog, points)
        if not visible.all():
            d[~visible] = 0.0
        residual = (initial_landmarks - points) / self.size
        residual[np.isnan(residual)] = 0.0  # nan_to_num's own checks cost as much as the rest here
        return np.concatenate([d.reshape(-1), residual.reshape(-1)])

    def run_params(self, model, image, alpha_std, pose, initial_landmarks, constants=None, source=None):
        """Apply the stages; the canonical parameters after each, and the frame.

        Parameters
        ----------
        model : MorphableModel
        image : (H, W) or (H, W, 3), uint8 or float in [0, 1]
        alpha_std : (n_shape,) float
        pose : WeakPerspectivePose, image pixels
        initial_landmarks : (L, 2) float, image pixels (NaN allowed)
        constants : tuple, optional
            :meth:`prepare`'s, when kept.
        source : optional
            The feature source of ``image`` in the frame of ``pose`` (:meth:`frame`,
            :meth:`feature_image`), when the caller made it already; else it is made here.

        Returns
        -------
        params : (stages + 1, n_shape + 6) float
            The start, then the estimate after each stage, in the canonical frame.
        frame : Frame
        """
        initial_landmarks = np.asarray(initial_landmarks, dtype=float)
        if initial_landmarks.shape != (len(self.landmarks), 2):
            raise ValueError(f"initial_landmarks: expected the cascade's {len(self.landmarks)} landmarks, shape "
                             f"({len(self.landmarks)}, 2), got {initial_landmarks.shape}")
        constants = constants or self.prepare(model)
        frame = self.frame(pose)
        hog = self.feature_image(frame.warp(image)) if source is None else source
        lm_c = frame.to_canonical(initial_landmarks)
        params = np.empty((len(self.stages) + 1, self.n_shape + 6))
        params[0] = np.concatenate([alpha_std, to_canonical_pose(pose, frame).vector])
        _, history = descent.run(self.stages, lambda p: self.sample(hog, constants, p, lm_c), params[0])
        params[1:] = np.reshape(history, (len(history), params.shape[1]))
        return params, frame

    def to_image(self, params, frame):
        """Canonical parameters ``(T, n_shape + 6)`` in image pixels (the inverse of :func:`to_canonical_pose`).

        Returns
        -------
        alpha_std : (T, n_shape) float
        poses : (T, 7) float
            ``WeakPerspectivePose.full_vector`` per row (depth offset 0: weak perspective has none).
        """
        params = np.atleast_2d(params)
        p = params[:, self.n_shape :]
        poses = np.zeros((len(params), 7))
        poses[:, 0] = p[:, 0] - np.log(frame.scale)
        poses[:, 1:4] = p[:, 1:4]
        poses[:, 4:6] = (p[:, 4:6] - np.asarray(frame.offset)) / frame.scale
        return params[:, : self.n_shape].copy(), poses
