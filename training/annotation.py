"""Landmarks as people annotate them: ``[data] landmarks = "annotated"``.

An annotator of the iBUG 68-point markup (300-W) clicks what is seen, not where a model's
vertex is, and where a 3DMM's landmark vertex and the annotation part is where landmark
fitting goes wrong ("especially those on the eyebrow, nose and contour", the paper):

- the jaw points on the face's visible outline at this pose (:mod:`d3dmm.core.contour`), the two
  halves spaced evenly along it from the ends to the chin, as annotators space them;
- the brow points on the eyebrow's upper edge, found in the face's own albedo (the darkest
  band along the face's vertical through the landmark), which varies with the person, not
  with the shape;
- the upper nose bridge on the ridge as seen: per point, the surface point nearest the
  camera across the nose at its height, and 28 and 29 evenly between 27 and the tip;

then the annotator's own error, in outer-eye-corner distances of this face: a systematic
offset per point (one annotator's habit: drawn once per data set and kept for every image,
in the face's frame) and a random jitter per point and image.
"""

from __future__ import annotations

import weakref

import numpy as np

from d3dmm.core.contour import CHIN, contour_candidates, outline_vertices
from d3dmm.core.landmarks import BROWS, NOSE_BRIDGE, NOSE_TIP, OUTER_EYE_CORNERS

ANNOTATOR_STREAM = 4
# How far above (and below) a brow landmark its edge is looked for, mm on the mean shape.
BROW_REACH_MM = (12.0, 6.0)
# Half-width of the strip across the nose in which the ridge is looked for, mm.
RIDGE_HALF_WIDTH_MM = 10.0

_STRIPS = weakref.WeakKeyDictionary()  # model -> (brow strips, ridge strips)


def annotator_offsets(seed, spread):
    """One annotator's systematic offsets, ``(68, 2)`` in outer-eye-corner distances.

    Deterministic in the data set's ``seed``; ``spread`` is their standard deviation per axis.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), ANNOTATOR_STREAM]))
    return rng.normal(0.0, spread, (68, 2))


def _strips(model):
    """Per brow landmark a vertical strip of vertices ordered upward, and for the top of the
    nose bridge and the tip a horizontal strip across the nose (indices into the model's vertices)."""
    if model in _STRIPS:
        return _STRIPS[model]
    mean, tri = model.mean, model.triangles
    band = 0.75 * float(np.median(np.linalg.norm(mean[tri[:, 0]] - mean[tri[:, 1]], axis=1)))
    brows, ridge = {}, {}
    for i in BROWS:
        v = int(model.landmark_ids[i])
        if v < 0:
            continue
        p = mean[v]
        # The model frame's y points down the face: "up" is -y.
        strip = np.flatnonzero((np.abs(mean[:, 0] - p[0]) <= band) & (mean[:, 1] >= p[1] - BROW_REACH_MM[0])
                               & (mean[:, 1] <= p[1] + BROW_REACH_MM[1]))
        brows[i] = strip[np.argsort(mean[strip, 1])]  # uppermost first
    for i in (NOSE_BRIDGE[0], NOSE_TIP):  # 28 and 29 are spaced between these two
        v = int(model.landmark_ids[i])
        if v < 0:
            continue
        p = mean[v]
        ridge[i] = np.union1d(np.flatnonzero((np.abs(mean[:, 1] - p[1]) <= band)
                                            & (np.abs(mean[:, 0] - p[0]) <= RIDGE_HALF_WIDTH_MM)), [v])
    _STRIPS[model] = (brows, ridge)
    return brows, ridge


def brow_edge_vertices(model, albedo):
    """Per brow landmark, the vertex on the eyebrow's upper edge in ``albedo`` (n, 3).

    Along the landmark's strip, the brow is where the luminance falls below halfway between
    the strip's skin (its median) and its darkest vertex; the edge is the brow's uppermost
    vertex. A strip without a clear brow (darkest above 90% of the skin) keeps the landmark's
    own vertex.

    Returns
    -------
    dict of int -> int
    """
    brows, _ = _strips(model)
    luminance = np.asarray(albedo, dtype=float) @ np.array([0.299, 0.587, 0.114])
    out = {}
    for i, strip in brows.items():
        lum = luminance[strip]
        skin, dark = float(np.median(lum)), float(lum.min())
        if dark > 0.9 * skin:
            out[i] = int(model.landmark_ids[i])
            continue
        out[i] = int(strip[np.flatnonzero(lum < 0.5 * (skin + dark))[0]])
    return out


def ridge_vertices(model, vertices, rotation):
    """For the top of the nose bridge and the tip, the vertex across the nose nearest the
    camera under ``rotation``.

    Returns
    -------
    dict of int -> int
    """
    _, ridge = _strips(model)
    depth_axis = np.asarray(rotation)[2]  # camera z of a model point: its distance from the camera
    return {i: int(strip[np.argmin(vertices[strip] @ depth_axis)]) for i, strip in ridge.items()}


def _respace(points):
    """``points`` (m, 2) moved to even spacing along their own polyline, the ends kept."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        return points
    even = np.linspace(0.0, arc[-1], len(points))
    return np.column_stack([np.interp(even, arc, points[:, 0]), np.interp(even, arc, points[:, 1])])


def annotate(model, vertices, albedo, pose, landmarks_vertices, offsets, jitter, rng):
    """Landmarks as a person annotates them.

    Parameters
    ----------
    model : MorphableModel
    vertices : (n, 3) float, mm, model frame
        The face shown.
    albedo : (n, 3) float in [0, 1]
        Its albedo (where the eyebrows are).
    pose : WeakPerspectivePose
    landmarks_vertices : (68, 2) float, px
        The model's landmark vertices projected (NaN where the model defines none).
    offsets : (68, 2) float
        The annotator's systematic offsets (:func:`annotator_offsets`), outer-eye-corner distances.
    jitter : float
        The random error's standard deviation per axis, outer-eye-corner distances.
    rng : numpy.random.Generator

    Returns
    -------
    (68, 2) float, px; NaN where the model defines no landmark
    """
    out = landmarks_vertices.copy()
    moved = dict(outline_vertices(contour_candidates(model), vertices, pose.rotation))
    moved.update(brow_edge_vertices(model, albedo))
    moved.update(ridge_vertices(model, vertices, pose.rotation))
    for i, v in moved.items():
        out[i] = pose.project(vertices[[v]])[0]
    for half in (np.arange(0, CHIN + 1), np.arange(CHIN, 17)):
        if np.isfinite(out[half]).all():
            out[half] = _respace(out[half])
    bridge = np.array(NOSE_BRIDGE)
    if np.isfinite(out[bridge]).all():
        out[bridge] = np.linspace(out[NOSE_BRIDGE[0]], out[NOSE_TIP], len(bridge))
    eyes = out[list(OUTER_EYE_CORNERS)]
    iod = float(np.linalg.norm(eyes[0] - eyes[1])) if np.isfinite(eyes).all() else pose.scale * 90.0
    # The systematic offsets are the annotator's in the face's frame: they turn with its roll.
    axis = pose.rotation[:2, 0] / max(np.linalg.norm(pose.rotation[:2, 0]), 1e-12)
    frame = np.array([[axis[0], -axis[1]], [axis[1], axis[0]]])
    return out + iod * (offsets @ frame.T) + rng.normal(0.0, jitter * iod, out.shape)
