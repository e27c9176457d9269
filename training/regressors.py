"""Learning a cascade stage's regressor: the learners behind ``[cascade] updater``.

A learner's ``learn(x, y, train, held_out, scale)`` returns the stage's run-time
:class:`d3dmm.fit.regressor.LinearRegressor` and the lambda it chose. ``ridge`` learns an
independent ridge regression per stage (dual or primal, lambda chosen on held-out
identities, per parameter if asked; :func:`d3dmm.training.ridge.fit_stage`). ``fixed`` learns
the first stage's that way and hands back the same regressor at every later stage (the
classic Active Appearance Model update, for comparison). Adding a learner is one class
with ``name``, ``reuses`` and ``learn``, and one entry in ``LEARNERS``.
"""

from __future__ import annotations

import numpy as np

from d3dmm.fit.regressor import LinearRegressor

from .ridge import fit_stage


class RidgeLearner:
    """An independent ridge regression per stage.

    Parameters
    ----------
    lambdas : sequence of float
        Ridge weights tried (chosen on the held-out rows).
    per_parameter : bool
        Choose lambda per output column (see :func:`d3dmm.training.ridge.fit_stage`).
    tolerance : float
        A column takes its own lambda only where it beats the common one by this fraction.
    seed : int
    dtype : numpy dtype
        Of the stored weights (the cascade's are single precision).
    """

    name = "ridge"
    reuses = False  # each stage's regressor is its own

    def __init__(self, lambdas, per_parameter=False, tolerance=0.0, seed=0, dtype=np.float64):
        self.lambdas = list(lambdas)
        self.per_parameter = per_parameter
        self.tolerance = tolerance
        self.seed = seed
        self.dtype = dtype
        self.lambdas_ = []  # what each learn chose

    def learn(self, x, y, train, held_out, scale, previous=()):
        """The next stage's regressor from features ``x`` (n, d) to targets ``y`` (n, m).

        Parameters
        ----------
        x : (n, d) float
        y : (n, m) float
        train, held_out : (n,) bool
        scale : (m,) float
            Target spreads (the held-out error is measured in them).
        previous : list of LinearRegressor
            The stages kept so far (as kept: a cascade may zero some columns).

        Returns
        -------
        regressor : LinearRegressor
        lam : float or (m,) float
            The lambda chosen (per column with ``per_parameter``).
        """
        w, b, lam, _ = fit_stage(x, y, train, held_out, self.lambdas, scale, seed=self.seed,
                                 per_target=self.per_parameter, tolerance=self.tolerance)
        self.lambdas_.append(lam)
        return LinearRegressor(w.astype(self.dtype), b), lam


class FixedLearner(RidgeLearner):
    """The first stage's ridge regressor, applied unchanged at every stage (AAM-style)."""

    name = "fixed"
    reuses = True  # after the first stage, the same regressor again

    def learn(self, x, y, train, held_out, scale, previous=()):
        if previous:
            return previous[0], self.lambdas_[0]
        return super().learn(x, y, train, held_out, scale)


LEARNERS = {cls.name: cls for cls in (RidgeLearner, FixedLearner)}


def check_updater(name):
    """An unknown learner name is a ``ValueError`` naming ``[cascade] updater`` and the known ones."""
    if name not in LEARNERS:
        raise ValueError(f"[cascade] updater: unknown updater {name!r} (known: {', '.join(LEARNERS)})")


def make_learner(name, **params):
    """A learner by name (see :func:`check_updater`)."""
    check_updater(name)
    return LEARNERS[name](**params)
