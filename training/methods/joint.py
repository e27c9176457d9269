"""The joint methods: K images of one face fitted together, one shape for all, a pose per image.

``ours_joint`` runs the fold's cascade on the K views with the shape update pooled over them
(:meth:`d3dmm.fit.fitter.Fitter.fit_joint`); ``landmark_joint`` is the contour-aware landmark
fit with the shape shared by the views (:func:`d3dmm.fit.joint.landmark_joint_fit`). The
evaluation scores them only with ``[evaluation] joint_views`` K >= 2, on sets of K test samples
of one identity (:func:`d3dmm.training.crossval.joint_sets`); each view of a set is then scored
like any single-image fit, with the set's shared shape under the view's own pose.
"""

from __future__ import annotations

from d3dmm.core.contour import contour_candidates
from d3dmm.fit.joint import VIEW_ERROR_CORRELATION, landmark_joint_fit

from .base import FittingMethod, choose_by_face_rmse
from .ours import FoldCascade


class JointMethod(FittingMethod):
    """Base class: ``fit_images(images, starts)`` fits K views together; ``fit_image`` is K = 1."""

    joint = True

    def fit_images(self, images, starts):
        """Fit K images of one face.

        Parameters
        ----------
        images : list of (H, W) or (H, W, 3) arrays
        starts : list of Start
            One per image (their landmarks).

        Returns
        -------
        list of FitResult
            One per image, all with the same ``alpha``.
        """
        raise NotImplementedError(f"method {self.name!r}: fit_images is not implemented")

    def fit_image(self, image, start):
        return self.fit_images([image], [start])[0]


class CascadeJointMethod(FoldCascade, JointMethod):
    """The fold's cascade (shared with ``ours``), its shape update pooled over the views."""

    name = "ours_joint"
    label = "ours, joint (shared shape)"
    split_error = True

    def fit_images(self, images, starts):
        return self.cascade_.fitter_.fit_joint(images, landmarks=[s.landmarks for s in starts])


class LandmarkJointMethod(JointMethod):
    """The contour-aware landmark fit, one shape for every view: each view's landmark residuals
    weigh ``1 / lambda_`` (px^2, the per-view landmark noise variance) over ``1 + (K - 1) rho``, the
    errors' correlation across views ``rho`` being :data:`d3dmm.fit.joint.VIEW_ERROR_CORRELATION`
    (on synthetic 5-view sets of data seed 11, with rho 0 K = 3 and 5 views were worse than one:
    3.40 and 3.39 mm against 3.37; with rho 1 3.36 and 3.35), the shape's prior is the
    model's once. ``lambda_`` is chosen from ``[evaluation] landmark_lambdas`` as
    ``landmark_contour``'s is (single views of the selection samples: a view's noise does not
    depend on how many views there are), and read from the fitter as ``landmark_contour``'s."""

    name = "landmark_joint"
    label = "landmark-based, joint (shared shape)"
    split_error = True
    grid = "landmark_lambdas"
    single = "landmark_contour"  # the single-image method whose lambda this one shares

    def __init__(self, model, config):
        super().__init__(model, config)
        self.candidates = contour_candidates(model)

    def fit_views(self, landmarks, value):
        """``(alpha mm, [pose per view])`` from the views' landmarks with noise variance ``value`` px^2."""
        return landmark_joint_fit(self.model, landmarks, lam=value, contour=self.candidates,
                                  correlation=VIEW_ERROR_CORRELATION)

    def fit(self, samples):
        def single(landmarks, image_shape, value):
            alpha, poses = self.fit_views([landmarks], value)
            return alpha, poses[0]

        self.lambda_, self.lambda_scores_ = choose_by_face_rmse(getattr(self.config.evaluation, self.grid), single,
                                                                samples.selection, self.model)
        return self

    def from_fitter(self, fitter):
        grid = getattr(self.config.evaluation, self.grid)
        self.lambda_ = float(fitter.meta.lambdas.get(self.single, grid[len(grid) // 2]))
        self.lambda_scores_ = None
        return self

    def fit_images(self, images, starts):
        alpha, poses = self.fit_views([s.landmarks for s in starts], self.lambda_)
        return [self.result(alpha, pose, start) for pose, start in zip(poses, starts)]
