"""iBUG ``.pts`` landmark files (1-based pixel coordinates on disk, 0-based in memory)."""

from __future__ import annotations

import numpy as np

from d3dmm.io.fileio import write_text


def read_pts(path, allow_nan=False):
    """Read a ``.pts`` file.

    Parameters
    ----------
    allow_nan : bool
        Accept ``nan nan`` point lines (d3dmm writes them for landmarks a model does not
        define, so a 68-point file keeps its indices).

    Returns
    -------
    (n, 2) float, pixels (x, y), pixel centres at integers (0-based)
    """
    try:
        lines = [line.strip() for line in open(path, encoding="utf-8").read().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a readable .pts file ({exc})") from exc
    header = {}
    i = 0
    while i < len(lines) and lines[i] != "{":
        key, _, value = lines[i].partition(":")
        header[key.strip()] = value.strip()
        i += 1
    if "n_points" not in header:
        raise ValueError(f"{path}: missing header field 'n_points'")
    try:
        n = int(header["n_points"])
    except ValueError:
        raise ValueError(f"{path}: header field 'n_points' is {header['n_points']!r}, expected an integer") from None
    if i == len(lines) or "}" not in lines:
        raise ValueError(f"{path}: missing '{{' ... '}}' around the points")
    end = lines.index("}")
    body = lines[i + 1 : end]
    if len(body) != n:
        raise ValueError(f"{path}: n_points is {n} but {len(body)} point lines follow")
    try:
        pts = np.array([[float(t) for t in line.split()] for line in body])
    except ValueError as exc:
        raise ValueError(f"{path}: a point line is not two numbers ({exc})") from None
    if pts.shape != (n, 2):
        raise ValueError(f"{path}: each point line must hold two numbers")
    bad = ~np.isfinite(pts)
    if np.isinf(pts).any() or (bad.any() and not allow_nan) or (bad.any(axis=1) != bad.all(axis=1)).any():
        raise ValueError(f"{path}: non-finite point coordinates")
    return pts - 1.0


def write_pts(path, points, allow_nan=False):
    """Write ``points`` (n, 2) (0-based pixels) as a ``.pts`` file, atomically.

    A NaN point (undefined landmark) has no standard ``.pts`` encoding: it is refused,
    or with ``allow_nan`` written as ``nan nan`` (read back by ``read_pts(allow_nan=True)``).
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points: expected shape (n, 2), got {points.shape}")
    nan = np.isnan(points)
    if np.isinf(points).any() or (nan.any() and not allow_nan) or (nan.any(axis=1) != nan.all(axis=1)).any():
        raise ValueError("points: NaN or infinite values cannot be written to .pts; drop undefined landmarks first")
    # repr round-trips exactly; float32 coordinates stay exact through the 1-based shift.
    body = "\n".join(f"{x + 1!r} {y + 1!r}" for x, y in points.tolist())
    write_text(path, f"version: 1\nn_points: {len(points)}\n{{\n{body}\n}}\n")
