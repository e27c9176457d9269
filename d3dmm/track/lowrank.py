"""Stages compressed for tracking: a linear stage's weights by their truncated SVD, and a stage
narrowed to the outputs it updates (:class:`OutputSubset`).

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


class OutputSubset:
    """A linear stage computing only some of its outputs (the others' update is 0).

    ``LinearRegressor.masked`` zeroes the other columns but still multiplies by all of them; a
    pose-only stage of the cascade needs 6 of its ``n_shape + 6`` columns, so this one keeps those
    alone: a seventh of the bytes read per frame, the same updates.

    Parameters
    ----------
    stage : LinearRegressor or LowRankRegressor
    keep : (m,) bool
        The outputs computed.
    """

    def __init__(self, stage, keep):
        self.keep = np.asarray(keep, bool)
        self.n_outputs = len(self.keep)
        if hasattr(stage, "u"):  # low rank: only its right factor narrows
            self.u, self.w = stage.u, np.ascontiguousarray(stage.sv[:, self.keep])
        else:
            self.u, self.w = None, np.ascontiguousarray(np.asarray(stage.w)[:, self.keep])
        self.b = np.asarray(stage.b, float)[self.keep]

    def predict(self, x):
        x = np.asarray(x)
        if self.u is not None:
            x = x.astype(np.float32, copy=False) @ self.u
        out = np.zeros(x.shape[:-1] + (self.n_outputs,))
        out[..., self.keep] = x.astype(self.w.dtype, copy=False) @ self.w + self.b
        return out
