"""Stages compressed for tracking: a linear stage's weights by their truncated SVD.

A landmark-detector stage maps ~10^4 HOG features to 136 updates through a dense matrix of
10 MB (double); read from memory four times a frame it is most of a tracked frame's time. Its
singular values fall fast, so ``w ~ U_r (S_r V_r^T)`` of rank ``r`` in single precision (a tenth
of the bytes at ``r = 48``) gives nearly the same updates.
"""

from __future__ import annotations

import numpy as np


class LowRankRegressor:
    """``update = (x @ u) @ sv + b``: a stage of rank ``r``.

    Parameters
    ----------
    u : (d, r) float32
    sv : (r, m) float
    b : (m,) float
    """

    kind = "low_rank"

    def __init__(self, u, sv, b):
        self.u, self.sv, self.b = np.asarray(u, np.float32), np.asarray(sv, np.float32), np.asarray(b, float)

    @classmethod
    def of(cls, stage, rank):
        """The rank-``rank`` truncation of a ``LinearRegressor`` (its own when ``rank`` is not smaller)."""
        w = np.asarray(stage.w, dtype=np.float64)
        if rank >= min(w.shape):
            return stage
        u, s, vt = np.linalg.svd(w, full_matrices=False)
        return cls(u[:, :rank], s[:rank, None] * vt[:rank], stage.b)

    def predict(self, x):
        return (np.asarray(x, dtype=np.float32) @ self.u) @ self.sv + self.b

    def masked(self, keep):
        return LowRankRegressor(self.u, np.where(keep, self.sv, 0.0), np.where(keep, self.b, 0.0))
