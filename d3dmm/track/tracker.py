"""The tracker: each frame fitted from the last, the face re-detected when the fit's own check fails.

Per frame (:meth:`Tracker.step`): the fitter's landmark detector runs in the box of the previous
frame's fitted landmarks (no face detection; its stages as rank-48 truncations,
:mod:`d3dmm.track.lowrank`); the cascade then starts
from those landmarks (its landmark fit while the identity is still being learned, the settled
shape posed on them after) and runs every stage through :meth:`d3dmm.fit.fitter.Fitter.fit_from`
-- pose-only stages once the identity has settled (:class:`d3dmm.track.identity.RunningIdentity`),
computing their 6 pose outputs alone (:class:`d3dmm.track.lowrank.OutputSubset`).
The learned failure check (:class:`d3dmm.track.failure.FailureCheck`) reads the fit's own features;
when it fails, the face detector (:func:`redetector`) runs and the fit starts again from its box, and
when that finds no face either (or the check refuses that fit too), the frame is ``lost``. The pose
is smoothed by :class:`d3dmm.track.smoothing.PoseFilter`.

Why the cascade is not simply run from its own previous output: its stages learned to remove the
landmark fit's systematic error, and applied to their own result frame after frame they remove it
again and again (on the synthetic video the pitch drifted by 80 degrees in 100 frames); started each
frame from landmarks, as trained, they do not drift.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import numpy as np

from d3dmm.core.contour import CandidateTable, contour_candidates
from d3dmm.core.landmarks import JAW
from d3dmm.fit.canonical import box_frame, landmark_box
from d3dmm.fit.cascade import to_canonical_pose
from d3dmm.fit.posefit import fit_pose
from d3dmm.optim import descent
from d3dmm.track.adapt import AdaptiveStage
from d3dmm.track.identity import RunningIdentity
from d3dmm.track.lowrank import OutputSubset
from d3dmm.track.smoothing import PoseFilter

STATUSES = ("tracked", "redetected", "lost")
# The landmark detector's stages in tracking: their rank-48 truncations (d3dmm.track.lowrank).
DETECTOR_RANK = 48


@dataclass(eq=False)
class FrameFit:
    """One frame's tracking result.

    Attributes
    ----------
    index : int
    status : {"tracked", "redetected", "lost"}
    pose : WeakPerspectivePose or None
        The filtered pose (None when lost).
    raw_pose : WeakPerspectivePose or None
        The frame's own fit.
    alpha_std : (n_shape,) float or None
    landmarks : (68, 2) float, px
        The fitted model's landmarks (their vertices projected; NaN when lost).
    failure_probability : float
    features : (len(FEATURES),) float
    settled : bool
        The identity had settled after this frame.
    detector_steps : list of float or None
        The landmark detector's step per stage (of its face size) on this frame, or the last run's.
    """

    index: int
    status: str
    pose: object = None
    raw_pose: object = None
    alpha_std: np.ndarray | None = None
    landmarks: np.ndarray = field(default_factory=lambda: np.full((68, 2), np.nan))
    failure_probability: float = float("nan")
    features: np.ndarray | None = None
    settled: bool = False
    detector_steps: list | None = None


def stage_steps(estimates, size):
    """Each stage's step of the landmark detector: the RMS point move between consecutive
    ``estimates`` (the start, then after each stage; (L, 2) canonical px), of its face ``size``.

    Returns
    -------
    list of float
    """
    moves = np.diff(np.asarray(estimates, dtype=float), axis=0)
    return (np.sqrt(np.einsum("tlk,tlk->t", moves, moves) / moves.shape[1]) / size).tolist()


def detected_box(fitter, face_detector, image):
    """The best face's box from ``face_detector`` as ``fitter``'s landmark box (None: no face)."""
    try:
        faces = face_detector.detect(image)
    except ValueError:  # an image the detector refuses (a blank frame): no face in it
        faces = []
    return fitter.landmark_box(faces[0].box, face_detector) if faces else None


def redetector(fitter):
    """The face detector that re-detects: dlib's HOG detector with its threshold at
    ``REDETECT_THRESHOLD`` and no CNN confirmation, the tracker's own failure check judging the
    fit from its box instead (on the synthetic video dlib scores the face turned 20 degrees
    -0.3 to 0.1, which its CNN check refuses: the face was found again 6 frames after it came
    back, 0 without); faces from ``REDETECT_MIN_FACE_PX`` (one search of the frame). The fitter's
    own face detector where dlib is not installed."""
    from d3dmm.fit.face_detector import DlibFaceDetector, dlib_available

    if not dlib_available():
        return fitter.face_detector
    return DlibFaceDetector(min_face=REDETECT_MIN_FACE_PX, threshold=REDETECT_THRESHOLD, confident=None)


REDETECT_THRESHOLD, REDETECT_MIN_FACE_PX = -0.5, 80.0


class Tracker:
    """Track one face through a video with a trained fitter.

    Parameters
    ----------
    fitter : Fitter
    check : FailureCheck or None
        The learned failure check; None: re-detect only when a fit raises (tests, the check's training).
    adapt : bool
        Adapt the cascade's last stage to the video (:mod:`d3dmm.track.adapt`).
    detector_stages : int, optional
        The landmark detector's first stages run in the box of the previous frame's landmarks (default all).
    detector_rank : int or None
        The detector's stages truncated to this rank (:mod:`d3dmm.track.lowrank`); None: as trained.
    smooth : PoseFilter or None
    identity : RunningIdentity, optional
    adapt_samples : int
        Perturbed starts learned per confident frame when adapting.
    seed : int
        For the adaptation's perturbations.
    face_detector : object, optional
        What re-detects (``detect(image) -> faces``); default :func:`redetector`.
    detect_every : int
        Once the identity has settled, the landmark detector runs on one tracked frame in this
        many; on the others the cascade's pose-only stages start from the last frame's pose moved
        by the filter's velocity, their residual features anchored on its own projected landmarks
        (the failure check reading the last detector run's steps). 1: every frame (the default:
        with 2 the angles' error rose by an eighth to a quarter on the synthetic videos).
    """

    def __init__(self, fitter, check=None, adapt=False, detector_stages=None, smooth=None, identity=None,
                 adapt_samples=1, seed=0, detector_rank=DETECTOR_RANK,
                 face_detector=None, detect_every=1):
        if not 1 <= int(detect_every) <= 100:
            raise ValueError(f"detect_every: expected 1 to 100 frames, got {detect_every}")
        self.detect_every = int(detect_every)
        self._since_detector = 0
        self.fitter = fitter
        self.check = check
        self.model = fitter.model
        self.detector = fitter.detector
        if detector_rank:
            from d3dmm.track.lowrank import LowRankRegressor

            self.detector = replace(fitter.detector, stages=[LowRankRegressor.of(s, detector_rank)
                                                             for s in fitter.detector.stages])
        self.detector_stages = len(self.detector.stages) if detector_stages is None else int(detector_stages)
        if not 1 <= self.detector_stages <= len(self.detector.stages):
            raise ValueError(f"detector_stages: expected 1 to {len(self.detector.stages)}, got {detector_stages}")
        c = fitter.cascade
        self.n_shape = c.n_shape
        self.identity = identity or RunningIdentity(c.n_shape)
        self.smooth = smooth if smooth is not None else PoseFilter()
        self._defined = self.model.defined_landmarks
        self._shape_std = self.model.std[: c.n_shape]
        sub = self.model.landmark_submodel(self._defined, c.n_shape)
        self._lm_mean, self._lm_basis = sub.mean, sub.standardised_basis()
        self._pose_rows = ~np.isin(self._defined, JAW)  # the jaw's vertices are not where the outline is seen
        self.adaptive = None
        self._fitter = fitter
        if adapt:
            self.adaptive = AdaptiveStage(c.stages[-1], c.n_shape, len(c.landmarks), c.features.channels)
            self._fitter = self._with_stages(fitter, [*c.stages[:-1], self.adaptive])
        keep = np.zeros(c.n_shape + 6, bool)
        keep[c.n_shape:] = True
        # Pose-only stages computing their 6 pose columns alone (OutputSubset), adaptive ones masked.
        self._pose_only = self._with_stages(self._fitter, [s.masked(keep) if isinstance(s, AdaptiveStage) else
                                                           OutputSubset(s, keep) for s in self._fitter.cascade.stages])
        self._rng = np.random.default_rng(seed)
        self.adapt_samples = int(adapt_samples)
        self.previous = None  # the last FrameFit that found the face
        self.face_detector = face_detector if face_detector is not None else redetector(fitter)
        self._settled_shape = None

    @staticmethod
    def _with_stages(fitter, stages):
        out = copy.copy(fitter)
        out.cascade = replace(fitter.cascade, stages=list(stages))
        return out

    # -- per frame -------------------------------------------------------------
    def step(self, index, image):
        """Track frame ``index``: a :class:`FrameFit`."""
        fit = None
        if self.previous is not None:
            try:
                if self._skips_detector():
                    self._since_detector += 1
                    p = self.previous
                    fit = self._fit(index, image, None, p.detector_steps, "tracked",
                                    start=self.smooth.extrapolate(p.raw_pose))
                else:
                    self._since_detector = 0
                    fit = self._fit(index, image, *self._follow(image), "tracked")
            except ValueError:  # the start left the image, too few landmarks on it
                fit = None
            if fit is not None and self._refused(fit):
                fit = None
        if fit is None:
            fit = self._redetect(index, image)
        if fit.status == "lost":
            self.previous = None
            self.smooth.reset()
            return fit
        # The filter forgets the motion only when the face was lost (reset above): a re-detection
        # straight after a tracked frame continues it.
        fit.pose = self.smooth.update(fit.raw_pose)
        if not self.identity.settled:
            self.identity.add(fit.alpha_std)
        elif self.adaptive is not None:
            self._adapt(image, fit)
        fit.settled = self.identity.settled
        self.previous = fit
        return fit

    def _refused(self, fit):
        """Whether the failure check refuses ``fit`` (its probability, computed once in :meth:`_fit`)."""
        return self.check is not None and self.check.refuses(fit.failure_probability)

    def _skips_detector(self):
        """Whether this frame starts from the last one's fit instead of the landmark detector's."""
        return (self.detect_every > 1 and self.identity.settled and self.previous.status == "tracked"
                and self.previous.detector_steps is not None and self._since_detector < self.detect_every - 1)

    def _follow(self, image):
        """The landmark detector in the box of the previous frame's landmarks: ``(landmarks, steps)``."""
        d = self.detector
        previous = self.previous.landmarks[d.indices]
        if not np.all(np.isfinite(previous)):
            raise ValueError("previous landmarks incomplete")
        frame = box_frame(landmark_box(previous), d.size, d.margin)
        source = d.features.source(frame.warp(image))
        xs = [d.mean_shape]  # from the previous landmarks the later stages move too little (they drift)
        for stage in d.stages[: self.detector_stages]:
            xs.append(descent.step(xs[-1], stage, d.sample(source, xs[-1])))
        out = np.full((68, 2), np.nan)
        out[d.indices] = frame.to_image(xs[-1])
        return out, stage_steps(xs, d.size)

    def _redetect(self, index, image):
        """A fresh start from the face detector's best face (``lost`` when it finds none or the fit fails)."""
        box = detected_box(self.fitter, self.face_detector, image)
        if box is None:
            return FrameFit(index, "lost")
        d = self.detector
        frame, history = d.run(image, box)
        steps = stage_steps(history, d.size)
        landmarks = np.full((68, 2), np.nan)
        landmarks[d.indices] = frame.to_image(history[-1])
        self.previous = None  # no jump features against a face it lost
        try:
            fit = self._fit(index, image, landmarks, steps, "redetected")
        except ValueError:
            return FrameFit(index, "lost")
        if self._refused(fit):
            return FrameFit(index, "lost", failure_probability=fit.failure_probability, features=fit.features)
        return fit

    def _fit(self, index, image, landmarks, detector_steps, status, start=None):
        """The cascade from the detected landmarks (pose-only once the identity settled), or from
        ``start`` (a pose) with ``landmarks`` its anchor (None: its own projected landmarks)."""
        f = self.fitter
        std = self._shape_std
        if self.identity.settled:
            alpha_std = self.identity.mean
            if start is not None:
                pose = start
            else:
                points = self._outline_points(alpha_std)
                defined = landmarks[self._defined]
                rows = np.isfinite(defined).all(axis=1)
                pose = fit_pose(points[rows], defined[rows])
            ran = self._pose_only
        else:
            alpha_std, pose = f.initial_estimate(landmarks)
            ran = self._fitter
        source = None
        if self.adaptive is not None:  # made here, so that the adaptation samples this canonical image again
            c = ran.cascade
            source = c.feature_image(c.frame(pose).warp(image))
        result = ran.fit_from(image, alpha_std * std, pose, landmarks, source=source)
        alpha_std = result.alpha[: self.n_shape] / std
        landmarks = result.initial_landmarks
        fitted = np.full((68, 2), np.nan)
        fitted[self._defined] = result.pose.project(self._shape(alpha_std))
        features = self._features(landmarks, fitted, detector_steps, result, image.shape)
        fit = FrameFit(index, status, raw_pose=result.pose, alpha_std=alpha_std, landmarks=fitted, features=features,
                       detector_steps=detector_steps)
        if self.check is not None:
            fit.failure_probability = float(self.check.probability(features))
        fit._result = result
        fit._source = source  # the canonical image's feature source the fit sampled (adaptation only)
        return fit

    def _outline_points(self, alpha_std):
        """(L, 3) mm: the settled shape's landmark points, the jaw's on its outline at the last pose
        (where the detector puts them: it learned landmarks as annotated)."""
        cached = self._settled_shape
        if cached is None or not np.array_equal(cached[0], alpha_std):
            # Made once per settled shape: its points, vertices and outline candidates (their sides
            # found once on its vertices, as every pick would), and the rows the jaw's picks fill.
            full = np.zeros(self.model.n_components)
            full[: self.n_shape] = alpha_std * self._shape_std
            vertices = self.model.instance(full)
            table = CandidateTable.of(contour_candidates(self.model), vertices)
            row_of = {int(i): r for r, i in enumerate(self._defined)}
            on = np.array([int(i) in row_of for i in table.landmarks], dtype=bool)
            rows = np.array([row_of[int(i)] for i in table.landmarks[on]], dtype=np.int64)
            cached = self._settled_shape = (np.array(alpha_std, dtype=float), self._shape(alpha_std), vertices, table,
                                            on, rows)
        _, points, vertices, table, on, rows = cached
        rotation = self.previous.raw_pose.rotation if self.previous is not None else np.eye(3)
        points = points.copy()
        points[rows] = vertices[table.pick(vertices, rotation)[on]]
        return points

    def _shape(self, alpha_std):
        return self._lm_mean + (self._lm_basis @ alpha_std).reshape(-1, 3)

    def _features(self, detected, fitted, detector_steps, result, shape):
        """The failure check's features (``d3dmm.track.failure.FEATURES``) of one fit."""
        finite = np.isfinite(fitted).all(axis=1)
        known = fitted[finite]
        size = max(float((known.max(axis=0) - known.min(axis=0)).max()), 1.0)
        both = np.isfinite(detected).all(axis=1) & finite
        diff = detected[both] - fitted[both]
        residual = math.sqrt(float(np.einsum("ij,ij->", diff, diff)) / len(diff)) / size if len(diff) else math.nan
        h = result.history_pose
        pose_step = math.dist(h[-1, 1:4], h[-2, 1:4]) if len(h) > 1 else 0.0
        rot_jump = scale_jump = 0.0
        if self.previous is not None and self.previous.raw_pose is not None:
            # trace(R1 R0^T), the cosine of the rotation between them, as the elementwise sum.
            cos = (float(np.einsum("ij,ij->", result.pose.rotation, self.previous.raw_pose.rotation)) - 1) / 2
            rot_jump = math.degrees(math.acos(min(max(cos, -1.0), 1.0)))
            scale_jump = abs(result.pose.log_scale - self.previous.raw_pose.log_scale)
        off = (known < 0).any(axis=1) | (known[:, 0] >= shape[1]) | (known[:, 1] >= shape[0])
        outside = np.count_nonzero(off) / len(off)  # the fraction (np.mean's overhead is most of this line's)
        return np.array([detector_steps[-1], residual, pose_step, rot_jump, scale_jump, detector_steps[0], outside])

    # -- adaptation -------------------------------------------------------------
    def _adapt(self, image, fit):
        """Teach the last stage this frame's confident fit: starts near it, the update that reaches it."""
        if not fit.failure_probability < 0.2:  # only fits the check is sure of (or no check: every fit)
            if self.check is not None:
                return
        c = self._fitter.cascade
        result = fit._result
        frame = c.frame(result.history[0][1])  # the fit's own canonical frame (its start pose's)
        hog = fit._source if fit._source is not None else c.feature_image(frame.warp(image))
        lm_c = frame.to_canonical(result.initial_landmarks[c.landmarks])
        goal = np.concatenate([result.alpha[: self.n_shape] / self.model.std[: self.n_shape],
                               to_canonical_pose(result.pose, frame).vector])
        spread = np.array([0.03, 0.04, 0.04, 0.02, 1.0, 1.0])  # about the last stage's held-out pose error
        constants = self._fitter._constants
        xs, ys = [], []
        for _ in range(self.adapt_samples):
            start = goal.copy()
            start[self.n_shape:] += self._rng.normal(0.0, spread)
            xs.append(c.sample(hog, constants, start, lm_c))
            ys.append(goal[self.n_shape:] - start[self.n_shape:])
        self.adaptive.learn(np.array(xs), np.array(ys))
