"""Lifting 2D landmarks to 3D through a depth image."""

from __future__ import annotations

import numpy as np

from d3dmm.landmarks import N_LANDMARKS


def lift_landmarks(points, landmarks, window=1, min_valid=5):
    """3D scan points under 2D landmarks.

    A landmark takes the median of the valid points in the ``(2 window + 1)^2``
    pixels round it (robust to a spike); one that falls in a hole (fewer than
    ``min_valid`` valid pixels there) or outside the image is dropped, not invented.

    Parameters
    ----------
    points : (H, W, 3) float, millimetres, camera frame; NaN where invalid
    landmarks : (68, 2) float, pixels; NaN where undefined

    Returns
    -------
    (68, 3) float, millimetres; NaN for dropped landmarks
    """
    landmarks = np.asarray(landmarks, dtype=float)
    if landmarks.shape != (N_LANDMARKS, 2):
        raise ValueError(f"landmarks: expected shape (68, 2), got {landmarks.shape}")
    h, w = points.shape[:2]
    out = np.full((N_LANDMARKS, 3), np.nan)
    for k, (x, y) in enumerate(landmarks):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        c, r = int(round(x)), int(round(y))
        if not (0 <= r < h and 0 <= c < w):
            continue
        patch = points[max(r - window, 0) : r + window + 1, max(c - window, 0) : c + window + 1].reshape(-1, 3)
        patch = patch[np.isfinite(patch[:, 2])]
        if len(patch) >= min_valid:
            out[k] = np.median(patch, axis=0)
    return out
