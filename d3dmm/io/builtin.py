"""The built-in default model: PCA of a procedural face population, cached.

Built deterministically from a seed (about 200 identities on one template), then
cached in the user's cache directory (``$D3DMM_CACHE_DIR``, else
``$XDG_CACHE_HOME/d3dmm``, else ``~/.cache/d3dmm``) so later runs load it.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from d3dmm.core import procedural
from d3dmm.core.model import MorphableModel
from d3dmm.core.similarity import aligned

GENERATOR_VERSION = 1
ALBEDO_COMPONENTS = 40


def cache_dir():
    """Path of the user's d3dmm cache directory (not created)."""
    if os.environ.get("D3DMM_CACHE_DIR"):
        return Path(os.environ["D3DMM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "d3dmm"


def identity_rng(seed, index, stream):
    """A generator for one procedural identity: independent per (seed, stream, index).

    ``stream`` separates uses: the model's population is stream 0, so data sets
    (other streams) never draw the exact faces the model was built from.
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(stream), int(index)]))


def _rigid_align(shapes, iterations=3):
    """Generalised Procrustes without scale: pose is not identity, so PCA must not see it."""
    shapes = np.array(shapes, dtype=float)
    for _ in range(iterations):
        reference = shapes.mean(axis=0)
        for i, shape in enumerate(shapes):
            shapes[i] = aligned(shape, reference)
    return shapes


def _pca(data, n_components):
    mean = data.mean(axis=0)
    _, s, vt = np.linalg.svd(data - mean, full_matrices=False)
    variances = s**2 / (len(data) - 1)
    keep = min(n_components, int(np.sum(variances > 1e-10 * variances[0])))
    return mean, vt[:keep].T.copy(), variances[:keep]


def build_builtin_model(seed=0, n_identities=200, spacing_mm=1.93, n_components=None):
    """Build the default model from a procedural population.

    Parameters
    ----------
    seed : int
    n_identities : int
        Population size; the model has at most ``n_identities - 1`` components.
    spacing_mm : float
        Template vertex spacing (1.93 mm: 5998 vertices).
    n_components : int, optional
        Shape components to keep (default all).

    Returns
    -------
    MorphableModel
    """
    if n_identities < 3:
        raise ValueError(f"n_identities: expected at least 3, got {n_identities}")
    template = procedural.make_template(spacing_mm)
    shapes, albedos = [], []
    for i in range(n_identities):
        params = procedural.draw_parameters(identity_rng(seed, i, stream=0))
        shapes.append(procedural.face_shape(template, params))
        albedos.append(procedural.face_albedo(template, params).reshape(-1))
    shapes = _rigid_align(shapes).reshape(n_identities, -1)
    mean, basis, variances = _pca(shapes, n_components or n_identities)
    a_mean, a_basis, a_var = _pca(np.array(albedos), ALBEDO_COMPONENTS)
    metadata = {
        "source": "builtin",
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "n_identities": n_identities,
        "spacing_mm": spacing_mm,
    }
    return MorphableModel(
        mean=mean.reshape(-1, 3),
        basis=basis,
        variances=variances,
        triangles=template.triangles,
        landmark_ids=template.landmark_ids,
        albedo_mean=a_mean.reshape(-1, 3),
        albedo_basis=a_basis,
        albedo_variances=a_var,
        metadata=metadata,
    )


def builtin_key(seed=0, n_identities=200, spacing_mm=1.93, n_components=None):
    """A short stable name for one built-in model's settings."""
    desc = json.dumps([GENERATOR_VERSION, seed, n_identities, spacing_mm, n_components])
    return hashlib.sha1(desc.encode()).hexdigest()[:12]


def builtin_model(seed=0, n_identities=200, spacing_mm=1.93, n_components=None, cache=True):
    """The built-in model, loaded from the cache or built (a few seconds) and cached."""
    from d3dmm.io.model_io import load_model_npz, save_model_npz

    path = cache_dir() / "models" / f"builtin-{builtin_key(seed, n_identities, spacing_mm, n_components)}.npz"
    if cache and path.is_file():
        try:
            return load_model_npz(path)
        except ValueError:
            pass  # a corrupt cache entry is rebuilt
    model = build_builtin_model(seed, n_identities, spacing_mm, n_components)
    if cache:
        save_model_npz(model, path)
    return model
