"""``mff`` and ``ours+mff``: analysis-by-synthesis refinement (:mod:`d3dmm.training.mff`).

``mff`` starts from the contour-aware landmark fit, as the Multi-Features Framework starts
from landmarks; ``ours+mff`` starts from the cascade's result, the classic use of a
discriminative initialiser; ``mff_joint`` refines K views of one face together, one shape and
one albedo for all (the appearance identified from the views), from the joint landmark fit. Both are slow per fit, so the evaluation scores them on a fixed
subset of the test samples (``[evaluation] slow_subset``).
"""

from __future__ import annotations

import numpy as np

from d3dmm.core.contour import contour_candidates
from d3dmm.fit.joint import VIEW_ERROR_CORRELATION, landmark_joint_fit
from d3dmm.fit.landmark_fit import landmark_linear_fit, mean_shape_fit

from .base import FittingMethod
from .joint import JointMethod
from .ours import FoldCascade


class MffMethod(FittingMethod):
    """Analysis-by-synthesis from the landmark fit (jaw on the outline, a 2 mm landmark noise)."""

    name = "mff"
    label = "MFF (analysis-by-synthesis)"
    slow = True

    def __init__(self, model, config):
        super().__init__(model, config)
        from ..mff import MultiFeatureFitter

        self.fitter = MultiFeatureFitter(model, config.mff)
        self.candidates = contour_candidates(model)

    def start(self, image, start):
        """The refinement's start: ``(alpha mm, pose)``."""
        _, pose = mean_shape_fit(self.model, start.landmarks)
        return landmark_linear_fit(self.model, start.landmarks, lam=(2.0 * pose.scale) ** 2, pose=pose,
                                   contour=self.candidates)

    def fit_image(self, image, start):
        alpha, pose = self.start(image, start)
        alpha, pose, info = self.fitter.fit(image, alpha, pose, start.landmarks, prior_sigma=self.prior_sigma())
        return self.result(alpha, pose, start)

    def prior_sigma(self):
        """The start's shape error in standard deviations, where known (None: the model's prior)."""
        return None


class CascadeMffMethod(FoldCascade, MffMethod):
    """The same refinement from our cascade's fit (the fold's cascade, shared with ``ours``)."""

    name = "ours+mff"
    label = "ours + MFF refinement"

    def start(self, image, start):
        fit = self.cascade_.fit_image(image, start)
        return np.asarray(fit.alpha, dtype=float), fit.pose

    def prior_sigma(self):
        """The cascade's held-out error per shape coefficient, in standard deviations, at most 1.

        From its training report (the last stage's ``held_out_rms``,
        :meth:`d3dmm.fit.fitter_meta.FitterMeta.held_out_rms`); None with ``[mff]
        cascade_prior`` off, or for a fitter whose report does not hold it.
        """
        if not self.config.mff.cascade_prior:
            return None
        fitter = self.cascade_.fitter_
        rms = fitter.meta.held_out_rms()
        if rms is None:
            return None
        # At most the model's own spread; at least 1e-3, so the precision stays finite.
        return np.clip(np.asarray(rms[: fitter.cascade.n_shape], dtype=float), 1e-3, 1.0)


class MffJointMethod(JointMethod):
    """The refinement of K views of one face together: one shape and one albedo, a pose and a
    lighting per view (:meth:`d3dmm.training.mff.MultiFeatureFitter.fit_joint`), from the joint
    contour-aware landmark fit with ``mff``'s 2 mm landmark noise (``mff`` itself for K = 1); the
    views' landmarks weigh as one view's (:data:`d3dmm.fit.joint.VIEW_ERROR_CORRELATION`), their
    pixels each as their own."""

    name = "mff_joint"
    label = "MFF, joint (shared shape and albedo)"
    slow = True
    split_error = True

    def __init__(self, model, config):
        super().__init__(model, config)
        from ..mff import MultiFeatureFitter

        self.fitter = MultiFeatureFitter(model, config.mff)
        self.candidates = contour_candidates(model)

    def fit_images(self, images, starts):
        landmarks = [s.landmarks for s in starts]
        alpha, poses = landmark_joint_fit(self.model, landmarks, sigma_mm=2.0, contour=self.candidates,
                                          correlation=VIEW_ERROR_CORRELATION)
        alpha, poses, _ = self.fitter.fit_joint(images, alpha, poses, landmarks, correlation=VIEW_ERROR_CORRELATION)
        return [self.result(alpha, pose, start) for pose, start in zip(poses, starts)]
