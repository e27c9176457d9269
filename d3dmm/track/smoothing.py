"""Temporal smoothing of the tracked pose: an alpha-beta (constant-velocity) filter."""

from __future__ import annotations

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose


class PoseFilter:
    """Alpha-beta filter on the pose vector ``(log s, rotvec, tx, ty)``.

    With a constant-velocity model a steady head turn is followed without lag; the per-frame fit's
    noise is shrunk by the gain ``alpha`` (position) and ``beta`` (velocity). ``reset`` after a
    re-detection (the motion since is unknown).

    Parameters
    ----------
    alpha, beta : float in (0, 1]
    """

    def __init__(self, alpha=0.25, beta=0.05):
        if not (0 < alpha <= 1 and 0 <= beta <= 1):
            raise ValueError(f"pose filter: expected 0 < alpha <= 1 and 0 <= beta <= 1, got {alpha}, {beta}")
        self.alpha, self.beta = float(alpha), float(beta)
        self.reset()

    def reset(self):
        self._x = None
        self._v = None

    def extrapolate(self, pose):
        """``pose`` moved by the filter's current velocity (one frame ahead); ``pose`` itself before any motion is known."""
        if self._v is None:
            return pose
        return WeakPerspectivePose.from_vector(pose.vector + self._v, pose.depth_offset)

    def update(self, pose):
        """The filtered pose after observing ``pose`` (a WeakPerspectivePose)."""
        z = pose.vector
        if self._x is None:
            self._x, self._v = z.copy(), np.zeros_like(z)
        else:
            predicted = self._x + self._v
            r = z - predicted
            self._x = predicted + self.alpha * r
            self._v = self._v + self.beta * r
        return WeakPerspectivePose.from_vector(self._x, pose.depth_offset)
