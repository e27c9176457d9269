"""The fit-from-image API: ``Fitter.load(path).fit(image)``.

A fitter file is one ``.npz`` (no pickle) with the morphable model (fields prefixed
``model/``), the landmark detector (``detector/``: its landmarks, start shape and one
regressor per stage under ``detector/stageT/``), the cascade (``cascade/``: its
landmarks and ``cascade/stageT/``) and a ``meta`` JSON string: ``FITTER_FORMAT_VERSION``,
each part's stage kinds, frame and feature parameters, and the fitter's
:class:`~d3dmm.fit.fitter_meta.FitterMeta` (its start, box corrections, the baselines'
lambdas, the training report; see :mod:`d3dmm.fit.fitter_meta`).
"""

from __future__ import annotations

import json

import numpy as np

from d3dmm.fit.canonical import check_image
from d3dmm.fit.cascade import Cascade
from d3dmm.fit.detector import LandmarkDetector
from d3dmm.fit.face_detector import corrected_box, default_face_detector
from d3dmm.fit.fitter_meta import (FITTER_FORMAT_VERSION, CascadeLayout, DetectorLayout, FitterMeta,
                                   meta_from_json, meta_to_json)
from d3dmm.io.fileio import NpzReader, save_npz
from d3dmm.fit.landmark_fit import cascade_start
from d3dmm.core.landmarks import N_LANDMARKS, check_landmarks
from d3dmm.io.model_io import model_from_arrays, model_to_arrays
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.fit.regressor import regressor_from_arrays
from d3dmm.fit.result import FitResult

__all__ = ["FITTER_FORMAT_VERSION", "FitResult", "Fitter", "FitterMeta", "NoFaceError"]


class NoFaceError(ValueError):
    """The face detector found no face in the image."""


class Fitter:
    """A trained fitter: model, face detector, landmark detector and cascade.

    Parameters
    ----------
    model : MorphableModel
    detector : LandmarkDetector
    cascade : Cascade
    meta : FitterMeta, optional
        How the cascade starts, the face detectors' box corrections, the baselines' lambdas
        and the training report; default ``FitterMeta()`` (the cascade starts from the mean
        shape, no box correction).
    face_detector : object, optional
        Anything with ``detect(image) -> list of d3dmm.fit.face_detector.Face``, best first;
        default :func:`d3dmm.fit.face_detector.default_face_detector` (dlib's when installed,
        else OpenCV's Haar cascade).
    landmarker : object, optional
        Anything with ``detect(image, box) -> (68, 2)``; default the fitter's own landmark
        detector (see :mod:`d3dmm.fit.landmarker` for dlib's, which suits photographs).

    Notes
    -----
    Each ``fit*`` method checks its image once (:func:`d3dmm.fit.canonical.check_image`);
    a face detector or landmarker with a ``detect_checked`` method of the same arguments
    (d3dmm's own) then gets it through that, which does not check it again.
    """

    def __init__(self, model, detector, cascade, meta=None, face_detector=None, landmarker=None):
        self.model = model
        self.detector = detector
        self.cascade = cascade
        if meta is not None and not isinstance(meta, FitterMeta):
            raise TypeError(f"Fitter meta: expected a FitterMeta, got {type(meta).__name__}")
        self.meta = meta if meta is not None else FitterMeta()
        self._face_detector = face_detector
        self.landmarker = landmarker or detector
        self._constants = cascade.prepare(model)

    # -- fitting ---------------------------------------------------------------
    @property
    def start(self):
        """How the cascade starts from landmarks, as it was trained: a
        :class:`~d3dmm.fit.fitter_meta.CascadeStart` (see :func:`d3dmm.fit.landmark_fit.cascade_start`)."""
        return self.meta.start

    def initial_estimate(self, landmarks):
        """The cascade's start from 2D landmarks: ``(alpha_std (n_shape,), pose)``."""
        start = self.start
        return cascade_start(self.model, landmarks, self.cascade.n_shape, start.kind, start.sigma_mm)

    def fit(self, image, landmarks=None, box=None):
        """Fit the model to one image.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        landmarks : (68, 2) float, optional
            Initial landmarks (NaN where unknown); else the detector runs from ``box``.
        box : (x0, y0, x1, y1), optional
            Face box in pixels, in the landmarker's convention; else the face detector's
            best-scoring face (:meth:`fit_faces` fits every one).

        Returns
        -------
        FitResult

        Raises
        ------
        NoFaceError
            When no box is given and the face detector finds no face.

        See Also
        --------
        fit_from_landmarks, fit_from_box : the same, with the start named.
        """
        image = check_image(image)
        if landmarks is None:
            if box is None:
                return self._fit_faces(image, max_faces=1)[0][1]
            landmarks = _detect(self.landmarker, image, _checked_box(box, image))
        else:
            landmarks = check_landmarks(landmarks, infinite=_INFINITE_LANDMARKS)
        return self._run(image, *self.initial_estimate(landmarks), landmarks)

    def fit_from_landmarks(self, image, landmarks):
        """Fit the model to one image from 2D landmarks: ``fit(image, landmarks=landmarks)``.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        landmarks : (68, 2) float, px
            Initial landmarks (NaN where unknown).

        Returns
        -------
        FitResult
        """
        return self.fit(image, landmarks=landmarks)

    def fit_from_box(self, image, box):
        """Fit the model to one image from a face box: ``fit(image, box=box)``.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        box : (x0, y0, x1, y1) float, px
            Face box in the landmarker's convention; the landmarker finds the landmarks in it.

        Returns
        -------
        FitResult
        """
        return self.fit(image, box=box)

    def fit_faces(self, image, max_faces=None):
        """Fit every face the face detector finds, in score order.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        max_faces : int, optional
            At most this many, the best-scoring first.

        Returns
        -------
        list of (d3dmm.fit.face_detector.Face, FitResult)
            Each fit's ``initial_landmarks`` are the landmarker's points.

        Raises
        ------
        NoFaceError
        """
        return self._fit_faces(check_image(image), max_faces)

    def _fit_faces(self, image, max_faces):
        """:meth:`fit_faces` of a checked image."""
        faces = _detect(self.face_detector, image)
        if not faces:
            raise NoFaceError(f"no face found (face detector {getattr(self.face_detector, 'name', '?')})")
        # The fitter's own landmark detector learned tight landmark boxes: a face detector's
        # box is corrected as learned on renders (a landmarker of its own takes it as it is).
        correction = None
        if self.landmarker is self.detector:
            correction = self.meta.box_corrections.get(getattr(self.face_detector, "name", None))
        out = []
        for face in faces[:max_faces]:
            box = face.box if correction is None else corrected_box(face.box, correction.as_dict())
            landmarks = _detect(self.landmarker, image, box)
            out.append((face, self._run(image, *self.initial_estimate(landmarks), landmarks)))
        return out

    @property
    def face_detector(self):
        """The face detector (made on first use: dlib's loads in a few ms, OpenCV's file on demand)."""
        if self._face_detector is None:
            self._face_detector = default_face_detector()
        return self._face_detector

    @face_detector.setter
    def face_detector(self, detector):
        self._face_detector = detector

    def fit_from(self, image, alpha, pose, landmarks=None):
        """Fit from a previous estimate (a warm start: the last frame of a video, say).

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        alpha : (k,) float, mm
            Shape coefficients to start from (the cascade's first ``n_shape`` are used).
        pose : WeakPerspectivePose
            Image pixels.
        landmarks : (68, 2) float, optional
            The landmarks the start stands for (the residual features' anchor); default the
            start's own projected landmarks.

        Returns
        -------
        FitResult
        """
        image = check_image(image)
        k = self.cascade.n_shape
        alpha = np.asarray(alpha, dtype=float).reshape(-1)
        if alpha.size > self.model.n_components or not np.all(np.isfinite(alpha)):
            raise ValueError(f"alpha: expected at most {self.model.n_components} finite values, got {alpha.size}")
        start = np.zeros(k)
        start[: min(k, alpha.size)] = alpha[:k] / self.model.std[: min(k, alpha.size)]
        if landmarks is None:
            landmarks = FitResult(alpha, pose, self.model, np.full((N_LANDMARKS, 2), np.nan)).landmarks
        return self._run(image, start, pose, check_landmarks(landmarks, infinite=_INFINITE_LANDMARKS))

    def _run(self, image, alpha_std, pose, landmarks):
        c = self.cascade
        # The cascade samples its own landmarks (the model's defined ones), in its order.
        params, frame = c.run_params(self.model, image, alpha_std, pose, landmarks[c.landmarks], self._constants)
        alpha_std, history_pose = c.to_image(params, frame)
        history_alpha = np.zeros((len(params), self.model.n_components))
        history_alpha[:, : c.n_shape] = alpha_std * self.model.std[: c.n_shape]
        return FitResult(history_alpha[-1], WeakPerspectivePose.from_vector(history_pose[-1]), self.model, landmarks,
                         history_alpha, history_pose, method="ours")

    # -- files -------------------------------------------------------------------
    def save(self, path):
        """Write the fitter to one ``.npz``, atomically."""
        arrays = model_to_arrays(self.model, prefix="model/")
        d, c = self.detector, self.cascade
        arrays["detector/indices"] = d.indices
        arrays["detector/mean_shape"] = d.mean_shape
        for t, stage in enumerate(d.stages):
            arrays.update(stage.to_arrays(f"detector/stage{t}/"))
        arrays["cascade/landmarks"] = c.landmarks
        for t, stage in enumerate(c.stages):
            arrays.update(stage.to_arrays(f"cascade/stage{t}/"))
        text = json.dumps(meta_to_json(self.meta, DetectorLayout.of(d), CascadeLayout.of(c)), sort_keys=True)
        # Parsed as load parses it: a meta that would not read back is refused before writing.
        meta_from_json(json.loads(text), f"{path} (writing)")
        arrays["meta"] = np.array(text)
        save_npz(path, arrays)

    @classmethod
    def load(cls, path):
        """Read a fitter file.

        Raises
        ------
        ValueError
            Naming the file: for a format version this d3dmm does not read, a meta field that
            does not parse (``"f.npz: meta field 'start.kind': expected one of ..., got ..."``,
            see :func:`d3dmm.fit.fitter_meta.meta_from_json`), a missing array or a stage of
            the wrong shape.
        """
        r = NpzReader(path)
        meta, dl, cl = meta_from_json(r.json("meta"), str(path))
        model = model_from_arrays(r, prefix="model/")
        indices = r.get("detector/indices", kind="iu", shape=(None,))
        n_det = len(indices)
        detector = LandmarkDetector(
            indices, r.get("detector/mean_shape", kind="f", shape=(n_det, 2)),
            [regressor_from_arrays(kind, r, f"detector/stage{t}/", n_det * dl.features.dim, 2 * n_det)
             for t, kind in enumerate(dl.stages)],
            dl.size, dl.margin, dl.features,
        )
        landmarks = r.get("cascade/landmarks", kind="iu", shape=(None,))
        stages = [regressor_from_arrays(kind, r, f"cascade/stage{t}/", len(landmarks) * (cl.features.dim + 2),
                                        cl.n_shape + 6) for t, kind in enumerate(cl.stages)]
        cascade = Cascade(cl.n_shape, landmarks, stages, cl.size, cl.canonical_scale, cl.features)
        return cls(model, detector, cascade, meta)


_INFINITE_LANDMARKS = "infinite values (use NaN for unknown)"


def _detect(part, image, *args):
    """``part.detect(image, *args)`` for an image already through ``check_image``: d3dmm's own
    face detectors and landmarkers take it as it is (``detect_checked``), any other its ``detect``."""
    return getattr(part, "detect_checked", part.detect)(image, *args)


# A face box must be at least this many pixels a side (the landmarker's features need it)
# and at most this many times the image's larger side.
MIN_BOX_PX = 16
MAX_BOX_TIMES_IMAGE = 2.0


def _checked_box(box, image):
    """A face box that lies on the image, is face-sized and holds something but one grey."""
    height, width = image.shape[:2]
    box = tuple(float(v) for v in box)
    if len(box) != 4 or not all(np.isfinite(box)):
        raise ValueError(f"box: expected 4 finite numbers (x0, y0, x1, y1), got {box}")
    x0, y0, x1, y1 = box
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"box: expected x1 > x0 and y1 > y0, got {box}")
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        raise ValueError(f"box: {box} lies outside the {width}x{height} image")
    side = min(x1 - x0, y1 - y0)
    if side < MIN_BOX_PX or max(x1 - x0, y1 - y0) > MAX_BOX_TIMES_IMAGE * max(width, height):
        raise ValueError(f"box: {box} is not face-sized: expected sides of {MIN_BOX_PX} px to "
                         f"{MAX_BOX_TIMES_IMAGE:g} times the {width}x{height} image's larger side")
    region = image[max(int(y0), 0) : int(np.ceil(y1)), max(int(x0), 0) : int(np.ceil(x1))]
    scale = 255.0 if image.dtype == np.uint8 else 1.0
    if float(region.max()) - float(region.min()) < 2.0 * scale / 255.0:
        raise ValueError(f"box: the image is blank inside {box} (one grey level): no face to fit")
    return box
