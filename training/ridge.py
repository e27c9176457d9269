"""Ridge regression for cascade stages, with lambda chosen on held-out groups.

With fewer samples than features the dual form ``X^T (X X^T + lam I)^-1 Y`` is solved
by Cholesky (far more accurate than the primal normal equations there); otherwise the
primal ``(X^T X + lam I)^-1 X^T Y`` with ``X^T X`` accumulated in chunks, so memory does
not grow with the number of samples. Features and targets are centred; the bias is
not penalised.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

CHUNK = 4096


def ridge_fit(x, y, lam):
    """Fit ``y ~ x @ w + b``.

    Parameters
    ----------
    x : (n, d) float
    y : (n, m) float
    lam : float

    Returns
    -------
    w : (d, m) float
    b : (m,) float
    """
    x = np.asarray(x)
    y = np.asarray(y, dtype=np.float64)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    n, d = x.shape
    if n < d:
        xc = (x - mx).astype(np.float64)
        k = xc @ xc.T
        k[np.diag_indices_from(k)] += lam
        w = xc.T @ cho_solve(cho_factor(k, lower=True, check_finite=False), y - my, check_finite=False)
    else:
        g = np.zeros((d, d))
        r = np.zeros((d, y.shape[1]))
        for start in range(0, n, CHUNK):
            xc = (x[start : start + CHUNK] - mx).astype(np.float64)
            g += xc.T @ xc
            r += xc.T @ (y[start : start + CHUNK] - my)
        g[np.diag_indices_from(g)] += lam
        w = cho_solve(cho_factor(g, lower=True, check_finite=False), r, check_finite=False)
    return w, my - mx @ w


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


def _shifted(k, lam):
    """A copy of ``k + lam I`` (without allocating the identity: the Gram matrices are 200 MB)."""
    out = k.copy()
    out[np.diag_indices_from(out)] += lam
    return out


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
    """The lambda with the lowest held-out error, and every lambda's error.

    The error is the mean squared residual with each target column divided by ``scale``.
    With ``per_target``, the lambda is chosen per column (see :func:`choose_lambdas`):
    an ``(m,)`` array.
    """
    errors = []
    for lam in lambdas:
        w, b = ridge_fit(x[train], y[train], lam)
        r = (y[held_out] - (x[held_out] @ w + b)) / scale
        errors.append(np.mean(r**2, axis=0))
    errors = np.array(errors)
    lam = choose_lambdas(errors, lambdas, per_target, tolerance)
    return (lam if per_target else float(lam[0])), errors.mean(axis=1).tolist()


def fit_stage(x, y, train, held_out, lambdas, scale, max_select=2000, seed=0, per_target=False, tolerance=0.0):
    """One cascade stage's regression: lambda chosen on held-out rows, fitted on training rows.

    In the dual case the Gram matrices are computed once (in float32, the costly
    part) and shared by every lambda; lambda is chosen on at most ``max_select``
    training rows, which keeps the choice cheap when there are thousands.

    Parameters
    ----------
    x : (n, d) float
    y : (n, m) float
    train, held_out : (n,) bool
    lambdas : sequence of float
    scale : (m,) float
        Target spreads; the error is the mean squared residual in these units.
    per_target : bool
        Choose lambda per target column (as scikit-learn's ``RidgeCV(alpha_per_target=True)``):
        the columns differ in how much the features say about them (a cascade's pose
        against its shape coefficients), so one lambda for all over- or under-smooths some.

    Returns
    -------
    w : (d, m) float
    b : (m,) float
    lam : float, or (m,) float with ``per_target``
    errors : list of float
        Held-out error per lambda (of the fit on the selection rows), averaged over columns.
    """
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float64)
    tr, ho = np.flatnonzero(train), np.flatnonzero(held_out)
    if len(tr) >= x.shape[1]:
        lam, errors = select_lambda(x, y, train, held_out, list(lambdas), scale, per_target, tolerance)
        if not per_target:
            w, b = ridge_fit(x[tr], y[tr], lam)
            return w, b, lam, errors
        w, b = np.zeros((x.shape[1], y.shape[1])), np.zeros(y.shape[1])
        for value in np.unique(lam):
            cols = lam == value
            w[:, cols], b[cols] = ridge_fit(x[tr], y[tr][:, cols], value)
        return w, b, lam, errors
    xt = x[tr]  # a copy, centred in place: the (n, d) arrays are hundreds of MB
    mx = xt.mean(axis=0)
    my = y[tr].mean(axis=0)
    xt -= mx
    k_tr = (xt @ xt.T).astype(np.float64)
    sel = np.arange(len(tr))  # positions within the training rows
    if len(tr) > max_select:
        sel = np.sort(np.random.default_rng(seed).choice(len(tr), max_select, replace=False))
    k_sel = k_tr[np.ix_(sel, sel)]  # the selection rows' Gram matrix is a block of the training one
    k_held = ((x[ho] - mx) @ xt[sel].T).astype(np.float64)
    errors = []
    y_sel = y[tr][sel]
    for lam in lambdas:
        a = cho_solve(cho_factor(_shifted(k_sel, lam), lower=True, overwrite_a=True, check_finite=False),
                      y_sel - my, check_finite=False)
        errors.append(np.mean(((y[ho] - (k_held @ a + my)) / scale) ** 2, axis=0))
    errors = np.array(errors)  # (lambdas, m)
    lam = choose_lambdas(errors, lambdas, per_target, tolerance)
    a = np.empty((len(tr), y.shape[1]))
    for value in np.unique(lam):  # one factorisation per distinct lambda
        cols = lam == value
        a[:, cols] = cho_solve(cho_factor(_shifted(k_tr, value), lower=True, overwrite_a=True, check_finite=False),
                               y[tr][:, cols] - my[cols], check_finite=False)
    # In single precision, like the Gram matrix: w sums the rows, it needs no more digits.
    w = (xt.T @ a.astype(np.float32)).astype(np.float64)
    return w, my - mx.astype(np.float64) @ w, (lam if per_target else float(lam[0])), errors.mean(axis=1).tolist()
