"""``landmark_contour``: the landmark-based fit with the jaw on the model's own outline.

The jaw points people annotate lie on the face's visible outline, not on fixed vertices;
this fit chooses their vertices again on the current shape's outline at the current pose
at every Gauss-Newton iteration (:mod:`d3dmm.core.contour`), as eos's contour fitting does.
"""

from __future__ import annotations

from d3dmm.core.contour import contour_candidates
from d3dmm.fit.landmark_fit import landmark_linear_fit

from .base import RegularisedMethod


class LandmarkContourMethod(RegularisedMethod):
    """As ``landmark`` (the same lambda grid), with contour-aware jaw correspondences."""

    name = "landmark_contour"
    label = "landmark-based, contour-aware"
    in_figure = False
    split_error = False
    grid = "landmark_lambdas"

    def __init__(self, model, config):
        super().__init__(model, config)
        self.candidates = contour_candidates(model)

    def fit_with(self, landmarks, image_shape, value):
        return landmark_linear_fit(self.model, landmarks, lam=value, contour=self.candidates)
