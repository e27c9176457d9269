"""The AAM's appearance model: one function behind ``d3dmm aam --appearance``.

:func:`fit_appearance` takes the shape-free textures of the training images and returns the
mean and orthonormal modes. ``pca`` is principal component analysis; pixels a texture does not
have (off its image: ``mask`` False) take the mean of the textures that have them first.
``ppca`` and ``bppca`` are probabilistic and variational Bayesian PCA with those pixels
marginalised instead (:class:`d3dmm.optim.ppca.PPCA`, issue 24).
"""

from __future__ import annotations

import numpy as np

METHODS = ("pca", "ppca", "bppca")  # implemented
PLANNED = ()  # known names, not yet implemented
# EM settings of ppca/bppca: textures need no tighter fit than this.
EM_MAX_ITER, EM_TOL = 200, 1e-4


def check_method(method):
    """Refuse an appearance method that is not implemented, naming the option."""
    if method in METHODS:
        return method
    if method in PLANNED:
        raise ValueError(f"--appearance {method}: probabilistic PCA of the appearance is not implemented yet "
                         f"(known: {', '.join(METHODS)})")
    raise ValueError(f"--appearance: unknown {method!r} (known: {', '.join(METHODS)})")


def fit_appearance(pixels, mask=None, method="pca", components=40):
    """The appearance model of training textures.

    Parameters
    ----------
    pixels : (n, p) float
        One texture a row (the model's feature vector: normalised grey levels, or orientations).
    mask : (n, p) bool or None
        Which values each texture has (None: all).
    method : str
        ``pca``, ``ppca`` or ``bppca`` (see the module docstring; without a mask all three are PCA,
        fitted by ``pca``).
    components : int
        Modes kept, at most (and at most ``n - 1``).

    Returns
    -------
    mean : (p,) float
    basis : (p, m) float, orthonormal columns
    variances : (m,) float, descending
    """
    check_method(method)
    x = np.asarray(pixels, dtype=float)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"appearance: expected (n, p) textures with n >= 2, got shape {x.shape}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != x.shape:
            raise ValueError(f"appearance: mask shape {mask.shape} differs from the textures' {x.shape}")
        counts = mask.sum(axis=0)
        if np.any(counts == 0):
            raise ValueError(f"appearance: {int(np.sum(counts == 0))} pixels are missing from every texture")
        if method != "pca":
            from d3dmm.optim.ppca import PPCA

            fit = PPCA(int(min(components, len(x) - 1)), method=method, max_iter=EM_MAX_ITER, tol=EM_TOL).fit(x, mask)
            return fit.mean_, fit.components_.T.copy(), fit.explained_variance_
        column_mean = np.where(mask, x, 0.0).sum(axis=0) / counts
        x = np.where(mask, x, column_mean)
    mean = x.mean(axis=0)
    _, singular, vt = np.linalg.svd(x - mean, full_matrices=False)
    m = int(min(components, len(x) - 1))
    return mean, vt[:m].T.copy(), singular[:m] ** 2 / (len(x) - 1)
