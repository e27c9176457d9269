"""Ridge regression for cascade stages, with lambda chosen on held-out groups.

The solve, primal or dual, and the sweep over lambdas are :mod:`d3dmm.optim.ridge`'s; here
is which rows learn and which choose, and how a lambda is chosen per target column.
"""

from __future__ import annotations

import numpy as np

from d3dmm.optim import ridge
from d3dmm.optim.descent import Streamed
from d3dmm.optim.ridge import fit as ridge_fit  # noqa: F401  (the name callers use)


def group_split(groups, held_out_fraction, rng):
    """(train, held_out) boolean masks splitting by group: no group is in both."""
    groups = np.asarray(groups)
    unique = np.unique(groups)
    n_held = max(1, int(round(held_out_fraction * len(unique))))
    if len(unique) < 2:
        raise ValueError("ridge: lambda selection needs samples of at least 2 identities")
    held = rng.choice(unique, min(n_held, len(unique) - 1), replace=False)
    mask = np.isin(groups, held)
    return ~mask, mask


def choose_lambdas(errors, lambdas, per_target=False, tolerance=0.0):
    """Each target column's lambda from the held-out errors of every lambda.

    Parameters
    ----------
    errors : (n_lambdas, m) float
        Held-out error of each lambda's fit, per target column.
    lambdas : (n_lambdas,) float
    per_target : bool
        Else every column takes the lambda with the lowest mean error (the common one).
    tolerance : float
        With ``per_target``, a column takes its own best lambda only where that lowers its
        error by at least this fraction below the common lambda's: each distinct lambda
        costs a factorisation, which a column whose errors are flat does not repay.

    Returns
    -------
    (m,) float
    """
    errors = np.asarray(errors)
    lambdas = np.asarray(lambdas, dtype=float)
    common = int(np.argmin(errors.mean(axis=1)))
    if not per_target:
        return np.full(errors.shape[1], lambdas[common])
    own = np.argmin(errors, axis=0)
    better = errors[own, np.arange(errors.shape[1])] < (1 - max(tolerance, 0.0)) * errors[common]
    return lambdas[np.where(better, own, common)]


def select_lambda(x, y, train, held_out, lambdas, scale, per_target=False, tolerance=0.0):
    """The lambda with the lowest held-out error of fits on every training row, and every lambda's error.

    Parameters
    ----------
    x : (n, d) float
    y : (n, m) float
    train, held_out : (n,) bool
    lambdas : sequence of float
    scale : (m,) float
        The error is the mean squared residual with each target column divided by this.
    per_target, tolerance
        See :func:`choose_lambdas`.

    Returns
    -------
    lam : float, or (m,) float with ``per_target``
    errors : list of float
        Held-out error per lambda, averaged over columns.
    """
    x, y = np.asarray(x), np.asarray(y, dtype=np.float64)
    errors, _ = _sweep_and_fit(x, y, np.flatnonzero(train), np.flatnonzero(held_out), list(lambdas), scale)
    lam = choose_lambdas(errors, lambdas, per_target, tolerance)
    return (lam if per_target else float(lam[0])), errors.mean(axis=1).tolist()


def fit_stage(x, y, train, held_out, lambdas, scale, max_select=2000, seed=0, per_target=False, tolerance=0.0):
    """One cascade stage's regression: lambda chosen on held-out rows, fitted on training rows.

    The system (``X^T X`` or, with fewer training rows than features, the Gram matrix, in
    float32: the costly part) is built once and shared by every lambda and the final fit.
    In the dual case lambda is chosen on at most ``max_select`` training rows, which keeps
    the choice cheap when there are thousands.

    Parameters
    ----------
    x : (n, d) float, or d3dmm.optim.descent.Streamed
        Used in single precision; or the rows' moments (``y``, ``train`` and ``held_out``
        are then in them already), solved in the primal on every training row.
    y : (n, m) float
    train, held_out : (n,) bool
    lambdas : sequence of float
    scale : (m,) float
        Target spreads; the error is the mean squared residual in these units.
    max_select : int
    seed : int
        Draws the selection rows.
    per_target : bool
        Choose lambda per target column (as scikit-learn's ``RidgeCV(alpha_per_target=True)``):
        the columns differ in how much the features say about them (a cascade's pose
        against its shape coefficients), so one lambda for all over- or under-smooths some.
    tolerance : float
        See :func:`choose_lambdas`.

    Returns
    -------
    w : (d, m) float
    b : (m,) float
    lam : float, or (m,) float with ``per_target``
    errors : list of float
        Held-out error per lambda (of the fit on the selection rows), averaged over columns.
    """
    lambdas = list(lambdas)
    if isinstance(x, Streamed):  # rows too many to hold: their moments (the primal, every row)
        errors, fit = _sweep_and_fit_moments(x.train, x.held, lambdas, scale)
        lam = choose_lambdas(errors, lambdas, per_target, tolerance)
        w, b = fit(lam if per_target else lam[0])
        return w, b, (lam if per_target else float(lam[0])), errors.mean(axis=1).tolist()
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float64)
    tr, ho = np.flatnonzero(train), np.flatnonzero(held_out)
    select = None
    if x.shape[1] > len(tr) > max_select:
        select = np.sort(np.random.default_rng(seed).choice(len(tr), max_select, replace=False))
    errors, fit = _sweep_and_fit(x, y, tr, ho, lambdas, scale, select)
    lam = choose_lambdas(errors, lambdas, per_target, tolerance)
    w, b = fit(lam if per_target else lam[0])
    return w, b, (lam if per_target else float(lam[0])), errors.mean(axis=1).tolist()


def _sweep_and_fit(x, y, tr, ho, lambdas, scale, select=None):
    """Every lambda's held-out error, and the fit on the training rows, from one system.

    Parameters
    ----------
    x : (n, d) float
    y : (n, m) float64
    tr, ho : (n_train,), (n_held,) int
        The training and held-out rows.
    lambdas : list of float
    scale : (m,) float
    select : (k,) int or None
        Dual case only: positions within ``tr`` whose fits score the lambdas (None: all).
        Their Gram matrix is a block of the training one; the centring stays the training rows'.

    Returns
    -------
    errors : (n_lambdas, m) float
    fit : callable
        ``fit(lam) -> (w (d, m), b (m,))`` on every training row, ``lam`` a float or (m,).
    """
    x_held, y_held = x[ho], y[ho]
    if len(tr) >= x.shape[1]:
        mx, my, gram, rhs = ridge.normal_equations(x[tr], y[tr])
        errors = ridge.sweep(gram, rhs, lambda w: x_held @ w + (my - mx @ w), y_held, lambdas, scale)

        def fit(lam):
            w = ridge.solve(gram, rhs, lam)
            return w, my - mx.astype(np.float64) @ w

        return errors, fit
    xt = x[tr]  # a copy, centred in place: the (n, d) arrays are hundreds of MB
    mx, my = xt.mean(axis=0), y[tr].mean(axis=0)
    xt -= mx
    gram = ridge.kernel(xt, xt)
    sel = np.arange(len(tr)) if select is None else select
    k_held = ridge.kernel(x_held - mx, xt[sel])
    errors = ridge.sweep(gram[np.ix_(sel, sel)], y[tr][sel] - my, lambda a: k_held @ a + my, y_held, lambdas, scale)

    def fit(lam):
        w = ridge.dual_weights(xt, ridge.solve(gram, y[tr] - my, lam))
        return w, my - mx.astype(np.float64) @ w

    return errors, fit


def _sweep_and_fit_moments(train, held, lambdas, scale):
    """:func:`_sweep_and_fit` from moments: the primal system of the training rows, each
    lambda scored on the held-out rows' moments (the same mean squared scaled residual).

    Parameters
    ----------
    train, held : d3dmm.optim.ridge.Moments
    lambdas : list of float
    scale : (m,) float

    Returns
    -------
    errors : (n_lambdas, m) float
    fit : callable
        ``fit(lam) -> (w (d, m), b (m,))``; a column's weights are its lambda's solution
        of the sweep (a column's solve does not depend on the others'), so no new factorisation.
    """
    mx, my, gram, rhs = train.centred()
    solutions = [ridge.solve(gram, rhs, lam) for lam in lambdas]
    scale = np.asarray(scale, dtype=float)
    errors = np.array([held.residuals(w, my - mx @ w) / scale**2 for w in solutions])

    def fit(lam):
        lam = np.broadcast_to(np.asarray(lam, dtype=float), (rhs.shape[1],))
        w = np.empty(rhs.shape)
        for value, solution in zip(lambdas, solutions):
            cols = lam == value
            w[:, cols] = solution[:, cols]
        return w, my - mx @ w

    return errors, fit
