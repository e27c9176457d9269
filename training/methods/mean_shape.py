"""``mean_shape``: the mean shape posed by the landmarks (what any shape fit must beat)."""

from __future__ import annotations

from d3dmm.fit.landmark_fit import mean_shape_fit
from .base import FittingMethod


class MeanShapeMethod(FittingMethod):
    """``alpha = 0`` with the pose fitted to the start's landmarks; learns nothing."""

    name = "mean_shape"
    label = "mean shape"

    def fit_image(self, image, start):
        return self.result(*mean_shape_fit(self.model, start.landmarks), start)
