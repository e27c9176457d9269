"""The AAM's shape model: generalised Procrustes analysis, then PCA with the similarity folded in.

The training shapes are aligned to their mean by similarities (:func:`d3dmm.core.similarity.similarity_2d`,
iterated: the mean re-estimated, re-centred and re-scaled each round), the mean scaled to the
reference frame's size. What the alignment leaves is projected off the mean's orthonormalised
similarity basis (Matthews and Baker's four vectors), so the PCA modes are orthogonal to it and
a shape's similarity and deformation are two projections (:class:`d3dmm.aam.model.ShapeModel`).
"""

from __future__ import annotations

import numpy as np

from d3dmm.aam.model import ShapeModel
from d3dmm.core.similarity import similarity_2d

PROCRUSTES_ROUNDS = 10


def align(shape, target):
    """``shape`` (n, 2) moved onto ``target`` (n, 2) by their least-squares similarity."""
    s, rotation, t = similarity_2d(shape, target)
    return s * shape @ rotation.T + t


def procrustes(shapes, reference_size, rounds=PROCRUSTES_ROUNDS):
    """Generalised Procrustes analysis.

    Parameters
    ----------
    shapes : (N, n, 2) float
    reference_size : float
        The mean's landmark box's larger side, px.

    Returns
    -------
    mean : (n, 2) float
        Centred on the origin, its box's larger side ``reference_size``.
    aligned : (N, n, 2) float
        Each shape moved onto the mean.
    """
    shapes = np.asarray(shapes, dtype=float)
    mean = shapes[0] - shapes[0].mean(axis=0)
    for _ in range(rounds):
        aligned = np.array([align(s, mean) for s in shapes])
        new = aligned.mean(axis=0)
        new = align(new - new.mean(axis=0), mean)  # the mean keeps the orientation it had
        new -= new.mean(axis=0)
        new *= reference_size / np.max(new.max(axis=0) - new.min(axis=0))
        done = np.abs(new - mean).max() < 1e-6 * reference_size
        mean = new
        if done:
            break
    return mean, np.array([align(s, mean) for s in shapes])


def shape_model(shapes, reference_size, components):
    """The shape model of training shapes (N, n, 2): Procrustes, then PCA of what is left off
    the similarity basis, ``components`` modes at most (and fewer than the shapes)."""
    mean, aligned = procrustes(shapes, reference_size)
    empty = ShapeModel(mean, np.zeros((2 * len(mean), 0)), np.zeros(0))
    similarity = empty.similarity_basis
    residual = (aligned - mean).reshape(len(aligned), -1)
    residual -= (residual @ similarity) @ similarity.T
    k = int(min(components, len(aligned) - 1, residual.shape[1] - 4))
    _, singular, vt = np.linalg.svd(residual, full_matrices=False)
    basis = vt[:k].T
    # Orthonormal and orthogonal to the similarity basis to rounding, for projections to be exact.
    basis -= similarity @ (similarity.T @ basis)
    basis, _ = np.linalg.qr(basis)
    basis *= np.sign(np.sum(basis * vt[:k].T, axis=0))  # QR may flip a column's sign
    variances = singular[:k] ** 2 / max(len(aligned) - 1, 1)
    return ShapeModel(mean, basis, variances), aligned
