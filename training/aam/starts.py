"""Where an AAM fit starts on an RGB-D sample: the curvature landmarks of its scan (Li, Hahn and
Han 2012's proposal), projected into the image, the mean shape placed onto them by a similarity."""

from __future__ import annotations

import numpy as np


def curvature_start(aam, sample, model):
    """The AAM's start shape (n, 2) px from the scan of ``sample``.

    :func:`d3dmm.registration.curvature.find_landmarks` finds the sellion, nose tip, subnasale
    and inner eye corners (iBUG 27, 30, 33, 39, 42) on the scan; the sample's orthographic camera
    (``pixels_per_mm``: pixel (x, y) sees the camera point (x / ppm, y / ppm)) takes them to the
    image, and the AAM's mean shape is placed onto them (:meth:`d3dmm.aam.model.AAM.start_from_points`).

    Raises
    ------
    d3dmm.registration.curvature.NoFaceError
        When the scan shows no face.
    """
    from d3dmm.registration.curvature import find_landmarks

    found = find_landmarks(sample.points, model)
    indices = sorted(found.points)
    if len(indices) < 3:
        raise ValueError(f"curvature start: {len(indices)} curvature landmarks found, a similarity needs 3")
    pixels = np.array([found.points[i][:2] * float(sample.pixels_per_mm) for i in indices])
    return aam.start_from_points(pixels, indices)
