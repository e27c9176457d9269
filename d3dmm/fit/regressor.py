"""A regressor stage at run time: features to an update, stored as arrays.

The cascade's and the landmark detector's stages are linear maps whatever learned them
(a ridge per stage, or one map repeated as in an Active Appearance Model; the learners
are in ``d3dmm.training.regressors``). A stage is written into a fitter file with
:meth:`LinearRegressor.to_arrays` and read back, checked, with
:func:`regressor_from_arrays`; ``REGRESSORS`` maps the kind stored beside it to its class.
"""

from __future__ import annotations

import numpy as np


class LinearRegressor:
    """``update = x @ w + b``.

    Parameters
    ----------
    w : (d, m) float
        Kept in its dtype: the cascade's in single precision (reading it is most of a
        stage's product, and the updates need no more digits), the detector's in double.
    b : (m,) float
    """

    kind = "linear"

    def __init__(self, w, b):
        w, b = np.asarray(w), np.asarray(b, dtype=float).reshape(-1)
        if w.ndim != 2 or b.shape != (w.shape[1],):
            raise ValueError(f"linear regressor: expected w (d, m) and b (m,), got {w.shape} and {b.shape}")
        self.w, self.b = w, b

    @property
    def n_features(self):
        return self.w.shape[0]

    @property
    def n_outputs(self):
        return self.w.shape[1]

    def predict(self, x):
        """(m,) or (n, m) float: the update for features ``x`` (d,) or (n, d)."""
        return np.asarray(x).astype(self.w.dtype, copy=False) @ self.w + self.b

    def masked(self, keep):
        """The regressor that updates only the outputs ``keep`` (m,) bool: the others' update is 0."""
        return LinearRegressor(np.where(keep, self.w, 0.0).astype(self.w.dtype), np.where(keep, self.b, 0.0))

    def to_arrays(self, prefix):
        """The fields that store this stage, names prefixed."""
        return {prefix + "w": self.w, prefix + "b": self.b}

    @classmethod
    def from_arrays(cls, reader, prefix, n_features=None, n_outputs=None):
        """Read a stage from an open ``NpzReader``, checking its shapes (None: any)."""
        w = reader.get(prefix + "w", kind="f", shape=(n_features, n_outputs), finite=True)
        b = reader.get(prefix + "b", kind="f", shape=(w.shape[1],), finite=True)
        return cls(w, b)


REGRESSORS = {LinearRegressor.kind: LinearRegressor}


def regressor_from_arrays(kind, reader, prefix, n_features=None, n_outputs=None):
    """A stored stage of ``kind``; an unknown kind is a ``ValueError`` naming the file and the known ones."""
    if kind not in REGRESSORS:
        raise ValueError(f"{reader.path}: {prefix}: unknown regressor kind {kind!r} (known: {', '.join(REGRESSORS)})")
    return REGRESSORS[kind].from_arrays(reader, prefix, n_features, n_outputs)
