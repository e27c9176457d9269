"""Depth defects like a real scanner's.

Where each pixel lies on the face is read off the render (triangle id and
barycentrics) as a point of the model's mean shape, so the defect regions follow
the model's landmarks whatever model made the face: holes at the eyes and brows,
hair over the forehead, random missing blobs, dropout at grazing angles and at the
silhouette, then noise and a few spikes.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from d3dmm.core.landmarks import BROWS, LEFT_EYE, RIGHT_EYE
from d3dmm.render.renderer import interpolate

# Extra blobs are added until a "hard" sample loses at least this much of its face.
HARD_MIN_INVALID = 0.30
HARD_MAX_BLOBS = 40


def _centre(model, group):
    ids = model.landmark_ids[list(group)]
    ids = ids[ids >= 0]
    return model.mean[ids].mean(axis=0) if ids.size else None


def canonical_positions(model, rendering):
    """(p, 3) float: each hit pixel's point on the model's mean shape, mm, in ``rendering.pixels`` order."""
    return interpolate(rendering.hit_barycentrics, np.take(model.triangles, rendering.hit_triangles, axis=0), model.mean)


def _brow_polyline(model, per_segment=6):
    """Points along each brow's landmark polyline on the mean, (q, 3)."""
    out = []
    for brow in (BROWS[:5], BROWS[5:]):
        ids = model.landmark_ids[list(brow)]
        pts = model.mean[ids[ids >= 0]]
        if len(pts) == 1:
            out.append(pts)
        for a, b in zip(pts[:-1], pts[1:]):
            t = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
            out.append(a + t * (b - a))
        if len(pts) > 1:
            out.append(pts[-1:])
    return np.concatenate(out) if out else np.zeros((0, 3))


def defect_flags(model, rendering, rng, level="typical"):
    """Which hit pixels of the face a scanner would miss.

    Parameters
    ----------
    model : MorphableModel
    rendering : Rendering
        Of the true face in the sample's camera.
    rng : numpy.random.Generator
    level : {"none", "typical", "hard"}

    Returns
    -------
    (p,) bool
        True where the depth is dropped, in ``rendering.pixels`` order.
    """
    if level == "none":
        return np.zeros(len(rendering.pixels), dtype=bool)
    pos = canonical_positions(model, rendering)
    x, y = pos[:, 0], pos[:, 1]
    drop = np.zeros(len(pos), dtype=bool)
    for group in (RIGHT_EYE, LEFT_EYE):
        c = _centre(model, group)
        if c is not None and rng.random() < 0.85:
            s = rng.uniform(0.8, 1.25)
            drop |= ((x - c[0]) / (17 * s)) ** 2 + ((y - c[1]) / (8 * s)) ** 2 < 1
    brow = _brow_polyline(model)
    if len(brow) and rng.random() < 0.7:
        width = rng.uniform(3.0, 6.0)
        # Only pixels in the brows' bounding box can be near them.
        lo, hi = brow[:, :2].min(axis=0) - width, brow[:, :2].max(axis=0) + width
        box = np.flatnonzero((x > lo[0]) & (x < hi[0]) & (y > lo[1]) & (y < hi[1]))
        drop[box] |= cKDTree(brow[:, :2]).query(pos[box, :2], distance_upper_bound=width)[0] < width
    if len(brow) and rng.random() < 0.45:
        # Hair over the forehead, with a wavy edge.
        top = brow[:, 1].min() - rng.uniform(2.0, 20.0)
        drop |= y < top + 5.0 * np.sin(x / rng.uniform(10, 25) + rng.uniform(0, 2 * np.pi))
    for _ in range(rng.integers(0, 3)):
        drop |= _blob(x, y, rng, rng.uniform(8.0, 22.0))
    # Grazing angles: the surface turns away from the sensor.
    cos_limit = np.cos(np.deg2rad(rng.uniform(68.0, 80.0)))
    drop |= -rendering.hit_normals[:, 2] < cos_limit
    # Silhouette dropout: a band along the outline.
    band = int(rng.integers(1, 4))
    drop |= _outline_band(rendering, band)
    if level == "hard":
        n = 0
        while drop.sum() < HARD_MIN_INVALID * len(drop) and n < HARD_MAX_BLOBS:
            drop |= _blob(x, y, rng, rng.uniform(10.0, 22.0))
            n += 1
    return drop


def _outline_band(rendering, band):
    """(p,) bool: hit pixels within ``band`` px of the outline (erosion on the face's bounding box only)."""
    rows, cols = np.divmod(rendering.pixels, rendering.width)
    r0, c0 = rows.min(), cols.min()
    crop = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), dtype=bool)
    crop[rows - r0, cols - c0] = True
    inner = ndimage.binary_erosion(crop, iterations=band, border_value=0)
    return ~inner[rows - r0, cols - c0]


def _blob(x, y, rng, radius):
    """A missing patch with a ragged outline round a random face point (flat arrays)."""
    k = rng.integers(len(x))
    cx, cy = x[k], y[k]
    angle = np.arctan2(y - cy, x - cx)
    ragged = radius * (1 + 0.25 * np.sin(3 * angle + rng.uniform(0, 2 * np.pi)))
    return np.hypot(x - cx, y - cy) < ragged


def add_depth_noise(depth, rng, noise_mm=0.3, spike_fraction=5e-4):
    """Gaussian noise and a few spike outliers (10-40 mm) on valid depths.

    Parameters
    ----------
    depth : (q,) float, millimetres
        The valid pixels' depths.

    Returns
    -------
    (q,) float, millimetres
    """
    out = np.array(depth, dtype=float)
    if noise_mm > 0:
        out += rng.normal(0.0, noise_mm, len(out))
    n_spikes = rng.binomial(len(out), spike_fraction) if len(out) else 0
    if n_spikes:
        pick = rng.choice(len(out), n_spikes, replace=False)
        out[pick] += rng.choice([-1.0, 1.0], n_spikes) * rng.uniform(10.0, 40.0, n_spikes)
    return out
