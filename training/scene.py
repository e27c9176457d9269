"""Image appearance: background clutter, lighting and sensor noise."""

from __future__ import annotations

import cv2
import numpy as np

from d3dmm.render.renderer import Light


def clutter(height, width, rng):
    """A cluttered background, ``(H, W, 3)`` float in [0, 1]: smooth colour noise and shapes."""
    coarse = rng.uniform(0.1, 0.9, (rng.integers(3, 8), rng.integers(3, 8), 3))
    image = cv2.resize(coarse.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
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
    return image


def random_light(rng):
    """A light from the front half-space, with random ambient share."""
    direction = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.6), -1.0])
    ambient = rng.uniform(0.2, 0.5)
    return Light(direction=tuple(direction / np.linalg.norm(direction)), ambient=ambient, diffuse=1.0 - ambient * 0.6)


def compose(rendering, background, rng, noise_grey=(1.0, 4.0)):
    """The rendered face over the background, slightly blurred, with sensor noise.

    Parameters
    ----------
    rendering : Rendering
        A shaded render.
    background : (H, W, 3) float in [0, 1]
    rng : numpy.random.Generator

    Returns
    -------
    (H, W, 3) uint8
    """
    image = background.astype(np.float32)
    if len(rendering.pixels):
        # Blend inside the face's bounding box only (plus the soft edge's reach).
        rows, cols = np.divmod(rendering.pixels, rendering.width)
        r0, r1 = max(rows.min() - 3, 0), min(rows.max() + 4, rendering.height)
        c0, c1 = max(cols.min() - 3, 0), min(cols.max() + 4, rendering.width)
        local = (rows - r0) * (c1 - c0) + (cols - c0)
        face = np.zeros(((r1 - r0) * (c1 - c0), 3), np.float32)
        face[local] = rendering.hit_colour
        mask = np.zeros((r1 - r0) * (c1 - c0), np.float32)
        mask[local] = 1.0
        soft = cv2.GaussianBlur(mask.reshape(r1 - r0, c1 - c0), (0, 0), 0.7)[..., None]
        box = image[r0:r1, c0:c1]
        image[r0:r1, c0:c1] = box + soft * (face.reshape(r1 - r0, c1 - c0, 3) - box)
    image = cv2.GaussianBlur(image, (0, 0), 0.6) * np.float32(255.0)
    # OpenCV's generator is several times faster than numpy's for a full image of
    # noise; seeding it from the sample's generator keeps the output deterministic.
    cv2.setRNGSeed(int(rng.integers(2**31)))
    noise = np.empty(image.shape, np.float32)
    cv2.randn(noise, 0.0, float(rng.uniform(*noise_grey)))
    image += noise
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
