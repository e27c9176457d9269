"""The peer baseline: eos (``eos-py``) fitting the same model to the same 2D landmarks.

eos's model frame has y up and z toward the viewer, so the model is turned 180
degrees about x for it (a proper rotation), and its fitted shape is read back as
standardised coefficients (eos scales its orthonormal basis by the square roots of
the eigenvalues) times our standard deviations.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from d3dmm.posefit import fit_pose

_FLIP = np.array([1.0, -1.0, -1.0])


class EosFitter:
    """eos's ``fit_shape_and_pose`` on a :class:`d3dmm.model.MorphableModel`.

    Parameters
    ----------
    model : MorphableModel
    n_components : int, optional
        Shape components fitted (default all).
    """

    def __init__(self, model, n_components=None):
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
        mesh, params, coeffs, _ = eos.fitting.fit_shape_and_pose(
            self.eos_model, lms, self.mapper, w, h, num_iterations=iterations, num_shape_coefficients_to_fit=self.k,
            lambda_identity=lambda_identity)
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
