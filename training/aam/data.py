"""The images and 68 landmarks an AAM is built from: a d3dmm data set, or a folder of images
with ``.pts`` files beside them (``NAME.png`` with ``NAME.pts``; other files are ignored)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .build import MIN_IMAGES, N_POINTS

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


def load_aam_images(data_dir, progress=False):
    """``(images, shapes (N, 68, 2), identities)`` of a data directory.

    A d3dmm data set (``manifest.json``): every sample's image and landmarks, identities from
    the manifest. Otherwise every image file with a ``.pts`` file of the same stem, each image
    its own identity.

    Raises
    ------
    ValueError
        Naming the directory or file: not a directory, fewer than ``MIN_IMAGES`` images with
        landmarks, a ``.pts`` file of another point count (or unreadable), landmarks a sample
        leaves undefined.
    """
    from tqdm import tqdm

    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"{data_dir}: not a directory (a d3dmm data set, or images with .pts files)")
    images, shapes, identities = [], [], []
    if (data_dir / "manifest.json").exists():
        from d3dmm.io.dataset import Dataset
        from d3dmm.io.sample import load_image_and_landmarks

        data = Dataset(data_dir)
        for entry in tqdm(data.entries, desc="AAM images", disable=not progress):
            path = data.sample_path(entry)
            image, landmarks, identity = load_image_and_landmarks(path)
            if not np.all(np.isfinite(landmarks)):
                missing = np.flatnonzero(~np.isfinite(landmarks).all(axis=1)).tolist()
                raise ValueError(f"{path}: landmarks {missing} are undefined; an AAM needs all {N_POINTS}")
            images.append(image)
            shapes.append(np.asarray(landmarks, dtype=float))
            identities.append(identity)
    else:
        from d3dmm.io.image_io import read_image
        from d3dmm.io.pts import read_pts

        files = sorted(p for p in data_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        for path in tqdm(files, desc="AAM images", disable=not progress):
            pts = path.with_suffix(".pts")
            if not pts.is_file():
                continue
            points = read_pts(pts)
            if points.shape != (N_POINTS, 2):
                raise ValueError(f"{pts}: {len(points)} points; an AAM needs the {N_POINTS} iBUG points")
            images.append(read_image(path))
            shapes.append(points)
            identities.append(path.stem)
    if len(images) < MIN_IMAGES:
        raise ValueError(f"{data_dir}: {len(images)} images with landmarks; an AAM needs at least {MIN_IMAGES}")
    return images, np.array(shapes), identities
