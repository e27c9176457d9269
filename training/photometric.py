"""Photometric augmentation: renders made to look more like photographs' statistics.

Applied to a sample's canonical grey image (the cascade's input) with the sample's own
seed: gamma, contrast and brightness, blur, sensor noise, JPEG compression and a few
occluding blocks (hands, glasses, hair over the forehead). A render's shading is clean
and its texture smooth; photographs are not, and a cascade that has seen only renders
moves real faces' landmarks away from the truth.
"""

from __future__ import annotations

import cv2
import numpy as np


def augment(gray, rng):
    """A photometrically disturbed copy of a canonical grey image.

    Parameters
    ----------
    gray : (S, S) float32 in [0, 1]
    rng : numpy.random.Generator

    Returns
    -------
    (S, S) float32 in [0, 1]
    """
    out = np.clip(np.asarray(gray, dtype=np.float32), 0, 1)
    out = out ** np.float32(np.exp(rng.uniform(np.log(0.6), np.log(1.6))))  # gamma
    out = (out - 0.5) * np.float32(rng.uniform(0.7, 1.3)) + 0.5 + np.float32(rng.uniform(-0.15, 0.15))
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.3, 1.5)))
    out = out + rng.normal(0, rng.uniform(0, 0.03), out.shape).astype(np.float32)
    size = out.shape[0]
    for _ in range(rng.integers(0, 3)):  # occluders: a block of flat or noisy grey
        w, h = (rng.uniform(0.1, 0.35, 2) * size).astype(int)
        x, y = rng.integers(0, size - w), rng.integers(0, size - h)
        out[y : y + h, x : x + w] = rng.uniform(0, 1) + rng.normal(0, 0.05, (h, w))
    if rng.random() < 0.5:
        quality = int(rng.integers(30, 90))
        ok, code = cv2.imencode(".jpg", np.clip(out * 255, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
        out = cv2.imdecode(code, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
    return np.clip(out, 0, 1).astype(np.float32)
