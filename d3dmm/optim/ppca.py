"""PCA with missing values: EM-PCA, probabilistic PCA and variational Bayesian PCA.

One EM loop serves three models of ``x_j = W s_j + m + e_j`` over the observed entries of
each sample ``x_j`` (Ilin and Raiko 2010, "Practical approaches to principal component
analysis in the presence of missing values"):

- ``"pca"``: least squares on the observed entries by alternating least squares (no prior,
  no posterior covariance; their "ALS" / imputation algorithm);
- ``"ppca"``: Tipping and Bishop's probabilistic PCA, ``s ~ N(0, I)``, ``e ~ N(0, v I)``,
  maximum likelihood with the missing entries marginalised (the E-step's posterior of
  ``s_j`` uses only the observed rows of ``W``);
- ``"bppca"``: variational Bayesian PCA, Gaussian posteriors over ``s_j`` and over each
  row's ``[w_i, m_i]``, priors ``w_ik ~ N(0, v_wk)`` (automatic relevance determination:
  a column the data do not support has ``v_wk`` driven to zero and is pruned) and
  ``m_i ~ N(0, v_m)``, the hyperparameters and ``v`` by their updates.

The E-step runs per block of samples (``block_size`` rows of ``X`` at a time), so memory
grows with the number of columns, never with an ``n x d`` copy of the data: the sufficient
statistics are one ``(K+1, K+1)`` matrix per column group and one ``(K+1,)`` vector per
column. Columns come in groups observed together (``group=3``: a vertex's xyz), which
share those matrices.

After fitting, the solution is turned into the PCA form: the mean, orthonormal components
and their variances (the variance of the fitted distribution along each component, so
with nothing missing ``ppca`` gives PCA's eigenvalues of the ``1/n`` sample covariance).
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

METHODS = ("pca", "ppca", "bppca")
# A bppca component whose variance (beyond the noise) falls below this fraction of the
# largest one's has been pruned by its ARD prior.
PRUNE_FRACTION = 1e-6
# Up to this many samples the starting SVD is exact (from their Gram matrix, n^2 d work).
GRAM_SAMPLES = 2000
# Relative ridge on the least-squares systems of "pca" (no prior keeps them regular).
_ALS_RIDGE = 1e-10


class PPCA:
    """PCA of data with missing entries (scikit-learn estimator shape).

    Parameters
    ----------
    n_components : int
        K, the number of components fitted (``bppca`` may keep fewer).
    method : {"pca", "ppca", "bppca"}
        See the module docstring.
    max_iter : int
        EM iterations at most.
    tol : float
        Converged when, between two iterations, the sine of the largest principal angle
        between the component spans, the largest relative change of a variance and the
        relative change of the noise variance are all below ``tol``.
    block_size : int
        Samples per block of the E-step.
    group : int
        Columns per group observed together (3: xyz vertices); ``d`` must be a multiple.
    init : {"svd", "random"}
        Start from an SVD of the mean-filled data (block by block: exact from the samples'
        Gram matrix up to ``GRAM_SAMPLES`` samples, else randomised), or from random
        components. With nothing missing the SVD start is PCA itself and the EM confirms it
        in a few iterations; from a random start it finds it on its own (tests/test_ppca.py).
    random_state : int
    progress : bool
        A tqdm bar over the iterations.
    expand : bool
        ``bppca``: take the parameter-expanded step ``ppca`` always takes (see
        :func:`_expanded`); it reached the same fit in about half the iterations here.

    Attributes
    ----------
    mean_ : (d,) float
    components_ : (k, d) float
        Orthonormal rows, by decreasing variance (``k = n_components_``).
    explained_variance_ : (k,) float
        The fitted distribution's variance along each component, data units squared
        (``ppca``/``bppca``: the component's own variance plus ``noise_variance_``).
    noise_variance_ : float
        Per-entry residual variance (``pca``: the mean squared residual on the observed
        entries).
    n_components_ : int
        Components kept (``bppca``: those ARD did not prune).
    n_iter_ : int
        EM iterations run.
    converged_ : bool
    ard_variances_ : (K,) float
        ``bppca`` only: the prior variances ``v_wk`` of the fitted columns.
    """

    def __init__(self, n_components=20, method="ppca", max_iter=500, tol=1e-6, block_size=256, group=1,
                 init="svd", random_state=0, progress=False, expand=True):
        self.n_components = n_components
        self.method = method
        self.max_iter = max_iter
        self.tol = tol
        self.block_size = block_size
        self.group = group
        self.init = init
        self.random_state = random_state
        self.progress = progress
        self.expand = expand

    # -- input -----------------------------------------------------------------
    def _check_params(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        for name in ("n_components", "max_iter", "block_size", "group"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if not self.tol > 0:
            raise ValueError(f"tol: expected a positive number, got {self.tol!r}")
        if self.init not in ("svd", "random"):
            raise ValueError(f"init: expected 'svd' or 'random', got {self.init!r}")

    def _group_mask(self, X, mask):
        """The (n, d / group) bool mask of observed column groups, checked against X."""
        n, d = X.shape
        g = self.group
        if d % g:
            raise ValueError(f"X: {d} columns is not a multiple of group={g}")
        if mask is None:
            finite = np.isfinite(X).reshape(n, d // g, g)
            if np.any(finite.any(axis=2) != finite.all(axis=2)):
                raise ValueError(f"X: a group of {g} columns is partly NaN; a group is observed or missing as a whole")
            return finite.all(axis=2)
        mask = np.asarray(mask)
        if mask.dtype != bool:
            raise ValueError(f"mask: expected bool (True = observed), got {mask.dtype}")
        if mask.shape == (n, d):
            grouped = mask.reshape(n, d // g, g)
            if np.any(grouped.any(axis=2) != grouped.all(axis=2)):
                raise ValueError(f"mask: a group of {g} columns is partly observed; a group is observed or missing "
                                 "as a whole")
            mask = grouped[:, :, 0]
        elif mask.shape != (n, d // g):
            raise ValueError(f"mask: expected shape {(n, d)} or {(n, d // g)}, got {mask.shape}")
        return mask

    def _check_data(self, X, mask):
        X = np.asarray(X, dtype=float)
        if X.ndim != 2:
            raise ValueError(f"X: expected a 2-D array (n_samples, n_features), got shape {X.shape}")
        m = self._group_mask(X, mask)
        n = X.shape[0]
        empty = np.flatnonzero(~m.any(axis=1))
        if empty.size:
            raise ValueError(f"X: sample(s) {empty[:10].tolist()} have no observed entry")
        never = np.flatnonzero(~m.any(axis=0))
        if never.size:
            raise ValueError(f"X: column group(s) {never[:10].tolist()} ({never.size} in all) are never observed; "
                             "their mean and components are undetermined")
        for start in range(0, n, self.block_size):  # by blocks: no (n, d) temporary
            rows = slice(start, start + self.block_size)
            bad = ~np.isfinite(X[rows]) & np.repeat(m[rows], self.group, axis=1)
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise ValueError(f"X: non-finite value at an observed entry (sample {start + i}, column {j})")
        if n <= self.n_components:
            raise ValueError(f"n_components={self.n_components} needs at least {self.n_components + 1} samples, "
                             f"got {n}")
        if self.n_components >= X.shape[1]:
            raise ValueError(f"n_components={self.n_components} must be below the {X.shape[1]} features")
        return X, m

    def _blocks(self, X, m):
        """Yield ``(rows, observed groups (b, G) float, data with missing entries 0 (b, d))``."""
        g = self.group
        for start in range(0, X.shape[0], self.block_size):
            rows = slice(start, min(start + self.block_size, X.shape[0]))
            mb = m[rows]
            xb = np.where(np.repeat(mb, g, axis=1), X[rows], 0.0)
            yield rows, mb.astype(float), xb

    # -- fitting ---------------------------------------------------------------
    def fit(self, X, mask=None):
        """Fit the model to the observed entries of ``X``.

        Parameters
        ----------
        X : (n, d) float
            Any value (NaN included) at the missing entries.
        mask : (n, d) or (n, d / group) bool, optional
            True where observed (per column, or per column group); default: where ``X``
            is finite.

        Returns
        -------
        self
        """
        self._check_params()
        X, m = self._check_data(X, mask)
        n, d = X.shape
        g, K = self.group, self.n_components
        bayes, ml = self.method == "bppca", self.method == "ppca"
        counts = m.sum(axis=0).astype(float)  # (G,) samples observing each group
        n_obs = g * counts.sum()
        xx = 0.0  # the sum of squares of the observed entries
        col_sum = np.zeros(d)
        for _, mb, xb in self._blocks(X, m):
            xx += float(np.sum(xb * xb))
            col_sum += xb.sum(axis=0)
        mean0 = col_sum / np.repeat(counts, g)
        W, v = self._initial(X, m, mean0)
        theta = np.concatenate([W, mean0[:, None]], axis=1)  # (d, K+1): [w_i, m_i] per row
        cov = np.zeros((d // g, K + 1, K + 1)) if bayes else None  # per group posterior covariance / v
        prior = np.zeros(K + 1)  # 1 / prior variances of [w, m] (bppca)
        if bayes:
            prior[:K] = d / np.maximum(np.sum(W**2, axis=0), 1e-12)
            prior[K] = d / max(float(np.sum(mean0**2)), 1e-12)
        previous = None
        self.converged_ = False
        bar = tqdm(range(self.max_iter), desc=f"{self.method} EM", unit="it", disable=not self.progress)
        for it in bar:
            A, B, zsum = self._e_step(X, m, theta, cov, v)
            theta, cov, v = self._m_step(A, B, xx, n_obs, prior, v, bayes)
            if ml or (bayes and self.expand):
                theta, cov, zsum = _expanded(theta, cov, zsum, n)
            if bayes:
                second = np.sum(theta**2, axis=0) + g * np.einsum("gkk->k", cov)
                prior = d / np.maximum(second, 1e-300)
            current = self._pca_form(theta, zsum, n, v, ml or bayes)
            self.n_iter_ = it + 1
            if previous is not None:
                change = _change(previous, current, v if (ml or bayes) else 0.0)
                bar.set_postfix(change=f"{change:.1e}")
                if change < self.tol:
                    self.converged_ = True
                    break
            previous = current
        bar.close()
        mean, comps, variances, _ = current
        if bayes:
            keep = variances - v > PRUNE_FRACTION * (variances[0] - v)
            comps, variances = comps[keep], variances[keep]
            self.ard_variances_ = 1.0 / prior[:K]
        self.mean_, self.components_, self.explained_variance_ = mean, comps, variances
        self.noise_variance_ = float(v)
        self.n_components_ = len(variances)
        return self

    def _initial(self, X, m, mean0):
        """Initial W (d, K) and noise v: from an SVD of the mean-filled data, or random."""
        n, d = X.shape
        K, g = self.n_components, self.group
        rng = np.random.default_rng(self.random_state)
        total = 0.0
        for rows, mb, xb in self._blocks(X, m):
            total += float(np.sum((xb - np.repeat(mb, g, axis=1) * mean0) ** 2))
        total /= n  # the mean-filled data's total variance
        if self.init == "random":
            W = rng.standard_normal((d, K))
            W *= np.sqrt(total / d) / np.linalg.norm(W, axis=0)
            return W, total / d
        basis, variances = self._filled_svd(X, m, mean0, rng)
        v = max((total - variances.sum()) / (d - K), 1e-6 * total / d)
        signal = np.maximum(variances - (v if self.method != "pca" else 0.0), 1e-3 * variances)
        return basis * np.sqrt(signal), v

    def _filled_svd(self, X, m, mean0, rng, power=8):
        """Leading K right singular vectors (d, K) and variances (1/n) of the centred,
        mean-filled data, block by block: exactly from the samples' Gram matrix when there
        are at most ``GRAM_SAMPLES``, else by a randomised range finder (Halko et al. 2011)."""
        n, d = X.shape
        K, g = self.n_components, self.group

        def centred(mb, xb):
            return xb - np.repeat(mb, g, axis=1) * mean0

        if n <= GRAM_SAMPLES:
            gram = np.zeros((n, n))
            blocks = list(self._blocks(X, m)) if n <= self.block_size else None
            for rows, mb, xb in blocks or self._blocks(X, m):
                xi = centred(mb, xb)
                for rows2, mb2, xb2 in blocks or self._blocks(X, m):
                    if rows2.start >= rows.start:
                        gram[rows, rows2] = xi @ centred(mb2, xb2).T
                        gram[rows2, rows] = gram[rows, rows2].T
            values, vectors = np.linalg.eigh(gram)
            values, vectors = values[::-1][:K], vectors[:, ::-1][:, :K]
            basis = np.zeros((d, K))
            for rows, mb, xb in self._blocks(X, m):
                basis += centred(mb, xb).T @ vectors[rows]
            basis /= np.linalg.norm(basis, axis=0)
            return basis, np.maximum(values, 0.0) / n
        p = min(n, d, K + max(10, K // 2))

        Q = rng.standard_normal((d, p))
        for _ in range(power + 1):
            Q = np.linalg.qr(Q)[0]
            Y = np.empty((n, p))
            for rows, mb, xb in self._blocks(X, m):
                Y[rows] = centred(mb, xb) @ Q
            Y = np.linalg.qr(Y)[0]
            Q = np.zeros((d, p))
            for rows, mb, xb in self._blocks(X, m):
                Q += centred(mb, xb).T @ Y[rows]
        # Q = Xc^T Y: its SVD gives Xc's right singular vectors within the range found.
        u, s, _ = np.linalg.svd(Q, full_matrices=False)
        return u[:, :K], s[:K] ** 2 / n

    def _e_step(self, X, m, theta, cov, v):
        """Posterior of every sample's latent, and the M-step's statistics.

        Returns
        -------
        A : (G, K+1, K+1) float
            Per column group, the sum over its observing samples of ``E[z z^T]``, ``z = [s, 1]``.
        B : (d, K+1) float
            Per column, the sum over its observing samples of ``x_ij E[z_j]``.
        zsum : (K+1, K+1) float
            The sum of ``E[z z^T]`` over every sample.
        """
        d, K1 = theta.shape
        K, g = K1 - 1, self.group
        G = d // g
        W = theta[:, :K]
        groups = theta.reshape(G, g, K1)
        # Per group: sum over its rows of E[w w^T] and E[w m] (their posterior covariance included).
        wz = np.matmul(groups[:, :, :K].transpose(0, 2, 1), groups)
        if cov is not None:
            wz += g * cov[:, :K, :]
        # Symmetric matrices travel as their upper triangles: half the work of the two big products.
        iu, iu1 = np.triu_indices(K), np.triu_indices(K1)
        P = wz[:, iu[0], iu[1]]
        c = wz[:, :, K]
        A = np.zeros((G, len(iu1[0])))
        B = np.zeros((d, K1))
        zsum = np.zeros((K1, K1))
        eye = np.eye(K)
        for rows, mb, xb in self._blocks(X, m):
            gram = np.empty((len(mb), K, K))
            gram[:, iu[0], iu[1]] = gram[:, iu[1], iu[0]] = mb @ P
            h = xb @ W - mb @ c
            if self.method == "pca":
                ridge = _ALS_RIDGE * np.trace(gram, axis1=1, axis2=2)[:, None, None] / K
                system = gram + ridge * eye
            else:
                system = gram + v * eye
            inv = np.linalg.inv(system)
            s = np.matmul(inv, h[:, :, None])[:, :, 0]
            ezz = np.empty((len(s), K1, K1))
            ezz[:, :K, :K] = s[:, :, None] * s[:, None, :]
            if self.method != "pca":
                ezz[:, :K, :K] += v * inv
            ezz[:, :K, K] = ezz[:, K, :K] = s
            ezz[:, K, K] = 1.0
            A += mb.T @ ezz[:, iu1[0], iu1[1]]
            B += xb.T @ np.concatenate([s, np.ones((len(s), 1))], axis=1)
            zsum += ezz.sum(axis=0)
        full = np.empty((G, K1, K1))
        full[:, iu1[0], iu1[1]] = full[:, iu1[1], iu1[0]] = A
        return full, B, zsum

    def _m_step(self, A, B, xx, n_obs, prior, v, bayes):
        """New ``[W, m]`` (posterior means for bppca), their per-group posterior covariance, and the noise."""
        G, K1, _ = A.shape
        g = self.group
        system = A.copy()
        if bayes:
            system += v * np.diag(prior)  # the prior's precision, in units of the noise
        else:
            k = np.arange(K1)
            system[:, k, k] += _ALS_RIDGE * system[:, k, k].mean(axis=1, keepdims=True)
        rhs = B.reshape(G, g, K1).transpose(0, 2, 1)
        if bayes:  # the inverse is the posterior covariance anyway
            inverse = np.linalg.inv(system)
            theta = np.matmul(inverse, rhs).transpose(0, 2, 1).reshape(G * g, K1)
            cov = v * inverse
        else:
            theta = np.linalg.solve(system, rhs).transpose(0, 2, 1).reshape(G * g, K1)
            cov = None
        # E[sum over observed (x - w^T s - m)^2] with the new parameters and the E-step's posteriors.
        groups = theta.reshape(G, g, K1)
        fit = np.sum(np.matmul(groups, A) * groups)
        residual = xx - 2.0 * float(np.sum(theta * B)) + float(fit)
        if bayes:
            residual += g * float(np.vdot(A, cov))  # both symmetric: the trace of their product (no temporary)
        return theta, cov, max(residual / n_obs, 1e-12 * xx / n_obs)

    @staticmethod
    def _pca_form(theta, zsum, n, v, add_noise):
        """(mean (d,), components (K, d), variances (K,), noise): the fitted distribution's PCA."""
        K = theta.shape[1] - 1
        W, m = theta[:, :K], theta[:, K]
        s_mean = zsum[:K, K] / n
        s_cov = zsum[:K, :K] / n - np.outer(s_mean, s_mean)
        mean = m + W @ s_mean
        q, r = np.linalg.qr(W)
        values, vectors = np.linalg.eigh(r @ s_cov @ r.T)
        order = np.argsort(values)[::-1]
        values = np.maximum(values[order], 0.0)
        comps = (q @ vectors[:, order]).T
        return mean, comps, values + (v if add_noise else 0.0), v

    # -- using the fit ---------------------------------------------------------
    def transform(self, x, mask=None, n_components=None):
        """Coefficients (data units) along the components, fitted on the observed entries only.

        The posterior mean of PPCA under the fitted model: the prior variance of
        component k is ``explained_variance_[k] - noise_variance_``, the noise
        ``noise_variance_`` per observed entry.

        Parameters
        ----------
        x : (d,) or (m, d) float
        mask : like ``x`` or grouped (``(m, d / group)``) bool, optional
            True where observed; default where ``x`` is finite.
        n_components : int, optional
            Use only the first components (default all kept).

        Returns
        -------
        (k,) or (m, k) float
        """
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        x2 = x[None] if single else x
        if x2.ndim != 2 or x2.shape[1] != self.mean_.size:
            raise ValueError(f"x: expected {self.mean_.size} features, got shape {x.shape}")
        mk = None if mask is None else np.asarray(mask)
        if mk is not None and single:
            mk = mk[None]
        full = np.repeat(self._group_mask(x2, mk), self.group, axis=1)
        k = self.n_components_ if n_components is None else int(n_components)
        if not 1 <= k <= self.n_components_:
            raise ValueError(f"n_components: expected 1..{self.n_components_}, got {n_components}")
        U = self.components_[:k].T
        noise = self.noise_variance_
        prior = np.maximum(self.explained_variance_[:k] - noise, 1e-12 * self.explained_variance_[0])
        out = np.empty((len(x2), k))
        for i, (row, obs) in enumerate(zip(x2, full)):
            if not obs.any():
                raise ValueError(f"x: sample {i} has no observed entry")
            Uo = U[obs]
            system = Uo.T @ Uo + np.diag(noise / prior)
            out[i] = np.linalg.solve(system, Uo.T @ (row[obs] - self.mean_[obs]))
        return out[0] if single else out

    def reconstruct(self, x, mask=None, n_components=None):
        """The whole vector from its observed entries: ``mean + coefficients @ components``.

        Parameters and mask as in :meth:`transform`.

        Returns
        -------
        (d,) or (m, d) float
        """
        coef = self.transform(x, mask, n_components)
        return self.mean_ + coef @ self.components_[: coef.shape[-1]]


def _expanded(theta, cov, zsum, n):
    """The parameter-expanded EM step (Liu, Rubin and Wu 1998): the latent's mean and
    covariance over the samples, fitted, folded back into ``[W, m]``.

    The prior ``s ~ N(0, I)`` pins the latent's offset and scale only weakly (along a
    component of variance ``l`` by ``v / l`` per iteration): folding them into the mean and
    columns leaves the fitted distribution as it is and removes that slow mode.

    Returns
    -------
    theta, cov, zsum
        Transformed; ``zsum`` is then that of latents of mean 0 and covariance I.
    """
    K = theta.shape[1] - 1
    s_mean = zsum[:K, K] / n
    try:
        chol = np.linalg.cholesky(zsum[:K, :K] / n - np.outer(s_mean, s_mean))
    except np.linalg.LinAlgError:  # a latent with no spread left: nothing to fold
        return theta, cov, zsum
    T = np.eye(K + 1)
    T[:K, :K] = chol.T
    T[K, :K] = s_mean
    theta = theta @ T.T
    if cov is not None:
        cov = T @ cov @ T.T
    zsum = n * np.eye(K + 1)
    return theta, cov, zsum


def _change(previous, current, floor):
    """The largest relative change between two PCA forms (see ``PPCA`` ``tol``); ``floor``
    is the noise variance within the variances."""
    (_, c0, v0, n0), (_, c1, v1, n1) = previous, current
    # Pruned bppca components have no direction of their own: compare the supported span.
    keep = (v1 - floor) > PRUNE_FRACTION * (v1[0] - floor)
    if not np.array_equal(keep, (v0 - floor) > PRUNE_FRACTION * (v0[0] - floor)):
        return np.inf
    a, b = c0[keep].T, c1[keep].T
    sine = np.linalg.norm(b - a @ (a.T @ b), 2)
    rel = np.max(np.abs(v1[keep] - v0[keep]) / v0[keep])
    return max(float(sine), float(rel), abs(n1 - n0) / n0)
