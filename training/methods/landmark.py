"""``landmark``: the landmark-based linear fit (Aldrian and Smith), the paper's baseline."""

from __future__ import annotations

from d3dmm.fit.landmark_fit import landmark_linear_fit
from .base import RegularisedMethod


class LandmarkMethod(RegularisedMethod):
    """Shape and pose from the 2D landmarks with a Gaussian prior; ``lambda_`` is the landmark
    noise variance (px^2), chosen from ``[evaluation] landmark_lambdas``."""

    name = "landmark"
    label = "landmark-based linear"
    in_figure = True
    split_error = True
    grid = "landmark_lambdas"

    def fit_with(self, landmarks, image_shape, value):
        return landmark_linear_fit(self.model, landmarks, lam=value)
