"""The tracker's generative path (``d3dmm track --method aam``): an AAM fitted from the last frame's
shape, the head pose from its landmarks on the model's rigid 3D landmarks.

As in the related text (real-time head pose from AAM features and POSIT on a rigid 3D face model):
per frame the AAM fitter (:mod:`d3dmm.aam.fitters`, ``fit(image, initial_shape)``) starts from the
previous frame's fitted shape; the weak-perspective pose is :func:`d3dmm.fit.posefit.fit_pose` of
the model's mean landmarks onto the AAM's points and the perspective one ``cv2.solvePnP`` on them
(:mod:`d3dmm.track.pnp`, in ``d3dmm track``'s JSON). A fit the AAM reports diverged, or whose error
rises above ``ERROR_TIMES`` its running median on the converged frames (its own failure check: the
AAM's objective is a fit-quality score the cascade has not), is re-detected from the face detector's
box through the fitter's landmark detector.

With ``adapt`` the fitter's gradient (update) matrix is adapted to the video
(:mod:`d3dmm.track.aam_adapt`) on every fit that passes that check, about a centre shape: the
fitter's landmark detector run in the box of the AAM's fitted points. The AAM's own points as the
centre, as in the related text, teach it its own drift: on four synthetic videos (seeds 0-3, 200
frames) the mean angle error was 21.0 degrees unadapted, 14.2 so and 7.6 about the detector's
points, and the landmarks were within 0.1 of the face's size on 39, 27 and 75 % of the frames. When
a tracked fit fails, the adaptation starts again from the trained matrices.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from d3dmm.fit.canonical import landmark_box
from d3dmm.fit.posefit import fit_pose
from d3dmm.track.smoothing import PoseFilter
from d3dmm.track.tracker import FrameFit, detected_box, redetector

ERROR_TIMES = 3.0
ERROR_WINDOW = 30


class AAMTracker:
    """Track a face with an AAM.

    Parameters
    ----------
    fitter : Fitter
        Its model's mean landmarks give the rigid 3D face; its face and landmark detectors re-detect.
    aam : d3dmm.aam.model.AAM
        Of the 68 iBUG points.
    method : str
        The AAM fitter (``d3dmm.aam.fitters.FITTERS``).
    smooth : PoseFilter, optional
    iterations : int
        The AAM fitter's at most per level.
    adapt : bool
        Adapt the fitter's update matrix to the video (:class:`d3dmm.track.aam_adapt.AdaptiveUpdate`;
        the ``icia`` fitter only).
    adapt_lam, adapt_pairs : float, int
        Its ridge penalty and antithetic displacement pairs per frame.
    seed : int
        For the adaptation's displacements.
    """

    def __init__(self, fitter, aam, method="icia", smooth=None, iterations=10, adapt=False, adapt_lam=5.0,
                 adapt_pairs=10, seed=0, **options):
        from d3dmm.aam.fitters import make_fitter

        if aam.n_points != 68:
            raise ValueError(f"--aam: an AAM of the 68 iBUG points is needed, this one has {aam.n_points}")
        self.fitter, self.aam = fitter, aam
        # No stop on rising errors: from the last frame's shape the error wanders by a few per cent
        # about its minimum and the fitters' divergence rule (three rises) then fired on 9 of the
        # first 12 frames of the synthetic video although their landmarks were within 0.04-0.09 of
        # the face; the error's jump against its running median judges instead. Ten iterations a
        # level: the start is one frame away.
        self.aam_fitter = make_fitter(method, aam, iterations=iterations, rises=None, **options)
        self.model = fitter.model
        self._defined = self.model.defined_landmarks
        self._points3d = self.model.landmarks()[self._defined]
        self.smooth = smooth if smooth is not None else PoseFilter()
        self.previous = None
        self.face_detector = redetector(fitter)
        self.errors = deque(maxlen=ERROR_WINDOW)
        self.identity = _NoIdentity()
        self.adaptive = None
        if adapt:
            from d3dmm.track.aam_adapt import AdaptiveUpdate

            self.adaptive = AdaptiveUpdate(self.aam_fitter, lam=adapt_lam, pairs=adapt_pairs, seed=seed)
        self.n_shape = 0

    def _shape(self, alpha_std):
        return self._points3d

    def step(self, index, image):
        fit = None
        if self.previous is not None:
            fit = self._fit(index, image, self.previous.landmarks, "tracked")
        if fit is None:
            if self.adaptive is not None and self.adaptive.n_frames:
                # The failure may be the adapted matrix's (learned on an occluded frame, say): the
                # re-detection starts from the trained one, the error's window anew (the adapted fits'
                # errors are lower). On four synthetic videos: 36 lost frames each against 67 without.
                self.adaptive.reset()
                self.errors.clear()
            fit = self._redetect(index, image)
        if fit.status == "lost":
            self.previous = None
            self.smooth.reset()
            return fit
        if fit.status == "redetected":
            self.smooth.reset()
        fit.pose = self.smooth.update(fit.raw_pose)
        self.previous = fit
        return fit

    def _fit(self, index, image, start, status):
        try:
            result = self.aam_fitter.fit(image, start)
        except ValueError:  # the start left the image
            return None
        error = result.errors[-1] if result.errors else np.inf
        failed = result.diverged or (len(self.errors) >= 5 and error > ERROR_TIMES * float(np.median(self.errors)))
        if failed:
            return None
        if self.adaptive is not None:
            self._adapt(image, result.shape)
        self.errors.append(error)
        landmarks = np.asarray(result.shape, dtype=float)
        pose = fit_pose(self._points3d, landmarks[self._defined])
        fit = FrameFit(index, status, raw_pose=pose, alpha_std=np.zeros(0), landmarks=landmarks,
                       failure_probability=float(error))
        return fit

    def _adapt(self, image, shape):
        """Teach the update matrix this frame: about the landmark detector's points in the box of the
        AAM's fitted ``shape`` (68, 2)."""
        try:
            centre = self.fitter.detector.detect(image, landmark_box(shape))
            if np.all(np.isfinite(centre)):
                self.adaptive.learn(image, centre)
        except ValueError:  # a box or fitting frame at the image's edge too small to sample: not learned
            pass

    def _redetect(self, index, image):
        f = self.fitter
        box = detected_box(f, self.face_detector, image)
        if box is None:
            return FrameFit(index, "lost")
        start = f.detector.detect(image, box)
        if not np.all(np.isfinite(start)):
            start = self.aam.start_in_box(box)
        fit = self._fit(index, image, start, "redetected")
        return fit if fit is not None else FrameFit(index, "lost")


class _NoIdentity:
    """The AAM path fits no 3D shape: the rigid mean face throughout."""

    n = 0
    settled = True
    _mean = _m2 = np.zeros(0)

    def state(self):
        return {"frames": 0, "settled": True, "alpha_std": [], "alpha_std_uncertainty": [],
                "note": "--method aam: the model's mean landmarks (a rigid face), no identity"}
