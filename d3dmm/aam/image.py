"""Where an AAM meets an image: the fitting frame, its pyramid, the feature images, normalisation.

A fit works in a frame of its own: the image cropped round the shape and resized so that the
shape has the reference frame's scale (``rho`` image pixels per frame pixel, from the
similarity of the mean shape onto the shape), smoothed before it is shrunk, then a Gaussian
pyramid (level ``l``: ``2**l`` frame pixels a pixel; ``cv2.pyrDown``, so a point ``x`` of level
``l`` is ``x / 2`` at level ``l + 1``). Training samples its textures through the same frame
(from the true shape), so a fit sees the face at the scale the model learned it.

Features: ``grey`` (one channel; a sampled texture is normalised to zero mean and unit variance
over its pixels, Cootes et al.'s lighting normalisation) or ``igo`` (image gradient
orientations, Tzimiropoulos et al.: ``cos`` and ``sin`` of the gradient's angle, two channels,
not normalised).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from d3dmm.core.similarity import similarity_2d
from d3dmm.fit.canonical import to_gray

# The crop round a shape: its box widened by this fraction of its larger side on every side.
CROP_MARGIN = 0.6
IGO_SIGMA_PX = 1.0  # the smoothing before an orientation is taken (frame pixels of the level)


@dataclass(eq=False)
class FitFrame:
    """The frame a fit works in: image point ``x = origin + rho * u`` for frame point ``u``.

    Attributes
    ----------
    origin : (2,) float
    rho : float
        Image pixels per frame pixel.
    levels : list of (C, H, W) float32
        The feature images, finest (the frame's scale) first.
    size : (height, width)
        The image's size.
    """

    origin: np.ndarray
    rho: float
    levels: list
    size: tuple

    def to_frame(self, points):
        return (np.asarray(points, dtype=float) - self.origin) / self.rho

    def to_image(self, points):
        return np.asarray(points, dtype=float) * self.rho + self.origin


def fitting_frame(image, shape, reference_mean, n_levels, features, checked=False):
    """The fitting frame of ``image`` round ``shape`` (see the module docstring).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
    shape : (n, 2) float, image px
    reference_mean : (n, 2) float
        The mean shape at the reference frame's scale.
    n_levels : int
    features : {"grey", "igo"}
    checked : bool
        ``image`` already passed :func:`d3dmm.fit.canonical.check_image`.

    Returns
    -------
    FitFrame
    """
    height, width = image.shape[:2]
    rho = float(similarity_2d(reference_mean, shape)[0])
    lo, hi = shape.min(axis=0), shape.max(axis=0)
    margin = CROP_MARGIN * float(np.max(hi - lo))
    c0, r0 = (int(np.clip(np.floor(v - margin), 0, n - 1)) for v, n in zip(lo, (width, height)))
    c1, r1 = (int(np.clip(np.ceil(v + margin) + 1, 1, n)) for v, n in zip(hi, (width, height)))
    c1, r1 = max(c1, c0 + 2), max(r1, r0 + 2)
    crop = to_gray(image[r0:r1, c0:c1], checked=checked)
    if rho > 1.25:  # shrinking: smooth first so the frame does not alias
        crop = cv2.GaussianBlur(crop, (0, 0), 0.5 * np.sqrt(rho**2 - 1.0))
    size = (max(2, int(np.ceil((c1 - c0) / rho))), max(2, int(np.ceil((r1 - r0) / rho))))
    matrix = np.array([[rho, 0.0, 0.0], [0.0, rho, 0.0]])
    frame = cv2.warpAffine(crop, matrix, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REPLICATE)
    pyramid = [frame]
    for _ in range(1, n_levels):
        pyramid.append(cv2.pyrDown(pyramid[-1]) if min(pyramid[-1].shape) >= 4 else pyramid[-1][::2, ::2].copy())
    return FitFrame(np.array([c0, r0], dtype=float), rho, [feature_image(p, features) for p in pyramid],
                    (height, width))


def feature_image(gray, features):
    """The feature channels ``(C, H, W)`` float32 of a grey image (H, W) in [0, 1]."""
    gray = np.asarray(gray, dtype=np.float32)
    if features == "grey":
        return gray[None].copy()
    if features == "igo":
        smooth = cv2.GaussianBlur(gray, (0, 0), IGO_SIGMA_PX)
        gy, gx = np.gradient(smooth)
        angle = np.arctan2(gy, gx)
        return np.stack([np.cos(angle), np.sin(angle)]).astype(np.float32)
    raise ValueError(f"AAM features: expected one of grey, igo, got {features!r}")


def image_gradients(channels):
    """(C, 2, H, W) float32: d/dx and d/dy of each channel (central differences)."""
    out = np.empty((channels.shape[0], 2) + channels.shape[1:], dtype=np.float32)
    for c, image in enumerate(channels):
        gy, gx = np.gradient(image)
        out[c, 0], out[c, 1] = gx, gy
    return out


def normalise(texture, features):
    """A sampled texture ``(C, P)`` as the model's vector ``(C P,)``, and its spread.

    ``grey``: zero mean and unit variance over the pixels (the spread returned is the standard
    deviation divided out, at least 1e-6); ``igo``: as it is (spread 1).
    """
    flat = np.asarray(texture, dtype=float).reshape(-1)
    if features != "grey":
        return flat, 1.0
    centred = flat - flat.mean()
    spread = max(float(np.sqrt(centred @ centred / len(centred))), 1e-6)
    return centred / spread, spread
