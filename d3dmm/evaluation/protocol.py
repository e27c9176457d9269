"""The evaluation protocol's error: depth RMSE of a fit against a scan (section 4 of the paper).

The fitted shape, placed by its pose in the sample's camera, is rendered to a depth
image and compared with the scan's depth over its valid pixels inside the true face
region (holes ignored). Region masks come from the true surface's region labels.
Where the fitted surface does not cover such a pixel, the nearest covered fitted depth
is taken, so a smaller face gains nothing; the covered fraction is reported. The
depth offset that weak perspective cannot know is removed once per sample: the
median of (fitted - scan) over the face pixels.

:meth:`SampleScorer.score_rigid` scores the same fit after a rigid ICP alignment (no
scale) of its face to the scan's face points, which separates shape from pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from d3dmm.evaluation.metrics import fitted_depth, region_masks, rmse
from d3dmm.evaluation.rigid import rigid_icp


@dataclass(frozen=True)
class DepthError:
    """Per-sample depth errors, mm.

    Attributes
    ----------
    face, facial_component : float
        RMSE against the scan's valid depth.
    face_complete, facial_component_complete : float
        RMSE against the complete depth (synthetic samples; NaN otherwise).
    coverage : float
        Fraction of the evaluated face pixels the fitted surface covers.
    offset_mm : float
        The removed depth offset.
    pixels : int
        Face pixels evaluated.
    """

    face: float
    facial_component: float
    face_complete: float
    facial_component_complete: float
    coverage: float
    offset_mm: float
    pixels: int


class SampleScorer:
    """Scores fits of one sample: the region masks are rendered once for all of them.

    Parameters
    ----------
    model : MorphableModel
    sample : Sample
    region_vertices : (n, 3) float, optional
        The true surface whose region labels define the masks; default the sample's
        ``vertices`` (synthetic ground truth). For a real scan, pass its registered template.
    """

    def __init__(self, model, sample, region_vertices=None):
        truth = sample.vertices if region_vertices is None else region_vertices
        if truth is None:
            raise ValueError("depth_error: the sample has no true vertices; pass region_vertices (its registered template)")
        self.model, self.sample = model, sample
        self.shape = sample.points.shape[:2]
        masks = region_masks(truth, model.triangles, model.regions, self.shape, sample.pixels_per_mm)
        self.scan = sample.depth.astype(float)
        self.face = masks["face"] & np.isfinite(self.scan)
        if not self.face.any():
            raise ValueError("depth_error: no valid scan pixel inside the face region")
        self.component = masks["facial_component"] & np.isfinite(self.scan)
        self.complete = None if sample.depth_complete is None else sample.depth_complete.astype(float)
        if self.complete is not None:
            self.face_c = masks["face"] & np.isfinite(self.complete)
            self.comp_c = masks["facial_component"] & np.isfinite(self.complete)
        self._rigid_target = None  # scan points and their tree, made on the first rigid score
        self._needed = self.face if self.complete is None else self.face | self.face_c  # every pixel scored

    def score_rigid(self, fitted_vertices):
        """:meth:`score` after moving the fit rigidly onto the scan.

        The fit's face-region vertices are aligned by trimmed ICP to the scan's valid
        points inside the true face region.

        Returns
        -------
        DepthError
        """
        fitted_vertices = np.asarray(fitted_vertices, dtype=float)
        # Weak perspective does not know the depth: move the fit to the scan's depth first
        # (the median depth difference at the face vertices' pixels), or ICP starts far away.
        ppm = self.sample.pixels_per_mm
        face_vertices = fitted_vertices[self.model.regions["face"]]
        cols = np.clip(np.rint(face_vertices[:, 0] * ppm).astype(int), 0, self.shape[1] - 1)
        rows = np.clip(np.rint(face_vertices[:, 1] * ppm).astype(int), 0, self.shape[0] - 1)
        on_face = self.face[rows, cols]
        if on_face.any():
            shift = np.median(face_vertices[on_face, 2] - self.scan[rows[on_face], cols[on_face]])
            fitted_vertices = fitted_vertices - [0.0, 0.0, shift]
            face_vertices = face_vertices - [0.0, 0.0, shift]
        if self._rigid_target is None:
            # Every other scan row and column and every third face vertex: ample for six
            # degrees of freedom, and 20-30 times faster than all of them. Built once for
            # all the fits of this sample.
            sparse = np.zeros_like(self.face)
            sparse[::2, ::2] = True
            target = self.sample.points[self.face & sparse]
            self._rigid_target = (target, cKDTree(target))
        target, tree = self._rigid_target
        # 10 iterations: the RMSE after them is within 0.05 mm of that after 60.
        rotation, translation = rigid_icp(face_vertices[::3], target, iterations=10, tree=tree)
        return self.score(fitted_vertices @ rotation.T + translation)

    def fitted(self, fitted_vertices):
        """The fit's depth image ``(H, W)`` mm (nearest-filled; NaN outside the box round the
        scored pixels and the fit), its removed offset (mm) and coverage mask."""
        fitted, covered = fitted_depth(fitted_vertices, self.model.triangles, self.shape, self.sample.pixels_per_mm,
                                       needed=self._needed)
        return fitted, float(np.median((fitted - self.scan)[self.face])), covered

    def score(self, fitted_vertices):
        """The :class:`DepthError` of fitted vertices ``(n, 3)`` (mm, the sample's camera frame)."""
        fitted, offset, covered = self.fitted(fitted_vertices)
        fitted = fitted - offset
        if self.complete is not None:
            face_complete = rmse(fitted, self.complete, self.face_c)
            comp_complete = rmse(fitted, self.complete, self.comp_c)
        else:
            face_complete = comp_complete = float("nan")
        return DepthError(
            face=rmse(fitted, self.scan, self.face), facial_component=rmse(fitted, self.scan, self.component),
            face_complete=face_complete, facial_component_complete=comp_complete,
            coverage=float(covered[self.face].mean()), offset_mm=offset, pixels=int(self.face.sum()),
        )


def depth_error(model, fitted_vertices, sample, region_vertices=None):
    """Score a fit against a sample with the protocol above.

    Parameters
    ----------
    model : MorphableModel
    fitted_vertices : (n, 3) float, mm, the sample's camera frame
    sample : Sample
    region_vertices : (n, 3) float, optional
        See :class:`SampleScorer`.

    Returns
    -------
    DepthError
    """
    return SampleScorer(model, sample, region_vertices).score(fitted_vertices)
