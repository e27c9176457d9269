"""How a scan's landmarks enter registration's 3D fits, by the convention they follow.

Two conventions (``[data] landmarks`` of a data set, ``landmark_convention`` in a sample):

- ``vertices``: each landmark is its model vertex seen in the image (synthetic renders of
  old); lifted through the depth image it is that vertex's 3D position, to the scan's noise.
- ``annotated``: landmarks as people click them (the iBUG markup). The jaw but the chin lies
  on the face's visible outline, which slides over the surface as the head turns, and is
  spaced along it by eye: each jaw point is held to the template's outline in the image,
  across the outline only (a point-to-line term), its depth left free. Every other point is
  held to its vertex, weighed by how far annotations of that point fall from it
  (:data:`ANNOTATED_SPREAD_MM`), with Huber's robust weights, so one badly placed point cannot
  pull the template along the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d3dmm.core.contour import CHIN, CONTOUR, contour_candidates, outline_vertices
from d3dmm.core.landmarks import BROWS, EYES, MOUTH, NOSE_BRIDGE, NOSTRILS, check_landmarks
from d3dmm.io.sample import LANDMARK_CONVENTIONS as CONVENTIONS
from d3dmm.optim.gauss_newton import huber_weights

from .lift import lift_landmarks

MIN_LANDMARKS = 4

# RMS distance (mm) of an annotated point from its model vertex by group, and for the jaw from
# the template's outline in the image: measured on 40 synthetic annotated samples (the default
# annotator: a 0.02 outer-eye-corner-distance systematic offset per point and 0.015 jitter;
# ``training.annotation``) against their true vertices. Real annotations (300-W) differ by
# annotator; these values only set the points' relative weights.
ANNOTATED_SPREAD_MM = {"outline": 3.0, "chin": 3.8, "brows": 4.3, "bridge": 3.9, "nose_tip": 3.3, "nostrils": 3.0,
                       "eyes": 3.3, "mouth": 3.5}
# Lifted vertex landmarks are off by the scan's noise and the lift's interpolation only.
VERTEX_SPREAD_MM = 1.0
# Huber's threshold on a point's residual over its spread: past it a point counts linearly.
HUBER = 1.5

_GROUPS = {"chin": (8,), "brows": BROWS, "bridge": NOSE_BRIDGE[:3], "nose_tip": (NOSE_BRIDGE[3],),
           "nostrils": NOSTRILS, "eyes": EYES, "mouth": MOUTH}


def annotated_spread_mm():
    """(68,) float: :data:`ANNOTATED_SPREAD_MM` per iBUG point (the jaw but the chin: ``outline``)."""
    out = np.full(68, ANNOTATED_SPREAD_MM["outline"])
    for group, ids in _GROUPS.items():
        out[list(ids)] = ANNOTATED_SPREAD_MM[group]
    return out


def check_convention(convention, where="convention"):
    """``convention`` if it is one of :data:`CONVENTIONS`, else a ``ValueError`` naming them."""
    if convention not in CONVENTIONS:
        raise ValueError(f"{where}: expected one of {', '.join(map(repr, CONVENTIONS))} (which convention the "
                         f"landmarks follow: their model vertices seen, or as people annotate them), got {convention!r}")
    return convention


@dataclass(eq=False)
class LandmarkTerms:
    """A scan's landmarks as terms of registration's 3D fits.

    Attributes
    ----------
    convention : str
    ids : (m,) int
        Model vertices of the points held to their vertex.
    targets : (m, 3) float, camera-frame mm
        Those points lifted through the depth image.
    spread : (m,) float, mm
        Their expected distance from their vertex.
    outline : dict of int -> (2,) float, camera-frame mm
        Jaw points held to the template's outline (annotated convention), by iBUG index.
    candidates : dict of int -> (c,) int
        Outline candidate vertices per jaw point (:func:`d3dmm.core.contour.contour_candidates`).
    """

    convention: str
    ids: np.ndarray
    targets: np.ndarray
    spread: np.ndarray
    outline: dict
    candidates: dict

    @classmethod
    def from_scan(cls, model, points, landmarks, pixels_per_mm, convention):
        """The terms of ``landmarks`` (68, 2) px on the scan ``points`` (H, W, 3) mm.

        Raises ``ValueError`` when fewer than :data:`MIN_LANDMARKS` can be used.
        """
        check_convention(convention)
        landmarks = check_landmarks(landmarks, infinite="infinite values")
        annotated = convention == "annotated"
        use = model.landmark_ids >= 0
        outline, candidates = {}, {}
        if annotated:
            candidates = {i: c for i, c in contour_candidates(model).items() if np.isfinite(landmarks[i]).all()}
            outline = {i: landmarks[i] / pixels_per_mm for i in candidates}
            use[list(CONTOUR)] = False
        lifted = lift_landmarks(points, landmarks)
        keep = np.isfinite(lifted[:, 0]) & use
        if keep.sum() + len(outline) < MIN_LANDMARKS or keep.sum() < 3:
            raise ValueError(
                f"landmarks: only {int(keep.sum())} usable (defined by the model, finite, and on valid depth)"
                f"{f' and {len(outline)} on the outline' if annotated else ''}; need at least {MIN_LANDMARKS}, "
                "3 of them on valid depth")
        spread = annotated_spread_mm() if annotated else np.full(68, VERTEX_SPREAD_MM)
        return cls(convention, model.landmark_ids[keep], lifted[keep], spread[keep], outline, candidates)

    @classmethod
    def from_curvature(cls, model, found):
        """The terms of :func:`registration.curvature.find_landmarks`' points, held to their vertices."""
        from .curvature import SPREAD_MM

        index = sorted(found.points)
        return cls("curvature", model.landmark_ids[index], np.array([found.points[i] for i in index]),
                   np.array([SPREAD_MM[i] for i in index]), {}, {})

    def agreeing(self, model, fit, limit_mm):
        """These terms without the points farther than ``limit_mm`` from the template ``fit`` places.

        A vertex-held point is measured to its vertex in 3D, an outline point across the
        template's outline in the image. Returns ``(terms, dropped)``; ``dropped`` lists iBUG indices.
        """
        far = np.linalg.norm(fit.vertices(model, self.ids) - self.targets, axis=1) > limit_mm
        dropped = [int(np.flatnonzero(model.landmark_ids == v)[0]) for v in self.ids[far]]
        outline = dict(self.outline)
        if outline:
            o_ids, _, o_normals = self.outline_rows(model, fit)
            xy = fit.vertices(model, o_ids)[:, :2]
            for (i, p), q, n in zip(list(outline.items()), xy, o_normals):
                if abs(np.dot(n[:2], p - q)) > limit_mm:  # across the outline, as the term measures
                    dropped.append(i)
                    del outline[i]
        kept = LandmarkTerms(self.convention, self.ids[~far], self.targets[~far], self.spread[~far], outline,
                             {i: c for i, c in self.candidates.items() if i in outline})
        return kept, sorted(dropped)

    def __add__(self, other):
        """Both sets of terms (the vertex-held points of ``other`` joined to these)."""
        return LandmarkTerms(self.convention, np.concatenate([self.ids, other.ids]),
                             np.concatenate([self.targets, other.targets]), np.concatenate([self.spread, other.spread]),
                             {**self.outline, **other.outline}, {**self.candidates, **other.candidates})

    def __len__(self):
        return len(self.ids) + len(self.outline)

    def rows(self, model, fit, weight, fade=1.0):
        """The landmark rows of a 3D fit around the current ``fit``.

        Parameters
        ----------
        model : MorphableModel
        fit : ModelFit or None
            The current template placement (None: the vertex-held points only, unweighted by
            their residuals, as a first placement).
        weight : float
            A 1 mm-spread point's weight relative to one scan match.
        fade : float
            A factor on the weight of the points less certain than lifted vertices (annotated,
            outline, curvature): registration lowers it to 0 once the scan holds the template;
            exact vertex landmarks keep their weight (without them the template drifts).

        Returns
        -------
        ids : (r,) int
        targets : (r, 3) float, camera-frame mm
        weights : (r,) float
        normals : (r, 3) float
            Zero for isotropic rows; the outline's normal in the image plane for outline rows.
        tangent : (r,) float
            1 for isotropic rows, 0 for outline rows (point to line, depth free).
        """
        w = weight**2 / self.spread**2 * np.where(self.spread > VERTEX_SPREAD_MM, fade**2, 1.0)
        ids, targets = self.ids, self.targets
        normals = np.zeros((len(ids), 3))
        tangent = np.ones(len(ids))
        if fit is None:
            return ids, targets, w, normals, tangent
        residual = np.linalg.norm(self._posed(model, fit, "held", ids) - targets, axis=1)
        w = w * huber_weights(residual / self.spread, HUBER)
        if not self.outline:
            return ids, targets, w, normals, tangent
        o_ids, o_targets, o_normals = self.outline_rows(model, fit)
        o_w = (weight * fade) ** 2 / ANNOTATED_SPREAD_MM["outline"] ** 2 * np.ones(len(o_ids))
        return (np.concatenate([ids, o_ids]), np.concatenate([targets, o_targets]), np.concatenate([w, o_w]),
                np.concatenate([normals, o_normals]), np.concatenate([tangent, np.zeros(len(o_ids))]))

    def _submodel(self, model, key, vertex_ids):
        """The model at ``vertex_ids``, kept: every fit of a registration asks for the same rows."""
        cache = self.__dict__.setdefault("_submodels", {})
        if key not in cache:
            cache[key] = model.submodel(vertex_ids)
        return cache[key]

    def _posed(self, model, fit, key, vertex_ids):
        """``fit.vertices(model, vertex_ids)`` through the kept submodel."""
        shape = self._submodel(model, key, vertex_ids).shape(fit.alpha)
        return fit.scale * shape @ fit.rotation.T + fit.translation

    def outline_rows(self, model, fit):
        """Each jaw point against the template's outline under ``fit``: ``(ids, targets, normals)``.

        The outline is the polyline through each strip's outline vertex (ordered along the
        jaw); a point takes the outline vertex nearest it in the image and the polyline's
        normal there, so it may lie anywhere along the outline, as annotators space them.
        """
        # The model-frame shape at the candidates only (outline_vertices reads no other row).
        union = np.unique(np.concatenate(list(self.candidates.values())))
        shape = np.zeros((model.n_vertices, 3))
        shape[union] = self._submodel(model, "outline", union).shape(fit.alpha)
        picked = outline_vertices(self.candidates, shape, fit.rotation)
        # Along the jaw, through the chin's vertex where the model defines it.
        chin = [int(model.landmark_ids[CHIN])] if model.landmark_ids[CHIN] >= 0 else []
        chain = np.array([picked[i] for i in sorted(picked) if i < CHIN] + chin
                         + [picked[i] for i in sorted(picked) if i > CHIN], dtype=int)
        xy = fit.vertices(model, chain)[:, :2]
        tangents = np.gradient(xy, axis=0) if len(xy) > 1 else np.array([[0.0, 1.0]])
        tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
        ids, targets, normals = [], [], []
        for i, p in self.outline.items():
            j = int(np.argmin(np.linalg.norm(xy - p, axis=1)))
            ids.append(chain[j])
            targets.append([p[0], p[1], 0.0])
            normals.append([-tangents[j, 1], tangents[j, 0], 0.0])
        return np.array(ids, dtype=int), np.array(targets, dtype=float), np.array(normals, dtype=float)
