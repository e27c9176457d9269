"""Face detectors: where in a photo the fitter looks. A swappable part of a :class:`~d3dmm.fitter.Fitter`.

A face detector has ``detect(image)``: the face boxes ``(x0, y0, x1, y1)`` px found,
best first, each with its score.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .canonical import to_gray


@dataclass(frozen=True)
class Face:
    """A detected face: ``box`` (x0, y0, x1, y1) px and its ``score`` (higher is better)."""

    box: tuple
    score: float


class HaarFaceDetector:
    """OpenCV's bundled frontal-face Haar cascade; the largest box is taken as the best.

    Parameters
    ----------
    scale_factor : float
    min_neighbors : int
    """

    name = "haar"

    def __init__(self, scale_factor=1.1, min_neighbors=4):
        self.scale_factor = scale_factor
        self.min_neighbors = min_neighbors
        self._cascade = None

    def detect(self, image):
        """The faces in ``image`` (grey or RGB), largest first; the score is the box area in px^2.

        Returns
        -------
        list of Face
        """
        import cv2

        if self._cascade is None:
            self._cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
        gray = (to_gray(image) * 255).astype(np.uint8)
        found = self._cascade.detectMultiScale(gray, scaleFactor=self.scale_factor, minNeighbors=self.min_neighbors)
        faces = [Face((float(x), float(y), float(x + w), float(y + h)), float(w * h)) for x, y, w, h in found]
        return sorted(faces, key=lambda f: -f.score)
