"""The 2D landmark detector's run-time side: supervised descent from a face box."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from d3dmm.fit.canonical import box_frame, check_image
from d3dmm.fit.features import Features
from d3dmm.core.landmarks import N_LANDMARKS
from d3dmm.optim import descent


@dataclass(eq=False)
class LandmarkDetector:
    """Supervised descent (Xiong and De la Torre 2013) on HOG at the current landmarks.

    Attributes
    ----------
    indices : (L,) int
        The iBUG landmarks it predicts (0-based).
    mean_shape : (L, 2) float
        Start shape in canonical pixels of the box frame.
    stages : list of LinearRegressor
        Per stage, the map from features to landmark updates ``(2L,)`` (canonical px).
    size, margin : int
        The canonical frame: a ``size`` px square, the box inset by ``margin``.
    features : d3dmm.fit.features.Features
    """

    name = "ours"  # as a landmarker (see d3dmm.fit.landmarker)

    indices: np.ndarray
    mean_shape: np.ndarray
    stages: list = field(default_factory=list)
    size: int = 96
    margin: int = 16
    features: Features = field(default_factory=Features)

    def sample(self, source, shape):
        """(d,) float: the features at the shape's points (canonical px)."""
        return self.features.at(source, shape).reshape(-1)

    def run(self, image, box, stages=None):
        """Canonical landmark estimates after each stage: list of (L, 2), first the start."""
        frame = box_frame(box, self.size, self.margin)
        source = self.features.source(frame.warp(image))
        stages = self.stages[: stages if stages is not None else len(self.stages)]
        _, history = descent.run(stages, lambda shape: self.sample(source, shape), self.mean_shape)
        return frame, [self.mean_shape.copy(), *history]

    def detect(self, image, box):
        """Landmarks ``(68, 2)`` in image pixels (NaN for those it does not predict)."""
        return self.detect_checked(check_image(image), box)

    def detect_checked(self, image, box):
        """:meth:`detect` of an image already through :func:`~d3dmm.fit.canonical.check_image`."""
        frame, history = self.run(image, box)
        out = np.full((N_LANDMARKS, 2), np.nan)
        out[self.indices] = frame.to_image(history[-1])
        return out
