"""Supervised descent: a sequence of learned regressors, each moving the estimate.

Stage ``t`` maps the features at the current parameters to an update,
``x_t = x_(t-1) + R_t F(x_(t-1))`` (Xiong and De la Torre 2013; equation 11 of the cascade).
:func:`run` applies trained stages at run time; :func:`learn` learns them, each stage
regressing the remaining error from the features at the estimates the earlier stages left.
The landmark detector and the cascade both run and learn through these two loops.

A stage is anything with ``predict(features) -> update`` (for :func:`learn`'s per-parameter
updates also ``masked(keep)``), as :class:`d3dmm.fit.regressor.LinearRegressor`.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm


def step(x, stage, features):
    """The parameters after one stage.

    Parameters
    ----------
    x : (p,) or (n, p) float, or any shape holding p values per sample
        The current parameters, of one sample or a batch.
    stage : regressor
        ``predict(features)`` gives the update, flat per sample.
    features : (d,) or (n, d) float
        The features at ``x``.

    Returns
    -------
    Like ``x``: ``x`` plus the update.
    """
    return x + stage.predict(features).reshape(np.shape(x))


def run(stages, features, x0):
    """Apply trained stages from a start.

    Parameters
    ----------
    stages : sequence of regressor
    features : callable
        ``features(x) -> (d,)`` (or ``(n, d)`` for a batch): the features at parameters ``x``.
    x0 : array
        The start, in the shape ``features`` takes (e.g. ``(p,)``, ``(L, 2)`` or ``(n, p)``).

    Returns
    -------
    x : array like ``x0``
        The parameters after the last stage (a copy of ``x0`` with no stages).
    history : list of array like ``x0``
        The parameters after each stage: one entry per stage, the start not included.
    """
    x = np.array(x0)  # a copy: the caller's start stays as it was
    history = []
    for stage in stages:
        x = step(x, stage, features(x))
        history.append(x)  # each step makes a new array: nothing to copy
    return x, history


def learn(features, current, goal, train, held, learner, n_stages, min_improvement=0.01, per_parameter=True,
          scale=None, progress=False, desc="stages"):
    """Learn stages: each regresses the remaining error from the features at the current
    estimates, which it then moves.

    Stages learn from the ``train`` rows; the ``held`` rows (other identities) choose each
    stage's lambda (inside the learner) and stop the descent when a stage stops helping them.

    Parameters
    ----------
    features : callable
        ``features(current (n, p)) -> (n, d)``: the features at the current estimates; or,
        for rows too many to hold, a :class:`Streamed` (their moments, and a pass that
        predicts), which the learner must take (``d3dmm.training.regressors`` do).
    current, goal : (n, p) float
        Start and target parameters per sample.
    train, held : (n,) bool
        Rows that learn, and held-out rows that choose lambda and stop.
    learner : learner
        ``learner.learn(x, y, train, held, scale, previous) -> (stage, lam)`` with targets
        ``y = goal - current`` and the stages kept so far; ``learner.reuses``: whether its
        later stages are an earlier one again (they are then kept whole), as the learners of
        ``d3dmm.training.regressors``.
    n_stages : int
        At most.
    min_improvement : float or None
        With ``per_parameter``, a stage updates only the parameters whose held-out error it
        lowers by this fraction, and the descent stops when it lowers none; else the descent
        stops when a stage lowers the mean held-out error by less. None: every stage is kept,
        whole (a fixed number of stages).
    per_parameter : bool
    scale : (p,) float or None
        The errors' unit per parameter; None: its spread over the training rows at the start.
    progress : bool
        Show a progress bar labelled ``desc``.
    desc : str

    Returns
    -------
    stages : list of regressor
    errors : list of dict
        The start first, then after each stage: mean squared parameter error, each
        parameter divided by ``scale``, on training and held-out rows (``train``,
        ``held_out``), per parameter on held-out ones (``held_out_per_parameter``), and the
        held-out root mean square error per parameter in its own units (``held_out_rms``).
    lambdas : list
        The lambda each stage chose (as a list per parameter where the learner chose per parameter).
    history : list of (n, p) float
        The estimates after each kept stage (the start not included), as :func:`run`'s.
    """
    if scale is None:
        scale = np.maximum((goal - current)[train].std(axis=0), 1e-9)
    errors = [_errors(current, goal, scale, train, held)]
    stages, chosen, history = [], [], []
    for _ in tqdm(range(n_stages), desc=desc, disable=not progress):
        x = features(current)
        reused = learner.reuses and bool(stages)
        stage, lam = learner.learn(x, goal - current, train, held, scale, stages)
        update = _update(stage, x).reshape(np.shape(current))
        updated = current + update  # as step()
        # A reused regressor stays as it was.
        column_wise = per_parameter and not reused and min_improvement is not None
        if column_wise:
            # A stage updates only the parameters it helps on held-out faces: the pose
            # keeps improving for stages after the shape coefficients have stopped.
            before = _column_errors(current, goal, scale, held)
            keep = _column_errors(updated, goal, scale, held) < (1 - min_improvement) * before
            if not keep.any():
                break
            stage = stage.masked(keep)
            # The masked stage's update: its own columns' unchanged, the others' 0 (no second pass).
            updated = current + np.where(keep, update, 0.0)
        stage_errors = _errors(updated, goal, scale, train, held)
        if (not column_wise and min_improvement is not None
                and stage_errors["held_out"] > (1 - min_improvement) * errors[-1]["held_out"]):
            break  # this stage would not help faces it has not seen
        stages.append(stage)
        current = updated
        history.append(current)
        errors.append(stage_errors)
        chosen.append(np.asarray(lam).tolist())
    return stages, errors, chosen, history


class Streamed:
    """A stage's features that are not held: their moments, and a pass that applies a stage.

    What :func:`learn` needs of the features, when ``features(current)`` cannot return the
    ``(n, d)`` matrix: the ridge moments of the training and the held-out rows
    (:class:`d3dmm.optim.ridge.Moments`: the learner chooses lambda and fits from them) and
    each row's update under a chosen stage (one more pass over the rows).

    Parameters
    ----------
    train, held : d3dmm.optim.ridge.Moments
        Of the features ``(d,)`` and the targets ``goal - current`` ``(p,)``, per row set.
    predict : callable
        ``predict(stage) -> (n, p)``: every row's update, ``stage.predict`` of its features.
    """

    def __init__(self, train, held, predict):
        self.train, self.held, self._predict = train, held, predict

    def predict(self, stage):
        return self._predict(stage)


def _update(stage, x):
    """Each row's update by ``stage`` from its features: held, or streamed in a pass."""
    return x.predict(stage) if isinstance(x, Streamed) else stage.predict(x)


def _column_errors(current, goal, scale, rows):
    return (((goal - current)[rows] / scale) ** 2).mean(axis=0)


def _errors(current, goal, scale, train, held):
    r = ((goal - current) / scale) ** 2
    return {"train": float(r[train].mean()), "held_out": float(r[held].mean()),
            "held_out_per_parameter": r[held].mean(axis=0).tolist(),
            "held_out_rms": np.sqrt(((goal - current)[held] ** 2).mean(axis=0)).tolist()}
