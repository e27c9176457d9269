"""Image appearance: background clutter, lighting and sensor noise."""

from __future__ import annotations

import cv2
import numpy as np

from d3dmm.render import Light


def clutter(height, width, rng):
    """A cluttered background, ``(H, W, 3)`` float in [0, 1]: smooth colour noise and shapes."""
    coarse = rng.uniform(0.1, 0.9, (rng.integers(3, 8), rng.integers(3, 8), 3))
    image = cv2.resize(coarse.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(rng.integers(4, 14)):
        colour = tuple(float(c) for c in rng.uniform(0.0, 1.0, 3))
        kind = rng.integers(3)
        p = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        if kind == 0:
            q = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.rectangle(image, p, q, colour, -1)
        elif kind == 1:
            cv2.circle(image, p, int(rng.integers(5, max(6, height // 5))), colour, -1)
        else:
            q = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(image, p, q, colour, int(rng.integers(1, 8)))
    return np.clip(cv2.GaussianBlur(image, (0, 0), 1.5), 0, 1)


def random_light(rng):
    """A light from the front half-space, with random ambient share."""
    direction = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.6), -1.0])
    ambient = rng.uniform(0.2, 0.5)
    return Light(direction=tuple(direction / np.linalg.norm(direction)), ambient=ambient, diffuse=1.0 - ambient * 0.6)


def compose(face, mask, background, rng, noise_grey=(1.0, 4.0)):
    """The face over the background, slightly blurred, with sensor noise; ``(H, W, 3)`` uint8."""
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 0.7)[..., None]
    image = soft * face.astype(np.float32) + (1 - soft) * background.astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 0.6)
    noise = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(rng.uniform(*noise_grey))
    image = image * np.float32(255.0) + noise
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
