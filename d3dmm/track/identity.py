"""The identity accumulated over a video's frames: a running estimate of the shape with its uncertainty."""

from __future__ import annotations

import numpy as np


class RunningIdentity:
    """The posterior of the shape coefficients (standard deviations) from per-frame fits.

    Each confident frame's fitted coefficients are taken as a noisy observation of the one
    identity: with the model's prior N(0, 1) per coefficient and the frames' spread (Welford's
    running variance, floored at ``min_frame_std``) as their noise, after ``n`` frames the
    posterior precision is ``1 + n / var`` and its mean ``(n / var) mean / (1 + n / var)``.

    Parameters
    ----------
    n_shape : int
    settle_std : float
        Settled when every coefficient's posterior standard deviation is at most this (std units).
    min_frames : int
        And at least this many frames were seen.
    min_frame_std : float
        Floor of the per-frame noise (std units): a few frames that agree by chance do not settle it.
    """

    def __init__(self, n_shape, settle_std=0.12, min_frames=12, min_frame_std=0.3):
        self.n_shape = int(n_shape)
        self.settle_std = float(settle_std)
        self.min_frames = int(min_frames)
        self.min_frame_std = float(min_frame_std)
        self.n = 0
        self._mean = np.zeros(self.n_shape)
        self._m2 = np.zeros(self.n_shape)
        self._posterior = None  # (key, mean, std): the tracker reads them several times a frame

    def add(self, alpha_std):
        """Take one frame's fitted coefficients ``(n_shape,)`` (std units)."""
        x = np.asarray(alpha_std, dtype=float)[: self.n_shape]
        self.n += 1
        delta = x - self._mean
        self._mean += delta / self.n
        self._m2 += delta * (x - self._mean)
        self._posterior = None

    @property
    def frame_var(self):
        """(n_shape,) float: the frames' variance (floored)."""
        var = self._m2 / max(self.n - 1, 1)
        return np.maximum(var, self.min_frame_std**2)

    def _mean_std(self):
        """The posterior's ``(mean, std, max std)``, made once per state (reset by :meth:`add`)."""
        key = (self.n, self.min_frame_std)
        if self._posterior is None or self._posterior[0] != key:
            w = self.n / self.frame_var
            std = 1.0 / np.sqrt(1.0 + w)
            self._posterior = (key, w * self._mean / (1.0 + w), std, float(std.max()))
        return self._posterior[1:]

    @property
    def mean(self):
        """(n_shape,) float, std units: the posterior mean."""
        return self._mean_std()[0].copy()

    @property
    def std(self):
        """(n_shape,) float, std units: the posterior standard deviation."""
        return self._mean_std()[1].copy()

    @property
    def settled(self):
        return self.n >= self.min_frames and self._mean_std()[2] <= self.settle_std

    def state(self):
        """A JSON-serialisable record (frames, mean, std, settled)."""
        return {"frames": self.n, "settled": self.settled, "alpha_std": self.mean.tolist(),
                "alpha_std_uncertainty": self.std.tolist()}
