"""``landmark``: the landmark-based linear fit (Aldrian and Smith), the paper's baseline."""

from __future__ import annotations

from ..baselines import landmark_linear_fit
from .base import FittingMethod, choose_by_face_rmse


class LandmarkMethod(FittingMethod):
    """Shape and pose from the 2D landmarks with a Gaussian prior.

    ``fit`` chooses the landmark noise variance ``lambda_`` (px^2) from
    ``[evaluation] landmark_lambdas`` by the face RMSE on the training set's selection
    samples (``lambda_scores_``).
    """

    name = "landmark"
    label = "landmark-based linear"
    in_figure = True
    split_error = True

    def fit(self, samples):
        self.lambda_, self.lambda_scores_ = choose_by_face_rmse(
            self.config.evaluation.landmark_lambdas,
            lambda lm, size, lam: landmark_linear_fit(self.model, lm, lam=lam), samples.selection, self.model)
        return self

    def from_fitter(self, fitter):
        grid = self.config.evaluation.landmark_lambdas
        self.lambda_ = float(fitter.meta.get("landmark_lambda", grid[len(grid) // 2]))
        self.lambda_scores_ = None
        return self

    def fit_image(self, image, start):
        return self.result(*landmark_linear_fit(self.model, start.landmarks, lam=self.lambda_), start)
