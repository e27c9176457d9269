"""The face's outline: where people put the iBUG jaw points.

An annotator clicks the 17 jaw points on the visible outline of the face, which slides over
the surface as the head turns; no fixed vertex stays on it. For each jaw landmark but the
chin, :func:`contour_candidates` lists the model's vertices on that side of the face at the
landmark's height (on the mean shape: a horizontal strip from the middle of the cheek out
to the mesh's edge), and :func:`outline_vertices` picks, for a shape under a rotation, the
candidate farthest out in the image along the face's own horizontal axis: the occluding
contour where the cheek turns away, or the edge of the mesh where the face ends. eos's
contour fitting chooses among such candidates too (its ``ModelContour``), by the projection
nearest each image point.
"""

from __future__ import annotations

import weakref

import numpy as np

from d3dmm.core.landmarks import JAW

CHIN = 8
CONTOUR = tuple(i for i in JAW if i != CHIN)


_CACHE = weakref.WeakKeyDictionary()  # model -> its default candidates


def contour_candidates(model, band_mm=None):
    """Candidate outline vertices per jaw landmark the model defines (all but the chin).

    Parameters
    ----------
    model : MorphableModel
    band_mm : float, optional
        Half-height of each strip, mm; default 0.75 times the mean's median edge length.

    Returns
    -------
    dict of int -> (c,) int
        iBUG index to vertex indices (the landmark's own vertex included). With the default
        band, computed once per model (fits and training call this for every start).
    """
    if band_mm is None and model in _CACHE:
        return _CACHE[model]
    default = band_mm is None
    mean = model.mean
    if band_mm is None:
        tri = model.triangles
        edges = np.linalg.norm(mean[tri[:, 0]] - mean[tri[:, 1]], axis=1)
        band_mm = 0.75 * float(np.median(edges))
    out = {}
    for i in CONTOUR:
        vid = int(model.landmark_ids[i])
        if vid < 0:
            continue
        p = mean[vid]
        side = 1.0 if p[0] >= 0 else -1.0
        strip = (np.abs(mean[:, 1] - p[1]) <= band_mm) & (mean[:, 0] * side >= 0.5 * abs(p[0]))
        out[i] = np.union1d(np.flatnonzero(strip), [vid])
    if default:
        _CACHE[model] = out
    return out


def outline_vertices(candidates, vertices, rotation):
    """The candidate of each jaw landmark that lies on the outline under ``rotation``.

    Parameters
    ----------
    candidates : dict of int -> (c,) int
        From :func:`contour_candidates` (or indices into ``vertices`` alike).
    vertices : (n, 3) float, mm, model frame
        The shape.
    rotation : (3, 3) float

    Returns
    -------
    dict of int -> int
        iBUG index to vertex index.
    """
    rotation = np.asarray(rotation)
    axis = rotation[:2, 0] / max(np.linalg.norm(rotation[:2, 0]), 1e-12)
    out = {}
    for i, cand in candidates.items():
        pts = vertices[cand]
        # A strip lies wholly on its side of the face (at least half the landmark's |x| out).
        side = np.sign(pts[:, 0].mean())
        out[i] = int(cand[np.argmax(side * ((pts @ rotation.T)[:, :2] @ axis))])
    return out
