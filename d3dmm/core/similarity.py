"""The one similarity (or rigid) alignment of corresponding 3D points.

Umeyama's weighted least squares: the rotation by scipy's ``Rotation.align_vectors``
(Kabsch, never a reflection), the scale in closed form from it. Every alignment of
point sets in the project (Procrustes of the built-in model's population, the synthetic
faces, the registration's model fits, the rigid ICP) goes through :func:`similarity`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def similarity(source, target, weights=None, allow_scale=True):
    """The similarity ``(s, R, t)`` with ``target ~ s R source + t``, weighted least squares.

    Parameters
    ----------
    source, target : (m, 3) float
        Corresponding points, m >= 3.
    weights : (m,) float, optional
        Non-negative, not all zero.
    allow_scale : bool
        Else ``s = 1`` (a rigid motion).

    Returns
    -------
    s : float
    R : (3, 3) float
        A proper rotation.
    t : (3,) float
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or len(source) < 3:
        raise ValueError(f"similarity: expected two (m, 3) point sets with m >= 3, got {source.shape} and {target.shape}")
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    cs, ct = source - mu_s, target - mu_t
    rotation = Rotation.align_vectors(ct, cs, weights=w)[0].as_matrix()
    scale = 1.0
    if allow_scale:
        scale = float(w @ np.sum(ct * (cs @ rotation.T), axis=1) / (w @ np.sum(cs**2, axis=1)))
    return scale, rotation, mu_t - scale * rotation @ mu_s


def aligned(source, target, weights=None, allow_scale=False):
    """``source`` (m, 3) moved onto ``target`` by :func:`similarity` (rigidly by default)."""
    s, r, t = similarity(source, target, weights, allow_scale)
    return s * np.asarray(source, dtype=float) @ r.T + t
