"""The fit-from-image API: ``Fitter.load(path).fit(image)``.

A fitter file is one ``.npz`` (no pickle) with the morphable model (fields prefixed
``model/``), the landmark detector (``detector/``), the cascade (``cascade/``) and a
``meta`` JSON string with ``FITTER_FORMAT_VERSION`` and the training config.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .canonical import check_image, to_gray
from .cascade import Cascade
from .detector import LandmarkDetector
from .fileio import NpzReader, save_npz
from .landmarks import N_LANDMARKS
from .model_io import model_from_arrays, model_to_arrays
from .posefit import fit_pose
from .render import MeshRenderer

FITTER_FORMAT_VERSION = 1


@dataclass(eq=False)
class FitResult:
    """One image's fit.

    Attributes
    ----------
    alpha : (k,) float, mm
        Shape coefficients (the cascade's first ``n_shape``, the rest 0).
    pose : WeakPerspectivePose
        Image pixels; ``pose.euler`` gives yaw, pitch, roll in degrees.
    vertices : (n, 3) float
        The fitted shape in image coordinates: x, y in pixels, z in pixels too (depth
        scaled by the pose scale, so the mesh is a similarity of the face). Computed
        on first access (a fit needs only the parameters).
    landmarks : (68, 2) float, px
        The model's landmarks projected (NaN where the model defines none).
    initial_landmarks : (68, 2) float, px
        The detector's (or the caller's) landmarks the cascade started from.
    history : list of ((k_c,) float, WeakPerspectivePose)
        The estimate before the first stage and after each one (computed on first access).
    triangles : (m, 3) int
    """

    alpha: np.ndarray
    pose: object
    landmarks: np.ndarray
    initial_landmarks: np.ndarray
    triangles: np.ndarray
    shape_fn: object = field(repr=False)  # alpha -> (n, 3) model-frame shape, mm
    params: np.ndarray = field(repr=False)  # (stages + 1, p) canonical parameters
    to_image: object = field(repr=False)  # canonical parameters -> (alpha_std, pose)

    @cached_property
    def vertices(self):
        rotated = self.shape_fn(self.alpha) @ self.pose.rotation.T
        s = self.pose.scale
        return np.column_stack([s * rotated[:, :2] + [self.pose.tx, self.pose.ty], s * rotated[:, 2]])

    @cached_property
    def history(self):
        return [self.to_image(p) for p in self.params]

    @property
    def yaw_pitch_roll(self):
        return self.pose.euler

    def depth_image(self, shape):
        """The fitted surface's depth, ``(H, W)`` float in mm (z of the model frame), NaN off the face."""
        scale = self.pose.scale
        camera = np.column_stack([self.vertices[:, :2] / scale, self.vertices[:, 2] / scale])
        return MeshRenderer(camera, self.triangles).render(shape[0], shape[1], scale, shade=False).depth

    def mesh(self):
        """The fitted shape as a ``trimesh.Trimesh`` in image coordinates (pixels)."""
        from .mesh_io import to_trimesh

        return to_trimesh(self.vertices, self.triangles)

    def overlay(self, image):
        """An RGB uint8 picture: the image with the fitted mesh's edges and landmarks drawn on it."""
        import cv2

        image = np.asarray(image)
        if image.dtype != np.uint8:
            image = (np.clip(image, 0, 1) * 255).astype(np.uint8)
        out = np.ascontiguousarray(np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., :3].copy())
        pts = np.round(self.vertices[:, :2]).astype(np.int32)
        for tri in self.triangles[:: max(1, len(self.triangles) // 1500)]:
            cv2.polylines(out, [pts[tri]], True, (80, 160, 255), 1)
        for x, y in self.landmarks:
            if np.isfinite(x):
                cv2.circle(out, (int(round(x)), int(round(y))), 2, (0, 255, 0), -1)
        return out


class Fitter:
    """A trained fitter: model, landmark detector and cascade.

    Parameters
    ----------
    model : MorphableModel
    detector : LandmarkDetector
    cascade : Cascade
    meta : dict
    """

    def __init__(self, model, detector, cascade, meta=None):
        self.model = model
        self.detector = detector
        self.cascade = cascade
        self.meta = dict(meta or {})
        self._constants = cascade.prepare(model)
        k = cascade.n_shape
        ids = model.landmark_ids[model.defined_landmarks]
        rows = (3 * ids[:, None] + np.arange(3)).reshape(-1)
        self._lm_mean = model.mean[ids]
        self._lm_basis = model.basis[rows, :k] * model.std[:k]
        self._mean_landmarks = model.landmarks()

    def _shape(self, alpha):
        return self.model.instance(alpha[: self.cascade.n_shape])

    # -- fitting ---------------------------------------------------------------
    def initial_pose(self, landmarks):
        """The cascade's start: the mean shape's pose fitted to 2D landmarks."""
        use = self.model.defined_landmarks
        use = use[np.isfinite(landmarks[use]).all(axis=1)]
        if len(use) < 4:
            raise ValueError(f"landmarks: {len(use)} usable, need at least 4 the model defines")
        return fit_pose(self._mean_landmarks[use], landmarks[use])

    def fit(self, image, landmarks=None, box=None):
        """Fit the model to one image.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        landmarks : (68, 2) float, optional
            Initial landmarks (NaN where unknown); else the detector runs from ``box``.
        box : (x0, y0, x1, y1), optional
            Face box in pixels; else OpenCV's bundled Haar face detector finds one.

        Returns
        -------
        FitResult
        """
        image = check_image(image)
        h, w = image.shape[:2]
        if landmarks is None:
            box = self._box(image) if box is None else _checked_box(box, w, h)
            landmarks = self.detector.detect(image, box)
        else:
            landmarks = np.asarray(landmarks, dtype=float)
            if landmarks.shape != (N_LANDMARKS, 2):
                raise ValueError(f"landmarks: expected shape (68, 2), got {landmarks.shape}")
            if np.isinf(landmarks).any():
                raise ValueError("landmarks: infinite values (use NaN for unknown)")
        pose = self.initial_pose(landmarks)
        c = self.cascade
        # The cascade samples its own landmarks (the model's defined ones), in its order.
        params, frame = c.run_params(self.model, image, np.zeros(c.n_shape), pose, landmarks[c.landmarks],
                                     self._constants)
        alpha_std, pose = c.to_image(params[-1], frame)
        alpha = np.zeros(self.model.n_components)
        alpha[: len(alpha_std)] = alpha_std * self.model.std[: len(alpha_std)]
        # Only the landmarks are projected now; the whole shape when asked for.
        lm_shape = self._lm_mean + (self._lm_basis @ alpha_std).reshape(-1, 3)
        projected = np.full((N_LANDMARKS, 2), np.nan)
        projected[self.model.defined_landmarks] = pose.project(lm_shape)
        return FitResult(alpha, pose, projected, landmarks, self.model.triangles, self._shape, params,
                         lambda p: c.to_image(p, frame))

    def fit_many(self, images, landmarks=None, boxes=None):
        """Fit several images; ``landmarks`` and ``boxes`` are per-image lists (or None)."""
        n = len(images)
        landmarks = [None] * n if landmarks is None else landmarks
        boxes = [None] * n if boxes is None else boxes
        return [self.fit(img, lm, bx) for img, lm, bx in zip(images, landmarks, boxes)]

    @staticmethod
    def _box(image):
        import cv2

        gray = to_gray(image)
        cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
        faces = cascade.detectMultiScale((gray * 255).astype(np.uint8), scaleFactor=1.1, minNeighbors=4)
        if len(faces) == 0:
            raise ValueError("image: OpenCV's face detector found no face; pass box= or landmarks=")
        x, y, bw, bh = max(faces, key=lambda f: f[2] * f[3])
        return (float(x), float(y), float(x + bw), float(y + bh))

    # -- files -------------------------------------------------------------------
    def save(self, path):
        """Write the fitter to one ``.npz``, atomically."""
        arrays = model_to_arrays(self.model, prefix="model/")
        d = self.detector
        arrays["detector/indices"] = d.indices
        arrays["detector/mean_shape"] = d.mean_shape
        for t, (wt, b) in enumerate(d.stages):
            arrays[f"detector/w{t}"], arrays[f"detector/b{t}"] = wt, b
        c = self.cascade
        arrays["cascade/landmarks"] = c.landmarks
        for t, (wt, b) in enumerate(c.stages):
            arrays[f"cascade/w{t}"], arrays[f"cascade/b{t}"] = wt.astype(np.float32), b
        meta = dict(self.meta, format_version=FITTER_FORMAT_VERSION,
                    detector={"stages": len(d.stages), "size": d.size, "margin": d.margin, "cell_px": d.cell_px,
                              "n_cells": d.n_cells},
                    cascade={"stages": len(c.stages), "n_shape": c.n_shape, "size": c.size,
                             "canonical_scale": c.canonical_scale, "cell_px": c.cell_px, "n_cells": c.n_cells,
                             "feature_kind": c.feature_kind})
        arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
        save_npz(path, arrays)

    @classmethod
    def load(cls, path):
        """Read a fitter file; an unknown format version or a missing field is a clear ``ValueError``."""
        r = NpzReader(path)
        meta = r.json("meta")
        version = meta.get("format_version") if isinstance(meta, dict) else None
        if version != FITTER_FORMAT_VERSION:
            raise ValueError(f"{path}: fitter format version {version!r}; this d3dmm reads version {FITTER_FORMAT_VERSION}")
        model = model_from_arrays(r, prefix="model/")
        dm, cm = meta["detector"], meta["cascade"]
        detector = LandmarkDetector(
            r.get("detector/indices", kind="iu", shape=(None,)), r.get("detector/mean_shape", kind="f", shape=(None, 2)),
            [(r.get(f"detector/w{t}", kind="f", finite=True), r.get(f"detector/b{t}", kind="f", finite=True))
             for t in range(dm["stages"])],
            dm["size"], dm["margin"], dm["cell_px"], dm["n_cells"],
        )
        stages = [(r.get(f"cascade/w{t}", kind="f", finite=True).astype(np.float32),
                   r.get(f"cascade/b{t}", kind="f", finite=True)) for t in range(cm["stages"])]
        try:
            cascade = Cascade(cm["n_shape"], r.get("cascade/landmarks", kind="iu", shape=(None,)), stages, cm["size"],
                              cm["canonical_scale"], cm["cell_px"], cm["n_cells"], cm.get("feature_kind", "hog"))
        except ValueError as exc:  # e.g. a feature kind this version does not know
            raise ValueError(f"{path}: {exc}") from None
        return cls(model, detector, cascade, meta)


def _checked_box(box, width, height):
    box = tuple(float(v) for v in box)
    if len(box) != 4 or not all(np.isfinite(box)):
        raise ValueError(f"box: expected 4 finite numbers (x0, y0, x1, y1), got {box}")
    x0, y0, x1, y1 = box
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"box: expected x1 > x0 and y1 > y0, got {box}")
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        raise ValueError(f"box: {box} lies outside the {width}x{height} image")
    return box
