"""Ridge regression: one regularised solve, primal or dual, and the sweep over penalties.

Centred ridge ``y ~ x @ w + b`` minimises ``|Yc - Xc w|^2 + lam |w|^2`` (the bias is not
penalised). With fewer samples than features it is solved in the dual,
``w = Xc^T (Xc Xc^T + lam I)^-1 Yc``, by Cholesky (far more accurate than the primal normal
equations there); otherwise in the primal, ``w = (Xc^T Xc + lam I)^-1 Xc^T Yc``, with
``Xc^T Xc`` accumulated in chunks so memory does not grow with the number of samples. Either
way the system is ``(G + lam I) A = R``: :func:`solve` solves it for one penalty or one per
target column, as scikit-learn's ``_solve_cholesky_kernel`` does.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import blas, cho_factor, cho_solve

CHUNK = 4096  # rows per block of the primal accumulation


def solve(gram, rhs, lam):
    """``(gram + lam I)^-1 rhs`` by Cholesky, one factorisation per distinct penalty.

    Parameters
    ----------
    gram : (k, k) float
        Symmetric positive semi-definite: ``Xc^T Xc`` (primal, ``k = d``) or ``Xc Xc^T``
        (dual, ``k = n``). Not modified.
    rhs : (k, m) float
        ``Xc^T Yc`` (primal) or ``Yc`` (dual).
    lam : float or (m,) float
        One penalty for every column, or one per column.

    Returns
    -------
    (k, m) float64
        The primal weights, or the dual coefficients.
    """
    lam = np.asarray(lam, dtype=float)
    if lam.ndim == 0:
        return _cholesky_solve(gram, rhs, float(lam))
    if lam.shape != (rhs.shape[1],):
        raise ValueError(f"ridge: expected one penalty or {rhs.shape[1]}, got shape {lam.shape}")
    out = np.empty(rhs.shape)
    for value in np.unique(lam):  # a column shares its factorisation with every column of its penalty
        cols = lam == value
        out[:, cols] = _cholesky_solve(gram, rhs[:, cols], value)
    return out


def _cholesky_solve(gram, rhs, lam):
    # The shifted copy leaves the Gram matrix to the next penalty; no identity is allocated (they reach 200 MB).
    shifted = gram.astype(np.float64, copy=True)
    shifted[np.diag_indices_from(shifted)] += lam
    factor = cho_factor(shifted, lower=True, overwrite_a=True, check_finite=False)
    return cho_solve(factor, rhs, check_finite=False)


def normal_equations(x, y):
    """The centred primal system, accumulated in double in chunks of rows.

    Parameters
    ----------
    x : (n, d) float
        Centred in its own precision, then promoted chunk by chunk.
    y : (n, m) float

    Returns
    -------
    mx : (d,) float, in x's precision
    my : (m,) float64
        The column means.
    gram : (d, d) float64
        ``Xc^T Xc``.
    rhs : (d, m) float64
        ``Xc^T Yc``.
    """
    x = np.asarray(x)
    y = np.asarray(y, dtype=np.float64)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    n, d = x.shape
    gram = np.zeros((d, d))
    rhs = np.zeros((d, y.shape[1]))
    for start in range(0, n, CHUNK):
        xc = (x[start : start + CHUNK] - mx).astype(np.float64)
        gram += xc.T @ xc
        rhs += xc.T @ (y[start : start + CHUNK] - my)
    return mx, my, gram, rhs


def kernel(a, b):
    """``a @ b.T`` in the rows' own precision, returned in double.

    Parameters
    ----------
    a : (n, d) float
    b : (k, d) float

    Returns
    -------
    (n, k) float64
        Single-precision rows (the cascade's) make the costly product single precision too.
    """
    return (a @ b.T).astype(np.float64)


def dual_weights(xc, coef):
    """Primal weights ``Xc^T A`` from dual coefficients, in the features' precision.

    Parameters
    ----------
    xc : (n, d) float
        The centred training rows.
    coef : (n, m) float

    Returns
    -------
    (d, m) float64
        The weights only sum rows: single-precision rows need no more digits than the Gram.
    """
    return (xc.T @ coef.astype(xc.dtype)).astype(np.float64)


def fit(x, y, lam, dual=None):
    """Fit ``y ~ x @ w + b`` with the ridge penalty ``lam`` on ``w``.

    Parameters
    ----------
    x : (n, d) float
        The dual works in this precision (see :func:`kernel`); the primal in double.
    y : (n, m) float
    lam : float or (m,) float
        One penalty, or one per target column.
    dual : bool or None
        The form; None: the dual with fewer samples than features, else the primal.

    Returns
    -------
    w : (d, m) float64
    b : (m,) float64
    """
    x = np.asarray(x)
    y = np.asarray(y, dtype=np.float64)
    if dual is None:
        dual = x.shape[0] < x.shape[1]
    if dual:
        mx, my = x.mean(axis=0), y.mean(axis=0)
        xc = x - mx
        w = dual_weights(xc, solve(kernel(xc, xc), y - my, lam))
    else:
        mx, my, gram, rhs = normal_equations(x, y)
        w = solve(gram, rhs, lam)
    return w, my - mx.astype(np.float64) @ w


def sweep(gram, rhs, predict, y_held, lambdas, scale):
    """Every penalty's held-out error: solve, predict the held-out rows, score per column.

    Parameters
    ----------
    gram, rhs : the system of :func:`solve`
    predict : callable
        ``predict(coef (k, m)) -> (h, m)``: the held-out predictions from the solution.
    y_held : (h, m) float
        The held-out targets.
    lambdas : sequence of float
    scale : (m,) float
        Target spreads: the error is the mean squared residual in these units.

    Returns
    -------
    (n_lambdas, m) float
        Per penalty, the held-out mean squared scaled residual of each column.
    """
    errors = []
    for lam in lambdas:
        residual = (y_held - predict(solve(gram, rhs, lam))) / scale
        errors.append(np.mean(residual**2, axis=0))
    return np.array(errors)


class Moments:
    """A set of rows' sufficient statistics for ridge, accumulated chunk by chunk in double.

    Rows are added in chunks (:meth:`add`), so ``X`` is never held: memory is ``d x d``
    whatever the number of rows. The sums are of the rows minus a shift (the first chunk's
    mean), which keeps them small, so centring them afterwards (:meth:`centred`) loses no
    digits as ``X^T X - n mx mx^T`` would. :func:`solve` then solves the centred system as
    :func:`fit`'s primal does; :meth:`residuals` scores any linear fit on these rows from
    the moments alone (``|Y - X W - b|^2`` per column, from the traces' diagonals).

    Parameters
    ----------
    d, m : int
        Features and targets per row.
    """

    def __init__(self, d, m):
        self.n = 0
        self.shift_x = self.shift_y = None
        self.sx, self.sy = np.zeros(d), np.zeros(m)
        # Fortran order: BLAS adds each chunk's product into it in place (no d x d temporary).
        self.sxx, self.sxy, self.syy = np.zeros((d, d), order="F"), np.zeros((d, m)), np.zeros((m, m))
        self._centred = False

    def add(self, x, y):
        """Add rows: ``x`` (c, d) float (products in double), ``y`` (c, m) float."""
        if self._centred:
            raise RuntimeError("ridge moments: rows added after centring")
        x, y = np.asarray(x), np.asarray(y, dtype=np.float64)
        if not len(x):
            return
        if self.shift_x is None:
            self.shift_x, self.shift_y = x.mean(axis=0, dtype=np.float64), y.mean(axis=0)
        xs, ys = x.astype(np.float64) - self.shift_x, y - self.shift_y
        self.n += len(x)
        self.sx += xs.sum(axis=0)
        self.sy += ys.sum(axis=0)
        out = blas.dsyrk(1.0, xs.T, beta=1.0, c=self.sxx, overwrite_c=True)  # upper triangle only
        if out is not self.sxx and not np.shares_memory(out, self.sxx):
            self.sxx = out
        self.sxy += xs.T @ ys
        self.syy += ys.T @ ys

    def centred(self):
        """The centred system, in place of the sums (done once; the sums are gone after).

        Returns
        -------
        mx : (d,) float64
        my : (m,) float64
            The column means.
        gram : (d, d) float64
            ``Xc^T Xc``.
        rhs : (d, m) float64
            ``Xc^T Yc``.
        """
        if not self._centred:
            if self.n == 0:
                raise ValueError("ridge moments: no rows")
            dx, dy = self.sx / self.n, self.sy / self.n
            # In blocks: no second d x d array. The lower triangle from the upper first, then the centring.
            for start in range(0, len(dx), CHUNK):
                stop = start + CHUNK
                self.sxx[start:stop, :start] = self.sxx[:start, start:stop].T
                block = self.sxx[start:stop, start:stop]
                block[:] = np.triu(block) + np.triu(block, 1).T
            for start in range(0, len(dx), CHUNK):
                self.sxx[start : start + CHUNK] -= np.outer(self.sx[start : start + CHUNK], dx)
            self.sxy -= np.outer(self.sx, dy)
            self.syy -= np.outer(self.sy, dy)
            self.mx, self.my = self.shift_x + dx, self.shift_y + dy
            self._centred = True
        return self.mx, self.my, self.sxx, self.sxy

    def residuals(self, w, b):
        """Per column, the rows' mean squared residual of ``y ~ x @ w + b``.

        Parameters
        ----------
        w : (d, m) float
        b : (m,) float

        Returns
        -------
        (m,) float64
            ``(|Yc|^2 - 2 w^T Xc^T Yc + w^T Xc^T Xc w) / n + (my - mx w - b)^2`` per column.
        """
        mx, my, gram, rhs = self.centred()
        w = np.asarray(w, dtype=np.float64)
        spread = np.diag(self.syy) - 2 * np.einsum("dm,dm->m", w, rhs) + np.einsum("dm,dm->m", w, gram @ w)
        return np.maximum(spread, 0.0) / self.n + (my - mx @ w - np.asarray(b, dtype=np.float64)) ** 2
