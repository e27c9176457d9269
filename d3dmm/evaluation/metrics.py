"""Depth-image metrics shared by registration benchmarks and the evaluation protocol."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from d3dmm.render.renderer import MeshRenderer


def region_masks(vertices, triangles, regions, shape, pixels_per_mm):
    """Pixel masks of a surface's regions, from its render.

    Parameters
    ----------
    vertices : (n, 3) float, camera-frame mm
    triangles : (m, 3) int
    regions : dict of str to (n,) bool
        Per-vertex labels; a pixel belongs to a region when most of its triangle's
        vertices do.
    shape : (H, W)
    pixels_per_mm : float

    Returns
    -------
    dict of str to (H, W) bool
        Also ``"surface"``: every pixel the surface covers.
    """
    r = MeshRenderer(vertices, triangles).render(shape[0], shape[1], pixels_per_mm, shade=False)
    tri = np.asarray(triangles)[r.hit_triangles]
    out = {"surface": r.mask}
    for name, labels in regions.items():
        flat = np.zeros(shape[0] * shape[1], dtype=bool)
        flat[r.pixels] = np.asarray(labels)[tri].sum(axis=1) >= 2
        out[name] = flat.reshape(shape)
    return out


def fitted_depth(vertices, triangles, shape, pixels_per_mm, needed=None):
    """A fitted surface's depth where it covers, and the nearest covered depth elsewhere.

    Taking the nearest covered value outside the surface means a surface that is too
    small gains nothing from the pixels it misses.

    Parameters
    ----------
    vertices : (n, 3) float, mm, camera frame
    triangles : (m, 3) int
    shape : (H, W)
    pixels_per_mm : float
    needed : (H, W) bool, optional
        The pixels whose value the caller uses. The nearest-covered search then runs
        only in the box round them and the covered pixels, which holds every such
        pixel's nearest covered one, so their values are the same; pixels outside the
        box are NaN. A face's box is a fifth of the image: a scorer's fill costs a fifth.

    Returns
    -------
    depth : (H, W) float, mm
    covered : (H, W) bool
    """
    r = MeshRenderer(vertices, triangles).render(shape[0], shape[1], pixels_per_mm, shade=False)
    covered = r.mask
    depth = r.depth
    if not covered.any():
        raise ValueError("fitted surface: it covers no pixel of the image")
    if needed is None:
        _, (rows, cols) = ndimage.distance_transform_edt(~covered, return_indices=True)
        return depth[rows, cols], covered
    ys, xs = np.nonzero(covered | needed)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    _, (rows, cols) = ndimage.distance_transform_edt(~covered[box], return_indices=True)
    out = np.full(covered.shape, np.nan)
    out[box] = depth[box][rows, cols]
    return out, covered


def outline_band(mask, width_px):
    """(H, W) bool: pixels of ``mask`` within ``width_px`` of its outline."""
    return mask & ~ndimage.binary_erosion(mask, iterations=width_px, border_value=0)


def rmse(a, b, mask):
    """Root mean square of ``a - b`` over ``mask`` (NaN where the mask is empty)."""
    d = (a - b)[mask]
    return float(np.sqrt(np.mean(d**2))) if d.size else float("nan")
