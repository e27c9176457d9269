"""The peer baseline: eos (``eos-py``) fitting the same model to the same 2D landmarks.

eos's model frame has y up and z toward the viewer, so the model is turned 180
degrees about x for it (a proper rotation), and its fitted shape is read back as
standardised coefficients (eos scales its orthonormal basis by the square roots of
the eigenvalues) times our standard deviations.
"""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from d3dmm.core.contour import CHIN, contour_candidates
from d3dmm.core.mesh import triangle_edges
from d3dmm.fit.posefit import fit_pose

_FLIP = np.array([1.0, -1.0, -1.0])


class EosFitter:
    """eos's ``fit_shape_and_pose`` on a :class:`d3dmm.core.model.MorphableModel`.

    Parameters
    ----------
    model : MorphableModel
    n_components : int, optional
        Shape components fitted (default all).
    contour : bool
        Use eos's contour fitting (for landmarks whose jaw points lie on the face's outline,
        as people annotate them): about 20 times slower a fit.
    """

    def __init__(self, model, n_components=None, contour=False):
        import eos

        self.eos = eos
        self.model = model
        self.k = model.n_components if n_components is None else min(n_components, model.n_components)
        signs = np.tile(_FLIP, model.n_vertices)
        mean = (model.mean.reshape(-1) * signs).astype(np.float32)
        basis = (model.basis[:, : self.k] * signs[:, None]).astype(np.float32)
        shape = eos.morphablemodel.PcaModel(mean, basis, model.variances[: self.k].astype(np.float32),
                                            model.triangles.tolist())
        # fit_shape_and_pose needs an expression part: one zero blendshape.
        blend = [eos.morphablemodel.Blendshape("neutral", np.zeros(len(mean), np.float32))]
        self.eos_model = eos.morphablemodel.MorphableModel(shape, blend, color_model=eos.morphablemodel.PcaModel())
        self.defined = model.defined_landmarks
        fd, path = tempfile.mkstemp(suffix=".toml")
        with os.fdopen(fd, "w") as fh:
            fh.write("[landmark_mappings]\n")
            for i in self.defined:
                fh.write(f'"{i + 1}" = {int(model.landmark_ids[i])}\n')
        try:
            self.mapper = eos.core.LandmarkMapper(path)
        finally:
            os.unlink(path)
        self.contour = _eos_contour(eos, model) if contour else None

    def fit(self, landmarks, image_size, lambda_identity=30.0, iterations=5):
        """Fit to ``landmarks`` (68, 2) px (NaN where unknown) in an image of ``(height, width)``.

        Returns
        -------
        alpha : (k,) float, mm
        pose : WeakPerspectivePose
            Our pose fitted to eos's fitted shape's landmarks as eos projects them.
        """
        eos = self.eos
        h, w = image_size
        use = [i for i in self.defined if np.isfinite(landmarks[i]).all()]
        lms = [eos.core.Landmark(str(i + 1), np.asarray(landmarks[i], dtype=np.float32).reshape(2, 1)) for i in use]
        contour = () if self.contour is None else self.contour
        mesh, params, coeffs, _ = eos.fitting.fit_shape_and_pose(
            self.eos_model, lms, self.mapper, w, h, *contour, num_iterations=iterations,
            num_shape_coefficients_to_fit=self.k, lambda_identity=lambda_identity)
        alpha = np.asarray(coeffs, dtype=float)[: self.k] * self.model.std[: self.k]
        # eos's camera: project its mesh's landmark vertices, then express that camera as our pose.
        verts = np.asarray(mesh.vertices, dtype=float)
        vid = self.model.landmark_ids[use]
        homog = np.column_stack([verts[vid], np.ones(len(vid))])
        clip = (np.asarray(params.get_projection()) @ np.asarray(params.get_modelview()) @ homog.T).T
        ndc = clip[:, :2] / clip[:, 3:4]
        px = np.column_stack([(ndc[:, 0] + 1) * w / 2, (1 - ndc[:, 1]) * h / 2])
        ours = self.model.instance(alpha)[vid]
        return alpha, fit_pose(ours, px)


def edge_topology(triangles):
    """eos's ``EdgeTopology`` lists of a triangle mesh: per edge, its two faces and its two
    vertices, 1-based, a face of 0 where the edge is on the mesh's border (eos's convention).

    Returns
    -------
    adjacent_faces, adjacent_vertices : list of [int, int]
    """
    tri = np.asarray(triangles, dtype=np.int64)
    edges = triangle_edges(tri)
    faces = np.tile(np.arange(len(tri)), 3) + 1  # the face of each of triangle_edges' rows
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, faces = edges[order], faces[order]
    unique, start, count = np.unique(edges, axis=0, return_index=True, return_counts=True)
    second = np.where(count > 1, faces[np.minimum(start + 1, len(faces) - 1)], 0)
    adjacent_faces = np.column_stack([faces[start], second])
    return adjacent_faces.tolist(), (unique + 1).tolist()


def _eos_contour(eos, model):
    """``(edge_topology, contour_landmarks, model_contour)`` for eos's contour fitting, from
    the model's own topology and outline candidates (:mod:`d3dmm.core.contour`): eos's "right"
    contour is iBUG 1-8 (the subject's right, the image's left), "left" 10-17."""
    candidates = contour_candidates(model)
    right = [i for i in sorted(candidates) if i < CHIN]
    left = [i for i in sorted(candidates) if i > CHIN]
    if not right or not left:
        return None
    faces, vertices = edge_topology(model.triangles)
    topology = eos.morphablemodel.EdgeTopology(faces, vertices)
    with tempfile.TemporaryDirectory() as folder:
        landmarks = os.path.join(folder, "contour_landmarks.toml")
        with open(landmarks, "w") as fh:
            fh.write("[contour_landmarks]\n")
            fh.write(f"right = {json.dumps([str(i + 1) for i in right])}\n")
            fh.write(f"left = {json.dumps([str(i + 1) for i in left])}\n")
        contour_file = os.path.join(folder, "model_contour.json")
        with open(contour_file, "w") as fh:
            json.dump({"model_contour": {
                "right_contour": [int(v) for i in right for v in candidates[i]],
                "left_contour": [int(v) for i in left for v in candidates[i]]}}, fh)
        return topology, eos.fitting.ContourLandmarks.load(landmarks), eos.fitting.ModelContour.load(contour_file)
