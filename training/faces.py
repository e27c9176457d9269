"""Test identities: faces near, but not inside, a model's span.

With the built-in model, faces come from the procedural generator the model was
built from, under seeds the model never saw; with any other model they are drawn
from its prior. Either way fine detail that PCA cannot express (a band-limited
relief along the normals) is added, so the best model fit loses some detail, as in
the paper's Figure 4.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from d3dmm.core import procedural
from d3dmm.io.builtin import identity_rng
from d3dmm.core.landmarks import BROWS, EYES, MOUTH, NOSTRILS
from d3dmm.core.mesh import vertex_normals
from d3dmm.core.similarity import aligned

IDENTITY_STREAM = 1
ALBEDO_DETAIL_STREAM = 5
DETAIL_FREQUENCIES = 48
DETAIL_WAVELENGTH_MM = (6.0, 20.0)
# Albedo detail: blotches and freckles finer than the albedo model's components.
ALBEDO_DETAIL_WAVELENGTH_MM = (3.0, 12.0)
# Eyebrow hair off the population's: height (mm) and thickness (relative) spread.
BROW_SHIFT_MM = 1.5
BROW_WIDTH_SPREAD = 0.2


@dataclass(frozen=True, eq=False)
class Identity:
    """One test face.

    Attributes
    ----------
    vertices : (n, 3) float, millimetres, model frame (rigidly aligned to the mean)
    albedo : (n, 3) float in [0, 1]
    alpha : (k,) float, mm
        Least-squares model coefficients of the vertices (their best model fit).
    floor_rms_mm : float
        RMS distance of the vertices from that fit.
    """

    vertices: np.ndarray
    albedo: np.ndarray
    alpha: np.ndarray
    floor_rms_mm: float


def detail_relief(points, rng, rms_mm, wavelength_mm=DETAIL_WAVELENGTH_MM):
    """A band-limited random relief over ``points`` (n, 3) (x, y used), RMS ``rms_mm``; ``(n,)`` mm."""
    if rms_mm <= 0:
        return np.zeros(len(points))
    wavelength = rng.uniform(*wavelength_mm, DETAIL_FREQUENCIES)
    theta = rng.uniform(0, 2 * np.pi, DETAIL_FREQUENCIES)
    k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    relief = np.cos(points[:, :2] @ k.T + rng.uniform(0, 2 * np.pi, DETAIL_FREQUENCIES)).sum(axis=1)
    return relief * (rms_mm / max(relief.std(), 1e-12))


def landmark_albedo(model, rng):
    """An albedo for a model without one: skin with darker brows, eyes, nostrils and lips."""
    skin = np.array([0.78, 0.58, 0.47]) + rng.normal() * np.array([0.07, 0.06, 0.05])
    albedo = np.tile(skin, (model.n_vertices, 1))
    for group, radius, factor in ((BROWS, 5.0, 0.45), (EYES, 4.0, 0.5), (NOSTRILS, 3.0, 0.5), (MOUTH, 4.0, 0.75)):
        ids = model.landmark_ids[list(group)]
        near = model.vertices_near(model.mean[ids[ids >= 0]], radius)
        albedo[near] *= factor
    return np.clip(albedo, 0, 1)


@functools.lru_cache(maxsize=2)
def _template(spacing_mm):
    # Making a template takes about 50 ms; every chunk of a data set needs the same one.
    return procedural.make_template(spacing_mm)


class IdentitySource:
    """Makes the test identities of one data set.

    Parameters
    ----------
    model : MorphableModel
    seed : int
        The data set's seed.
    detail_mm : float
        RMS of the out-of-span detail.
    albedo_detail : float
        Relative RMS of an albedo texture finer than the albedo model, and (built-in model)
        the scale of each person's eyebrow placement off the population's; 0: neither.
    """

    def __init__(self, model, seed, detail_mm, albedo_detail=0.0):
        self.model = model
        self.seed = seed
        self.detail_mm = detail_mm
        self.albedo_detail = albedo_detail
        self._template = None
        self._cache = {}

    @property
    def procedural(self):
        return self.model.metadata.get("source") == "builtin"

    def template(self):
        if self._template is None:
            self._template = _template(self.model.metadata["spacing_mm"])
            if len(self._template.uv) != self.model.n_vertices:
                raise ValueError("model: its metadata says built-in, but its vertex count differs from the template's")
        return self._template

    def identity(self, index):
        """The ``index``-th identity, deterministic in (seed, index)."""
        if index not in self._cache:
            # Consecutive samples share identities; keep the last few.
            if len(self._cache) >= 4:
                self._cache.pop(next(iter(self._cache)))
            self._cache[index] = self._make(index)
        return self._cache[index]

    def _make(self, index):
        rng = identity_rng(self.seed, index, stream=IDENTITY_STREAM)
        # Its own stream, so switching albedo detail on or off changes no other draw of the identity.
        look = identity_rng(self.seed, index, stream=ALBEDO_DETAIL_STREAM)
        model = self.model
        if self.procedural:
            params = procedural.draw_parameters(rng)
            shape = aligned(procedural.face_shape(self.template(), params), model.mean)
            if self.albedo_detail > 0:
                scale = self.albedo_detail / 0.04  # the spreads above are at the default detail
                params = {**params, "brow_shift": look.normal(0.0, BROW_SHIFT_MM * scale),
                          "brow_width": 3.5 * float(np.exp(look.normal(0.0, BROW_WIDTH_SPREAD * scale)))}
            albedo = procedural.face_albedo(self.template(), params)
        else:
            shape = model.instance(model.sample_alpha(rng))
            albedo = model.albedo(model.sample_beta(rng)) if model.albedo_mean is not None else landmark_albedo(model, rng)
        if self.albedo_detail > 0:
            texture = detail_relief(model.mean, look, self.albedo_detail, ALBEDO_DETAIL_WAVELENGTH_MM)
            albedo = np.clip(albedo * (1.0 + texture)[:, None], 0.0, 1.0)
        normals = vertex_normals(shape, model.triangles)
        shape = shape + detail_relief(model.mean, rng, self.detail_mm)[:, None] * normals
        alpha = model.project_shape(shape)
        floor = float(np.sqrt(np.mean(np.sum((shape - model.instance(alpha)) ** 2, axis=1))))
        return Identity(vertices=shape, albedo=albedo, alpha=alpha, floor_rms_mm=floor)
