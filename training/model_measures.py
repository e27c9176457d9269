"""The standard measures of a shape model (Styner et al. 2003), and the holes they are tested with.

- compactness: the fraction of the total variance the first M components explain;
- generalisation: how well the model reconstructs faces it was not built from, fitted on
  their observed vertices only and scored on all of them against the true shape;
- specificity: how far random faces of the model lie from the nearest training face.

A shape model here is anything with ``mean_``, ``components_``, ``explained_variance_``,
``noise_variance_`` and ``reconstruct(x, mask, n_components)`` (:class:`d3dmm.optim.ppca.PPCA`).
Distances are per-vertex Euclidean distances in mm, averaged over the vertices, then over
the faces.
"""

from __future__ import annotations

import numpy as np


def patch_mask(vertices, fraction, rng, n_patches=(1, 4)):
    """Contiguous holes: the ``fraction`` of vertices nearest to a few random centres.

    Each centre gets its own reach (a random scale of its distances), so the patches
    differ in size; together they cover exactly ``round(fraction * n)`` vertices.

    Parameters
    ----------
    vertices : (n, 3) float, mm
        The surface the patches grow on (a mean shape).
    fraction : float in [0, 1)
    rng : numpy.random.Generator
    n_patches : (int, int)
        The number of patches is drawn uniformly from this inclusive range.

    Returns
    -------
    (n,) bool
        True where observed (outside every patch).
    """
    n = len(vertices)
    k = int(rng.integers(n_patches[0], n_patches[1] + 1))
    centres = vertices[rng.choice(n, size=k, replace=False)]
    reach = rng.uniform(0.5, 1.5, size=k)
    scaled = np.min(np.linalg.norm(vertices[:, None, :] - centres[None], axis=2) / reach, axis=1)
    observed = np.ones(n, dtype=bool)
    observed[np.argsort(scaled, kind="stable")[: int(round(fraction * n))]] = False
    return observed


def vertex_distance(a, b):
    """Mean per-vertex Euclidean distance (mm) between shapes ``a`` and ``b`` (..., 3n)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    diff = (a - b).reshape(*a.shape[:-1], -1, 3)
    return np.linalg.norm(diff, axis=-1).mean(axis=-1)


def compactness(model, n_components):
    """Fraction of the model's total variance in its first ``n_components`` components.

    The total is the trace of the fitted covariance: the components' variances beyond the
    noise, plus the noise variance on every one of the ``d`` entries.
    """
    var = np.asarray(model.explained_variance_, dtype=float)
    noise = float(model.noise_variance_)
    d = np.asarray(model.mean_).size
    signal = var - noise
    total = signal.sum() + d * noise
    return float((signal[:n_components].sum() + n_components * noise) / total)


def generalisation(model, truth, observed, n_components, inputs=None):
    """Mean distance (mm) of the reconstructions of unseen faces from their true shapes.

    Parameters
    ----------
    model : fitted PPCA
    truth : (m, 3n) float, mm
        The faces' true shapes, in the model's frame.
    observed : (m, n) bool
        Vertices the reconstruction may use (the rest are reconstructed blind).
    n_components : int
    inputs : (m, 3n) float, optional
        What the reconstruction sees at the observed vertices (registered templates, say);
        default the truth.

    Returns
    -------
    float
    """
    inputs = truth if inputs is None else inputs
    shapes = model.reconstruct(np.asarray(inputs, dtype=float), observed, n_components=n_components)
    return float(vertex_distance(shapes, truth).mean())


def specificity(model, training, n_components, n_samples, rng):
    """Mean distance (mm) of random model faces from their nearest training face.

    Parameters
    ----------
    model : fitted PPCA
    training : (t, 3n) float, mm
        The training faces (complete, true shapes).
    n_components : int
    n_samples : int
    rng : numpy.random.Generator

    Returns
    -------
    float
    """
    var = np.asarray(model.explained_variance_[:n_components]) - model.noise_variance_
    coef = rng.standard_normal((n_samples, n_components)) * np.sqrt(np.maximum(var, 0.0))
    samples = model.mean_ + coef @ model.components_[:n_components]
    training = np.asarray(training, dtype=float)
    nearest = [vertex_distance(training, s).min() for s in samples]
    return float(np.mean(nearest))
