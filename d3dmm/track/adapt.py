"""Online adaptation of the cascade's last stage: ridge by rank-one (Sherman-Morrison) updates.

The last stage's update ``x @ W + b`` gets a correction ``z(x) @ D`` on a small feature space
``z``: per landmark its HOG descriptor's cells summed (the orientation histogram of the whole
patch, ``channels`` values: 9 x 68 = 612 for HOG) and the landmark residuals (2 x 68 = 136),
748 features in all for the default fitter, so the inverse ``(Z^T Z + lam I)^-1`` (748 x 748,
4.5 MB) stays in memory. ``D`` is the ridge solution ``(Z^T Z + lam I)^-1 Z^T T`` of the targets
``T`` (what the stage should have moved minus what it moved) over the frames' own confident fits,
each sample one rank-one update of the inverse (:class:`OnlineRidge`); the zero prior leaves the
stage as it was trained until frames teach it otherwise. Only the pose outputs adapt (the shape
settles over the frames, :mod:`d3dmm.track.identity`).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dger

from d3dmm.track.lowrank import OutputSubset


class OnlineRidge:
    """Ridge regression without bias, ``y ~ z @ coef``, updated one sample at a time.

    Keeps ``A^-1 = (Z^T Z + lam I)^-1`` and ``B = Z^T Y``; :meth:`partial_fit` applies the
    Sherman-Morrison formula per row, ``A^-1 <- A^-1 - u u^T / (1 + z^T u)`` with ``u = A^-1 z``,
    and moves the coefficients ``A^-1 B`` with it, ``coef <- coef + u (y - z^T coef) / (1 + z^T u)``
    (recursive least squares: the same algebra, without multiplying by the whole inverse), which
    equals the batch solution :func:`d3dmm.optim.ridge.solve` ``(Z^T Z, Z^T Y, lam)``.

    Parameters
    ----------
    n_features, n_outputs : int
    lam : float
        The penalty (> 0).
    """

    def __init__(self, n_features, n_outputs, lam=1.0):
        if not lam > 0:
            raise ValueError(f"online ridge lam: expected a positive penalty, got {lam}")
        self.lam = float(lam)
        self.inverse_ = np.eye(int(n_features)) / self.lam
        self.rhs_ = np.zeros((int(n_features), int(n_outputs)))
        self.coef_ = np.zeros((int(n_features), int(n_outputs)))
        self.n_samples_ = 0

    def partial_fit(self, z, y):
        """Add samples ``z (n, d)`` with targets ``y (n, m)``; returns self."""
        z = np.atleast_2d(np.asarray(z, dtype=float))
        y = np.atleast_2d(np.asarray(y, dtype=float))
        if z.shape[1] != self.inverse_.shape[0] or y.shape != (len(z), self.rhs_.shape[1]):
            raise ValueError(f"online ridge: expected z (n, {self.inverse_.shape[0]}) and y (n, {self.rhs_.shape[1]}), "
                             f"got {z.shape} and {y.shape}")
        inv, coef = self.inverse_, self.coef_
        for row, target in zip(z, y):
            u = inv @ row
            gain = 1.0 / (1.0 + row @ u)
            coef += np.outer(gain * u, target - row @ coef)
            # In place by BLAS's rank-one update: the inverse is 748 x 748 for the default fitter, and
            # numpy's outer product, division and subtraction passed over it several times (7x the
            # time). Its transpose is the Fortran-ordered view of the same memory; u u^T is symmetric.
            inv = dger(-gain, u, u, a=inv.T, overwrite_a=True).T
        self.inverse_ = inv
        self.rhs_ += z.T @ y
        self.n_samples_ += len(z)
        return self

    def predict(self, z):
        return np.asarray(z, dtype=float) @ self.coef_


def pooled(features, n_landmarks, channels):
    """The adaptation's feature space of cascade features ``(..., L * (dim + 2))``: per landmark the
    descriptor's cells summed (``channels`` values), then the ``2 L`` landmark residuals.

    Returns
    -------
    (..., L * (channels + 2)) float
    """
    x = np.asarray(features, dtype=float)
    hog = x[..., : x.shape[-1] - 2 * n_landmarks]
    lead = hog.shape[:-1]
    cells = hog.reshape(*lead, n_landmarks, -1, channels).sum(axis=-2).reshape(*lead, -1)
    return np.concatenate([cells, x[..., hog.shape[-1]:]], axis=-1)


class AdaptiveStage:
    """A cascade stage plus the online correction of its pose outputs: ``x @ W + b + [0, z(x) @ D]``.

    Parameters
    ----------
    base : LinearRegressor
        The trained stage (``n_shape + 6`` outputs).
    n_shape : int
    n_landmarks, channels : int
        The cascade's sampled landmarks and its feature kind's channels per cell.
    lam : float
        The online ridge's penalty.
    keep : (n_shape + 6,) bool, optional
        Outputs kept (the others' update is 0), as ``LinearRegressor.masked``.
    """

    def __init__(self, base, n_shape, n_landmarks, channels, lam=1.0, keep=None, ridge=None):
        self.base, self.n_shape, self.n_landmarks, self.channels = base, int(n_shape), int(n_landmarks), int(channels)
        self.keep = keep
        self.ridge = ridge or OnlineRidge(self.n_landmarks * (self.channels + 2), 6, lam)
        self._pose_base = None  # the trained stage's pose outputs alone, for learn (made on first use)

    def correction(self, x):
        """(..., 6): the learned pose correction at features ``x``."""
        return self.ridge.predict(pooled(x, self.n_landmarks, self.channels))

    def predict(self, x):
        out = np.array(self.base.predict(x), dtype=float)
        if self.ridge.n_samples_:
            out[..., self.n_shape:] += self.correction(x)
        if self.keep is not None:
            out = np.where(self.keep, out, 0.0)
        return out

    def masked(self, keep):
        """The same stage (sharing its ridge) updating only the outputs ``keep``."""
        return AdaptiveStage(OutputSubset(self.base, keep), self.n_shape, self.n_landmarks, self.channels, keep=keep,
                             ridge=self.ridge)

    def summary(self):
        """What ``track.json`` says of the adaptation: its samples and feature count."""
        return {"samples": self.ridge.n_samples_, "features": self.ridge.inverse_.shape[0]}

    def learn(self, x, target):
        """One frame's samples: features ``x (n, d)`` at starts near a confident fit and ``target (n, 6)``,
        the pose update that reaches it; the ridge learns what the trained stage misses."""
        if self._pose_base is None:
            # Its 6 pose columns alone (OutputSubset), unless the base already is a narrowed copy.
            pose = np.arange(len(self.base.b)) >= self.n_shape
            self._pose_base = self.base if isinstance(self.base, OutputSubset) else OutputSubset(self.base, pose)
        miss = np.atleast_2d(target) - np.atleast_2d(self._pose_base.predict(x))[:, self.n_shape:]
        self.ridge.partial_fit(pooled(x, self.n_landmarks, self.channels), miss)
