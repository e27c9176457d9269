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

    def warp(self, gray):
        """The canonical ``(size, size)`` float32 image, bilinear, borders replicated."""
        m = np.array([[self.scale, 0.0, self.offset[0]], [0.0, self.scale, self.offset[1]]])
        return cv2.warpAffine(gray, m, (self.size, self.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def box_frame(box, size, margin):
    """The frame that maps a face box ``(x0, y0, x1, y1)`` onto a square of ``size - 2 margin`` px."""
    x0, y0, x1, y1 = (float(v) for v in box)
    side = max(x1 - x0, y1 - y0)
    if not side > 0:
        raise ValueError(f"box: expected x1 > x0 and y1 > y0, got {box}")
    scale = (size - 2 * margin) / side
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return Frame(scale, (size / 2 - scale * cx, size / 2 - scale * cy), size)


def to_gray(image):
    """A grey float32 image in [0, 1] from (H, W) or (H, W, 3) uint8 or float (documented conversion).

    Raises
    ------
    ValueError
        For an empty image, a wrong shape or dtype, or non-finite values.
    """
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise ValueError(f"image: expected (H, W) grey or (H, W, 3) RGB, got shape {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"image: too small ({image.shape[1]}x{image.shape[0]} px)")
    if image.dtype == np.uint8:
        gray = image.astype(np.float32) / 255.0
    elif image.dtype.kind == "f":
        if not np.all(np.isfinite(image)):
            raise ValueError("image: non-finite values")
        gray = image.astype(np.float32)
        if gray.max() > 1.0 + 1e-6 or gray.min() < -1e-6:
            raise ValueError("image: a float image must hold values in [0, 1]")
    else:
        raise ValueError(f"image: expected uint8 or float, got {image.dtype}")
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
