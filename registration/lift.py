"""Lifting 2D landmarks to 3D through a depth image."""

from __future__ import annotations

import numpy as np

from d3dmm.core.landmarks import N_LANDMARKS, check_landmarks


def lift_landmarks(points, landmarks, window=1, min_valid=5, spike_mm=5.0):
    """3D scan points under 2D landmarks.

    A landmark whose four surrounding pixels are valid and agree within ``spike_mm``
    takes their bilinear interpolation at its sub-pixel position; otherwise the median
    of the valid points in the ``(2 window + 1)^2`` pixels round it (robust to a
    spike). One that falls in a hole (fewer than ``min_valid`` valid pixels there) or
    outside the image is dropped, not invented.

    Parameters
    ----------
    points : (H, W, 3) float, millimetres, camera frame; NaN where invalid
    landmarks : (68, 2) float, pixels; NaN where undefined

    Returns
    -------
    (68, 3) float, millimetres; NaN for dropped landmarks
    """
    landmarks = check_landmarks(landmarks)
    h, w = points.shape[:2]
    out = np.full((N_LANDMARKS, 3), np.nan)
    for k, (x, y) in enumerate(landmarks):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        c, r = int(round(x)), int(round(y))
        if not (0 <= r < h and 0 <= c < w):
            continue
        c0, r0 = int(np.floor(x)), int(np.floor(y))
        if 0 <= r0 < h - 1 and 0 <= c0 < w - 1:
            quad = points[r0 : r0 + 2, c0 : c0 + 2]
            if np.isfinite(quad).all() and np.ptp(quad[..., 2]) < spike_mm:
                fx, fy = x - c0, y - r0
                top = quad[0, 0] * (1 - fx) + quad[0, 1] * fx
                bottom = quad[1, 0] * (1 - fx) + quad[1, 1] * fx
                out[k] = top * (1 - fy) + bottom * fy
                continue
        patch = points[max(r - window, 0) : r + window + 1, max(c - window, 0) : c + window + 1].reshape(-1, 3)
        patch = patch[np.isfinite(patch[:, 2])]
        if len(patch) >= min_valid:
            out[k] = np.median(patch, axis=0)
    return out
