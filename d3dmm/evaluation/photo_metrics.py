"""Measures of fits to photographs against 2D landmarks (``benchmarks/bench_photos.py``).

Distances are in outer-eye-corner distances (iBUG points 36 and 45) of the reference points.
"""

from __future__ import annotations

import numpy as np

JAW_LEFT = np.arange(0, 9)  # the image's left half of the jaw outline, top to chin
JAW_RIGHT = np.arange(8, 17)  # the right half, chin to top
NOSE_TIP, CHIN = 30, 8
MOUTH_CORNERS = (48, 54)


def nme(points, reference):
    """Mean distance of ``points`` (68, 2) px to ``reference`` (68, 2) px, over the points both
    give (finite), in the reference's outer-eye-corner distances."""
    points, reference = np.asarray(points, float), np.asarray(reference, float)
    ok = np.isfinite(points).all(axis=1) & np.isfinite(reference).all(axis=1)
    return float(np.linalg.norm(points[ok] - reference[ok], axis=1).mean() / np.linalg.norm(reference[36] - reference[45]))


def _polyline_x(points, y):
    """x where the polyline ``points`` (k, 2) first crosses row ``y``; its nearer end's x if it does not."""
    for a, b in zip(points[:-1], points[1:]):
        if (a[1] - y) * (b[1] - y) <= 0 and a[1] != b[1]:
            return float(a[0] + (y - a[1]) / (b[1] - a[1]) * (b[0] - a[0]))
    return float(points[np.argmin(np.abs(points[:, 1] - y)), 0])


def mesh_spill(mask, landmarks, origin=(0, 0)):
    """How far a fitted mesh's image footprint reaches beyond the face's outline.

    The largest of: at the nose tip's row (point 30) and at the mouth's (the mean of the corners'
    rows, 48 and 54), how far the footprint reaches left of the left jaw outline (points 0-8) and
    right of the right one (8-16), and how far below the chin point (8) it reaches anywhere.
    Negative when the footprint stays inside on every side.

    Parameters
    ----------
    mask : (h, w) bool
        The mesh's footprint (pixels it covers).
    landmarks : (68, 2) float, px
        The outline to hold it to (a landmarker's points).
    origin : (x0, y0)
        The image pixel of ``mask``'s top-left pixel.

    Returns
    -------
    float
        Outer-eye-corner distances of ``landmarks``.
    """
    mask = np.asarray(mask, bool)
    lm = np.asarray(landmarks, float) - np.asarray(origin, float)
    iod = np.linalg.norm(lm[36] - lm[45])
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return -np.inf
    reach = [(rows[-1] - lm[CHIN, 1]) / iod]
    for y in (lm[NOSE_TIP, 1], lm[list(MOUTH_CORNERS), 1].mean()):
        r = int(round(y))
        if not 0 <= r < mask.shape[0]:
            continue
        cols = np.flatnonzero(mask[r])
        if len(cols):
            reach.append((_polyline_x(lm[JAW_LEFT], y) - cols[0]) / iod)
            reach.append((cols[-1] - _polyline_x(lm[JAW_RIGHT], y)) / iod)
    return float(max(reach))


def box_iou(a, b):
    """Intersection over union of two boxes (x0, y0, x1, y1)."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def match_boxes(found, truth, iou=0.4):
    """Which labelled boxes ``truth`` a detector's boxes ``found`` find, one detection to one face
    (greedy by IoU), and how many detections find none.

    Returns
    -------
    hit : (len(truth),) bool
    false : int
    """
    pairs = sorted(((box_iou(f, t), i, j) for i, f in enumerate(found) for j, t in enumerate(truth)), reverse=True)
    hit, used = np.zeros(len(truth), bool), set()
    for value, i, j in pairs:
        if value < iou:
            break
        if i not in used and not hit[j]:
            used.add(i)
            hit[j] = True
    return hit, len(found) - len(used)
