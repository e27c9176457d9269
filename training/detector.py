"""Training the 2D landmark detector (supervised descent) on synthetic images."""

from __future__ import annotations

import numpy as np

from d3dmm.fit.canonical import box_frame, check_image, landmark_box
from d3dmm.fit.detector import LandmarkDetector
from d3dmm.fit.features import Features
from d3dmm.optim.descent import learn

from .regressors import RidgeLearner
from .ridge import group_split
from .streaming import StreamedRows


def disturb_box(box, rng, scale=0.1, shift=0.1):
    """A face box scaled by up to +-``scale`` and shifted by up to +-``shift`` of its size."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    cx = (x0 + x1) / 2 + rng.uniform(-shift, shift) * w
    cy = (y0 + y1) / 2 + rng.uniform(-shift, shift) * h
    f = 1 + rng.uniform(-scale, scale)
    return (cx - f * w / 2, cy - f * h / 2, cx + f * w / 2, cy + f * h / 2)


class DetectorTrainer:
    """Learns a :class:`d3dmm.fit.detector.LandmarkDetector` (scikit-learn estimator shape).

    Parameters
    ----------
    n_stages : int
    perturbations : int
        Disturbed boxes per training image.
    lambdas : sequence of float
        Ridge weights tried per stage (chosen on held-out identities).
    seed : int
    stream_above : int or None
        Stream the training rows (:class:`d3dmm.training.streaming.StreamedRows`: no crop or
        feature matrix held, memory flat in the number of images) above this many disturbed
        boxes; 0: always; None: never.
    scratch_dir : str or Path or None
        Where streaming keeps its state (None: the system's temporary directory).
    n_jobs : int
        Threads that warp and describe a chunk, streamed.
    """

    def __init__(self, n_stages=4, perturbations=4, lambdas=(10.0, 100.0, 1e3, 1e4, 1e5), held_out_fraction=0.2,
                 seed=0, size=96, margin=16, cell_px=6, n_cells=4, stream_above=None, scratch_dir=None, n_jobs=1):
        self.n_stages = n_stages
        self.perturbations = perturbations
        self.lambdas = lambdas
        self.held_out_fraction = held_out_fraction
        self.seed = seed
        self.size = size
        self.margin = margin
        self.cell_px = cell_px
        self.n_cells = n_cells
        self.stream_above = stream_above
        self.scratch_dir = scratch_dir
        self.n_jobs = n_jobs

    def fit(self, images, landmarks, identities):
        """Train on images with true landmarks.

        Parameters
        ----------
        images : sequence of (H, W) or (H, W, 3) arrays
            Read once each, in order (a :class:`d3dmm.training.images.SampleImages` reads them from their files).
        landmarks : (N, 68, 2) float, px; NaN where undefined
        identities : (N,) str

        Returns
        -------
        self
            With ``detector_``, ``stage_errors_`` (train and held-out mean landmark error in
            canonical px per stage, the start first) and ``lambdas_``. Stages are fitted on
            the training identities; the held-out ones (``held_out_fraction`` of them) choose
            each stage's lambda. ``streamed_``: whether the rows were streamed.
        """
        rng = np.random.default_rng(self.seed)
        landmarks = np.asarray(landmarks, dtype=float)
        indices = np.flatnonzero(np.isfinite(landmarks[:, :, 0]).all(axis=0))
        if len(indices) < 4:
            raise ValueError("detector: fewer than 4 landmarks are defined in every training image")
        frames, truths, groups = [], [], []
        for lm, ident in zip(landmarks, identities):
            for _ in range(self.perturbations):
                frames.append(box_frame(disturb_box(landmark_box(lm[indices]), rng), self.size, self.margin))
                truths.append(frames[-1].to_canonical(lm[indices]))
                groups.append(ident)
        truths = np.array(truths)
        # The start is where the mean shape sits in an undisturbed box.
        base = np.array([box_frame(landmark_box(lm[indices]), self.size, self.margin).to_canonical(lm[indices])
                         for lm in landmarks])
        mean_shape = base.mean(axis=0)
        n = len(truths)
        start = np.repeat(mean_shape[None], n, axis=0).reshape(n, -1)  # flat: (n, 2L)
        train, held = group_split(groups, self.held_out_fraction, rng)
        detector = LandmarkDetector(indices, mean_shape, [], self.size, self.margin,
                                    Features(self.cell_px, self.n_cells))

        # Stages learn from the training identities only; the held-out ones choose lambda
        # and report honestly how a stage does on faces it never saw. Every stage is kept
        # (no held-out stop), errors in landmark px rather than the descent's scaled units.
        def descend(features):
            return learn(features, start, truths.reshape(n, -1), train, held,
                         RidgeLearner(self.lambdas, seed=self.seed), self.n_stages, min_improvement=None,
                         per_parameter=False, scale=np.ones(start.shape[1]))

        self.streamed_ = self.stream_above is not None and n > self.stream_above
        if self.streamed_:
            def crop(j):  # an image's crops are consecutive: a stored image is read once for them (images.py)
                return frames[j].warp(check_image(images[j // self.perturbations]))

            rows = StreamedRows(crop, detector.features.source, lambda f, c, j: detector.sample(f, c.reshape(-1, 2)),
                                truths.reshape(n, -1), train, held, len(indices) * detector.features.dim, self.size,
                                [f"image {j // self.perturbations}'s box {j % self.perturbations}, identity {g!r}"
                                 for j, g in enumerate(groups)],
                                self.scratch_dir, n_jobs=self.n_jobs, dtype=np.float64)
            with rows:
                detector.stages, _, self.lambdas_, history = descend(rows)
        else:
            grays = []
            for k, img in enumerate(images):
                img = check_image(img)
                grays.extend(f.warp(img) for f in frames[k * self.perturbations : (k + 1) * self.perturbations])

            def features(current):
                return np.array([detector.sample(detector.features.source(g), c.reshape(-1, 2))
                                 for g, c in zip(grays, current)])

            detector.stages, _, self.lambdas_, history = descend(features)
        self.detector_ = detector
        self.stage_errors_ = [self._errors(c.reshape(truths.shape), truths, train, held) for c in [start, *history]]
        return self

    @staticmethod
    def _errors(current, truths, train, held):
        e = np.linalg.norm(current - truths, axis=2).mean(axis=1)
        return {"train_px": float(e[train].mean()), "held_out_px": float(e[held].mean())}
