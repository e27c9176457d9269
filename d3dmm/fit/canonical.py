"""Canonical image frames: a similarity that brings a face to a fixed size before features."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Frame:
    """Image to canonical coordinates: ``x_c = scale * x + offset``.

    Attributes
    ----------
    scale : float
    offset : (2,) float, canonical px
    size : int
        The canonical image is ``size x size`` pixels.
    """

    scale: float
    offset: tuple
    size: int

    def to_canonical(self, points):
        return np.asarray(points, dtype=float) * self.scale + np.asarray(self.offset)

    def to_image(self, points):
        return (np.asarray(points, dtype=float) - np.asarray(self.offset)) / self.scale

    def warp(self, image):
        """The canonical ``(size, size)`` grey float32 image in [0, 1], bilinear, borders replicated.

        Only the part of ``image`` (grey or RGB, uint8 or float in [0, 1]) under the
        canonical square is converted (RGB to grey with the ITU-R 601 weights), so the
        cost does not grow with the image.
        """
        h, w = image.shape[:2]
        (x0, y0), (x1, y1) = self.to_image([[0.0, 0.0], [self.size, self.size]])
        c0, r0 = min(max(int(np.floor(x0)) - 2, 0), w - 1), min(max(int(np.floor(y0)) - 2, 0), h - 1)
        c1, r1 = max(min(int(np.ceil(x1)) + 3, w), c0 + 1), max(min(int(np.ceil(y1)) + 3, h), r0 + 1)
        crop = image[r0:r1, c0:c1]
        if crop.ndim == 3:
            crop = crop[..., 0] if crop.shape[2] == 1 else crop[..., :3]
        if crop.ndim == 3:
            # uint8 stays uint8 through the grey conversion and the warp (OpenCV's fast paths).
            crop = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2GRAY)
        m = np.array([[self.scale, 0.0, self.offset[0] + self.scale * c0],
                      [0.0, self.scale, self.offset[1] + self.scale * r0]])
        src = np.ascontiguousarray(crop if crop.dtype == np.uint8 else crop.astype(np.float32))
        out = cv2.warpAffine(src, m, (self.size, self.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.astype(np.float32) * np.float32(1.0 / 255.0) if out.dtype == np.uint8 else out


def box_frame(box, size, margin):
    """The frame that maps a face box ``(x0, y0, x1, y1)`` onto a square of ``size - 2 margin`` px."""
    x0, y0, x1, y1 = (float(v) for v in box)
    side = max(x1 - x0, y1 - y0)
    if not side > 0:
        raise ValueError(f"box: expected x1 > x0 and y1 > y0, got {box}")
    scale = (size - 2 * margin) / side
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return Frame(scale, (size / 2 - scale * cx, size / 2 - scale * cy), size)


def check_image(image):
    """Check an image for fitting: (H, W) grey or (H, W, 3) RGB, uint8 or float in [0, 1].

    Grey and colour images of any size are accepted; colour is averaged to grey and
    uint8 divided by 255 where the face is resampled (:meth:`Frame.warp`).

    Returns
    -------
    numpy.ndarray
        The image, unchanged.

    Raises
    ------
    ValueError
        For an empty or tiny image, a wrong shape or dtype, or float values that are
        non-finite or outside [0, 1].
    """
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        alpha = " (drop the alpha channel)" if image.ndim == 3 and image.shape[2] == 4 else ""
        raise ValueError(f"image: expected (H, W) grey or (H, W, 3) RGB{alpha}, got shape {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"image: too small ({image.shape[1]}x{image.shape[0]} px)")
    if image.dtype == np.uint8:
        return image
    if image.dtype.kind != "f" or image.itemsize < 4:  # OpenCV resamples no float16
        raise ValueError(f"image: expected uint8, float32 or float64, got {image.dtype}")
    if not np.all(np.isfinite(image)):
        raise ValueError("image: non-finite values")
    if image.max() > 1.0 + 1e-6 or image.min() < -1e-6:
        raise ValueError("image: a float image must hold values in [0, 1]")
    return image


def to_gray(image, checked=False):
    """A grey float32 image in [0, 1] from (H, W) or (H, W, 3) uint8 or float (see :func:`check_image`).

    ``checked``: the image already passed :func:`check_image`, which is then not run again.
    """
    if not checked:
        image = check_image(image)
    gray = image.astype(np.float32)
    if image.dtype == np.uint8:
        gray *= np.float32(1.0 / 255.0)
    if gray.ndim == 3:
        gray = gray[..., :3].mean(axis=2) if gray.shape[2] >= 3 else gray[..., 0]
    return np.ascontiguousarray(gray)


def landmark_box(landmarks):
    """The bounding box ``(x0, y0, x1, y1)`` of the finite landmarks."""
    lm = np.asarray(landmarks, dtype=float)
    lm = lm[np.isfinite(lm).all(axis=1)]
    if len(lm) < 2:
        raise ValueError("landmarks: fewer than 2 finite points to make a box from")
    return (*lm.min(axis=0), *lm.max(axis=0))
