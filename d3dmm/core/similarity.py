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


def similarity_2d(source, target, weights=None, allow_scale=True):
    """The 2D similarity ``(s, R, t)`` with ``target ~ s R source + t``, weighted least squares.

    :func:`similarity` of the points lifted to the plane z = 0, whose rotation then turns about
    z. Where a mirror image would fit better (the lifted rotation turns the plane over, a
    reflection in 2D), the best proper rotation is taken in closed form instead: never a
    reflection.

    Parameters
    ----------
    source, target : (m, 2) float
        Corresponding points, m >= 3.
    weights : (m,) float, optional
    allow_scale : bool

    Returns
    -------
    s : float
    R : (2, 2) float
        A proper rotation.
    t : (2,) float
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 2 or len(source) < 3:
        raise ValueError(f"similarity_2d: expected two (m, 2) point sets with m >= 3, got {source.shape} and "
                         f"{target.shape}")
    lift = np.zeros((len(source), 1))
    s, rotation, t = similarity(np.hstack([source, lift]), np.hstack([target, lift]), weights, allow_scale)
    if rotation[2, 2] > 0:
        return s, rotation[:2, :2], t[:2]
    # A mirror image fits better: the best proper rotation, angle from the weighted cross terms.
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    cs, ct = source - mu_s, target - mu_t
    angle = np.arctan2(w @ (cs[:, 0] * ct[:, 1] - cs[:, 1] * ct[:, 0]), w @ np.sum(cs * ct, axis=1))
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    s = float(w @ np.sum(ct * (cs @ rotation.T), axis=1) / (w @ np.sum(cs**2, axis=1))) if allow_scale else 1.0
    return s, rotation, mu_t - s * rotation @ mu_s
