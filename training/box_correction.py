"""Learning how a face detector's box relates to the box the landmark detector was trained on.

The fitter's own landmark detector starts from the box round the true landmarks; a face
detector's box is larger and sits higher (OpenCV's Haar box has its top edge about a
quarter of its height above the brows). On training renders where a face detector finds
the face, the landmark box is regressed on the detector's box: a shift of the centre in
units of the box size and a scale per axis (their means: the correction), with the
spread of what is left. The fitter file stores one correction per face detector
(:attr:`d3dmm.fit.fitter_meta.FitterMeta.box_corrections`), which :meth:`d3dmm.fit.fitter.Fitter.fit_faces` applies when
the landmarker is the fitter's own.
"""

from __future__ import annotations

import numpy as np

from d3dmm.fit.canonical import landmark_box
from d3dmm.fit.face_detector import FACE_DETECTORS, make_face_detector

MIN_MATCHED = 5  # renders with a detected face below which no correction is stored
SIZE_RANGE = (0.6, 2.0)  # a detection's width over the landmark box's, to count as the face
# Detectors too slow to run on a hundred renders at training time (seconds each on a CPU): their
# boxes go to the fitter's own landmarker uncorrected.
NOT_CORRECTED = ("dlib-cnn",)


def learn_box_corrections(samples, n_images=100, seed=0):
    """Per available face detector, its box-to-landmark-box correction on renders.

    Parameters
    ----------
    samples : list of TrainingImage
        Images with their true landmarks.
    n_images : int
        Renders tried (a seeded choice: detection costs 10-50 ms a render).
    seed : int

    Returns
    -------
    dict
        Detector name to ``{"shift": [dx, dy], "scale": [sx, sy], "spread": [4 floats],
        "matched": int, "tried": int}``; a detector not installed, or matching fewer than
        ``MIN_MATCHED`` renders, is left out.
    """
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(samples), min(n_images, len(samples)), replace=False)
    out = {}
    for name in FACE_DETECTORS:
        if name in NOT_CORRECTED:
            continue
        try:
            detector = make_face_detector(name)
        except ValueError:
            continue  # not installed
        if getattr(detector, "confident", None) is not None:
            detector.confident = None  # its CNN check only drops false faces, which matching drops here
        rows = []
        for i in pick:
            truth = landmark_box(samples[i].landmarks)
            box = _matching(detector.detect(samples[i].image), truth)
            if box is not None:
                rows.append(relation(box, truth))
        if len(rows) >= MIN_MATCHED:
            rows = np.array(rows)
            mean = rows.mean(axis=0)
            out[name] = {"shift": mean[:2].tolist(), "scale": mean[2:].tolist(), "spread": rows.std(axis=0).tolist(),
                         "matched": len(rows), "tried": len(pick)}
    return out


def relation(box, truth):
    """(4,) float: the true box's centre shift (in units of ``box``'s width and height) and its size ratios."""
    (x0, y0, x1, y1), (t0, u0, t1, u1) = box, truth
    w, h = x1 - x0, y1 - y0
    return [((t0 + t1) - (x0 + x1)) / 2 / w, ((u0 + u1) - (y0 + y1)) / 2 / h, (t1 - t0) / w, (u1 - u0) / h]


def _matching(faces, truth):
    """The detected box whose centre lies in the true box and whose width is within
    ``SIZE_RANGE`` of its width (not a box round an eye), nearest its centre; None if none."""
    t0, u0, t1, u1 = truth
    best, best_d = None, np.inf
    for face in faces:
        x0, y0, x1, y1 = face.box
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        ratio = (x1 - x0) / max(t1 - t0, 1e-6)
        if t0 <= cx <= t1 and u0 <= cy <= u1 and SIZE_RANGE[0] <= ratio <= SIZE_RANGE[1]:
            d = np.hypot(cx - (t0 + t1) / 2, cy - (u0 + u1) / 2)
            if d < best_d:
                best, best_d = face.box, d
    return best
