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
from dataclasses import dataclass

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


@dataclass(frozen=True, eq=False)
class CandidateTable:
    """Outline candidates as one padded table, so that every jaw point is picked at once.

    Attributes
    ----------
    landmarks : (J,) int
        iBUG indices, in the candidates' order.
    index : (J, c) int
        Candidate rows per landmark, padded with the landmark's first candidate.
    valid : (J, c) bool
        Where ``index`` is a candidate rather than padding.
    side : (J,) float, optional
        Each strip's side of the face (+1 image right of a frontal face, -1 left); None: found
        from the vertices at each pick.
    """

    landmarks: np.ndarray
    index: np.ndarray
    valid: np.ndarray
    side: np.ndarray | None = None

    @classmethod
    def of(cls, candidates, vertices=None):
        """The table of a ``{iBUG index: (c,) int}`` mapping (:func:`contour_candidates`); with
        ``vertices`` (the mean shape's rows it indexes), its strips' sides once."""
        keys = list(candidates)
        width = max((len(candidates[i]) for i in keys), default=1)
        index = np.zeros((len(keys), width), dtype=np.int64)
        valid = np.zeros((len(keys), width), dtype=bool)
        for row, i in enumerate(keys):
            c = np.asarray(candidates[i], dtype=np.int64)
            index[row], valid[row, : len(c)] = c[0], True
            index[row, : len(c)] = c
        table = cls(np.asarray(keys, dtype=np.int64), index, valid)
        if vertices is None:
            return table
        return cls(table.landmarks, index, valid, table._sides(np.asarray(vertices, dtype=float)))

    def _sides(self, vertices):
        # A strip lies wholly on its side of the face (at least half the landmark's |x| out).
        return np.sign(np.sum(vertices[self.index, 0] * self.valid, axis=1))

    def pick(self, vertices, rotation):
        """(J,) int: the row of ``vertices`` each landmark takes under ``rotation`` (see :func:`outline_vertices`)."""
        rotation = np.asarray(rotation)
        axis = rotation[:2, 0] / max(float(np.hypot(rotation[0, 0], rotation[1, 0])), 1e-12)
        # The image position along the face's horizontal axis, (R v)[:2] @ axis, of every vertex
        # once, then gathered per candidate (every fit's start calls this at each step).
        along = vertices @ (rotation[:2].T @ axis)
        side = self._sides(vertices) if self.side is None else self.side
        out = np.where(self.valid, side[:, None] * along[self.index], -np.inf)
        return self.index[self._rows, np.argmax(out, axis=1)]

    @property
    def _rows(self):
        return np.arange(len(self.index))


def outline_vertices(candidates, vertices, rotation):
    """The candidate of each jaw landmark that lies on the outline under ``rotation``.

    Parameters
    ----------
    candidates : dict of int -> (c,) int, or CandidateTable
        From :func:`contour_candidates` (or indices into ``vertices`` alike).
    vertices : (n, 3) float, mm, model frame
        The shape.
    rotation : (3, 3) float

    Returns
    -------
    dict of int -> int
        iBUG index to vertex index.
    """
    table = candidates if isinstance(candidates, CandidateTable) else CandidateTable.of(candidates)
    return dict(zip(table.landmarks.tolist(), table.pick(vertices, rotation).tolist()))
