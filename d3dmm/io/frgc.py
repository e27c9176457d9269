"""FRGC range files (``.abs`` / ``.abs.gz``) and their paired colour images.

An ``.abs`` file is a header (``R rows``, ``C columns``, ``pixels (flag X Y Z):``)
then four rows of R*C values: the validity flags, X, Y and Z (mm); -999999 marks an
invalid pixel. FRGC's frame has y up and z toward the scanner; the sample's camera
frame is ``(X, -Y, -Z)``: x right, y down, z into the scene.
"""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import numpy as np

from d3dmm.io.fileio import atomic_path
from d3dmm.core.landmarks import N_LANDMARKS, check_landmarks
from d3dmm.io.sample import Sample

INVALID = -999999.0


def _open_text(path, mode):
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, mode + "t", encoding="ascii")
    return open(path, mode, encoding="ascii")


def read_abs(path):
    """Read an FRGC range file.

    Returns
    -------
    flags : (R, C) bool
        Valid pixels.
    xyz : (R, C, 3) float, millimetres, FRGC frame; NaN where invalid
    """
    try:
        with _open_text(path, "r") as fh:
            text = fh.read()
    except (OSError, EOFError, UnicodeDecodeError, gzip.BadGzipFile) as exc:
        raise ValueError(f"{path}: not a readable .abs file ({exc})") from exc
    lines = text.split("\n", 3)
    if len(lines) < 4:
        raise ValueError(f"{path}: truncated header (expected 'R rows', 'C columns', 'pixels (flag X Y Z):')")
    rows = re.fullmatch(r"\s*(\d+)\s+rows\s*", lines[0])
    cols = re.fullmatch(r"\s*(\d+)\s+columns\s*", lines[1])
    if rows is None:
        raise ValueError(f"{path}: header line 1 is {lines[0]!r}, expected 'R rows'")
    if cols is None:
        raise ValueError(f"{path}: header line 2 is {lines[1]!r}, expected 'C columns'")
    if not lines[2].strip().startswith("pixels"):
        raise ValueError(f"{path}: header line 3 is {lines[2]!r}, expected 'pixels (flag X Y Z):'")
    r, c = int(rows.group(1)), int(cols.group(1))
    if r == 0 or c == 0:
        raise ValueError(f"{path}: header gives an empty {r}x{c} image")
    try:
        values = np.array(lines[3].split(), dtype=float)
    except ValueError as exc:
        raise ValueError(f"{path}: pixel data holds a value that is not a number ({exc})") from None
    if values.size != 4 * r * c:
        raise ValueError(f"{path}: expected {4 * r * c} values (flag, X, Y, Z for {r}x{c} pixels), found {values.size}")
    values = values.reshape(4, r, c)
    flags = values[0] != 0
    xyz = np.moveaxis(values[1:], 0, -1)
    invalid = ~flags | np.any(xyz == INVALID, axis=-1)
    if not np.all(np.isfinite(xyz[~invalid])):
        raise ValueError(f"{path}: non-finite coordinates at valid pixels")
    xyz = xyz.copy()
    xyz[invalid] = np.nan
    return ~invalid, xyz


def write_abs(path, flags, xyz):
    """Write an FRGC range file (gzip-compressed when ``path`` ends in ``.gz``), atomically.

    Parameters
    ----------
    flags : (R, C) bool
    xyz : (R, C, 3) float, millimetres, FRGC frame; ignored where ``flags`` is False
    """
    flags = np.asarray(flags, dtype=bool)
    xyz = np.where(flags[..., None], np.asarray(xyz, dtype=float), INVALID)
    r, c = flags.shape

    def row(a):
        return " ".join(repr(v) for v in a.reshape(-1).tolist())

    with atomic_path(path) as tmp:
        with _open_text_path(tmp, Path(path).suffix == ".gz") as fh:
            fh.write(f"{r} rows\n{c} columns\npixels (flag X Y Z):\n")
            fh.write(" ".join("1" if f else "0" for f in flags.reshape(-1)) + "\n")
            for k in range(3):
                fh.write(row(xyz[..., k]) + "\n")


def _open_text_path(path, compressed):
    return gzip.open(path, "wt", encoding="ascii") if compressed else open(path, "w", encoding="ascii")


def frgc_to_camera(xyz):
    """FRGC frame (y up, z toward the scanner) to the camera frame (y down, z into the scene)."""
    return xyz * np.array([1.0, -1.0, -1.0])


def estimate_pixels_per_mm(points):
    """Median pixel spacing of horizontally adjacent valid points, as px/mm."""
    dx = np.abs(np.diff(points[..., 0], axis=1))
    dx = dx[np.isfinite(dx) & (dx > 0)]
    if dx.size == 0:
        raise ValueError("points: no two horizontally adjacent valid pixels to estimate the resolution from")
    return float(1.0 / np.median(dx))


def identity_from_name(path):
    """FRGC file names start with the subject id: ``02463d452.abs`` is subject ``02463``."""
    match = re.match(r"(\d+)d\d+", Path(path).name)
    return match.group(1) if match else Path(path).name.split(".")[0]


def read_frgc_sample(abs_path, image_path, landmarks=None, identity=None):
    """Read an FRGC range file and its colour image into a :class:`Sample`.

    Parameters
    ----------
    abs_path : str or Path
    image_path : str or Path
        The colour image of the same size (any format OpenCV reads).
    landmarks : (68, 2) float or str or Path, optional
        Pixel landmarks or a ``.pts`` file of 68 points; NaN when omitted.
    identity : str, optional
        Defaults to the subject id in the file name.
    """
    import cv2

    valid, xyz = read_abs(abs_path)
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{image_path}: not a readable image")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.shape[:2] != valid.shape:
        raise ValueError(f"{image_path}: image is {image.shape[1]}x{image.shape[0]}, the range file {abs_path} is "
                         f"{valid.shape[1]}x{valid.shape[0]}; FRGC pairs must match pixel for pixel")
    if not valid.any():
        raise ValueError(f"{abs_path}: no valid pixel")
    points = frgc_to_camera(xyz).astype(np.float32)
    lm = np.full((N_LANDMARKS, 2), np.nan, dtype=np.float32)
    if landmarks is not None:
        if isinstance(landmarks, (str, Path)):
            from d3dmm.io.pts import read_pts

            src = str(landmarks)
            landmarks = read_pts(landmarks)
        else:
            src = "landmarks"
        lm[:] = check_landmarks(landmarks, src, wrong_shape="expected 68 landmarks, got shape")
    sample = Sample(
        image=image, points=points, landmarks=lm, landmarks_visible=np.isfinite(lm[:, 0]),
        identity=identity or identity_from_name(abs_path), pixels_per_mm=estimate_pixels_per_mm(points),
        meta={"source": "frgc", "abs": str(abs_path), "image": str(image_path)},
    )
    sample.validate(str(abs_path))
    return sample
