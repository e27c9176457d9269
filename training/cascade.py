"""Learning the discriminative cascade (equations 13-15)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from d3dmm.fit.cascade import Cascade, to_canonical_pose
from d3dmm.fit.features import make_features
from d3dmm.optim.descent import learn

from .photometric import augment
from .regressors import make_learner
from .ridge import group_split
from .streaming import StreamedRows


class CascadeTrainer:
    """Learns a :class:`d3dmm.fit.cascade.Cascade` (scikit-learn estimator shape).

    Each stage is an independent ridge regression from the features at the current
    estimates to the remaining parameter error; after it is learnt it is applied to
    every training sample and the next stage learns from the new features. Stages
    learn from the training identities; held-out identities (``held_out_fraction``,
    never split across augmented copies of one image) choose each stage's lambda and
    stop the cascade when a stage lowers their error by less than ``min_improvement``.

    Parameters
    ----------
    n_stages : int
    n_shape : int
    lambdas : sequence of float
    min_improvement : float
    held_out_fraction : float
    seed : int
    size, canonical_scale, cell_px, n_cells
        The canonical frame and HOG cells (see :class:`d3dmm.fit.cascade.Cascade`).
    features : str
        A kind of :data:`d3dmm.fit.features.FEATURES`: HOG (default) or raw intensity patches
        (``"patches"``) at the projected landmarks.
    updater : str
        A learner of :data:`d3dmm.training.regressors.LEARNERS`: an independent ridge per stage
        (``"ridge"``, default), or, for comparison, the first stage's regressor applied at
        every stage (``"fixed"``, the classic Active Appearance Model update); either stops
        when a stage helps held-out faces by less than ``min_improvement``.
    per_parameter : bool
        Each stage chooses lambda per parameter (see :func:`d3dmm.training.ridge.fit_stage`;
        a parameter keeps the stage's common lambda unless its own lowers its held-out
        error by ``min_improvement``) and updates only the parameters whose held-out
        error it lowers by at least ``min_improvement``; the cascade stops when it lowers
        none. Else one lambda per stage, and the cascade stops when the mean held-out
        error falls by less.
    photometric : bool
        Disturb each sample's canonical image as photographs differ from renders
        (:func:`d3dmm.training.photometric.augment`, seeded per sample).
    n_jobs : int or None
        Threads that bin the training images' gradients (None: one per CPU the process may run on).
    stream_above : int or None
        Stream the training rows (:class:`d3dmm.training.streaming.StreamedRows`: no image's
        gradients held, memory bounded whatever the number of samples) above this many
        samples; 0: always; None: never.
    scratch_dir : str or Path or None
        Where streaming keeps its memory-mapped state (None: the system's temporary directory).
    """

    def __init__(self, n_stages=5, n_shape=20, lambdas=(10.0, 100.0, 1e3, 1e4, 1e5), min_improvement=0.01,
                 held_out_fraction=0.2, seed=0, size=128, canonical_scale=0.6, cell_px=6, n_cells=4,
                 features="hog", updater="ridge", per_parameter=True, photometric=False, n_jobs=None, progress=False,
                 stream_above=2000, scratch_dir=None):
        self.n_stages = n_stages
        self.n_shape = n_shape
        self.lambdas = lambdas
        self.min_improvement = min_improvement
        self.held_out_fraction = held_out_fraction
        self.seed = seed
        self.size = size
        self.canonical_scale = canonical_scale
        self.cell_px = cell_px
        self.n_cells = n_cells
        self.features = features
        self.updater = updater
        self.per_parameter = per_parameter
        self.photometric = photometric
        self.n_jobs = n_jobs
        self.progress = progress
        self.stream_above = stream_above
        self.scratch_dir = scratch_dir

    def fit(self, model, grays, starts, targets, initial_landmarks, groups):
        """Train.

        Parameters
        ----------
        model : MorphableModel
        grays : sequence of (H, W) or (H, W, 3) arrays, uint8 or float in [0, 1]
            One image per training sample (augmented copies may share one array); any
            sequence (e.g. :class:`d3dmm.training.images.SampleImages`, read on access):
            streamed, each is read once, in order.
        starts, targets : list of ((n_shape,) float, WeakPerspectivePose)
            Start and target per sample: shape coefficients in standard deviations and
            the pose in image pixels.
        initial_landmarks : (N, 68, 2) float, px
            The landmarks the start was fitted to.
        groups : (N,) str
            Identity of each sample.

        Returns
        -------
        self
            With ``cascade_``, ``stage_errors_`` (the start first: mean squared parameter
            error, each parameter divided by its spread at the start, on training and
            held-out identities, and per parameter on held-out ones), ``lambdas_`` and
            ``streamed_`` (whether the rows were streamed).
        """
        learner = make_learner(self.updater, lambdas=self.lambdas, per_parameter=self.per_parameter,
                               tolerance=self.min_improvement, seed=self.seed, dtype=np.float32)
        rng = np.random.default_rng(self.seed)
        k = min(self.n_shape, model.n_components)
        cascade = Cascade(k, model.defined_landmarks, [], self.size, self.canonical_scale,
                          make_features(self.features, "[cascade] features", cell_px=self.cell_px, n_cells=self.n_cells))
        constants = cascade.prepare(model)
        frames = [cascade.frame(p0) for _, p0 in starts]

        def canonical(i):
            image = frames[i].warp(grays[i])
            if self.photometric:
                image = augment(image, np.random.default_rng([self.seed, i]))
            return image

        def source(i):
            return cascade.feature_image(canonical(i), compact=True)

        lms, current, goal = [], [], []
        for frame, (a0, p0), (a1, p1), lm in zip(frames, starts, targets, initial_landmarks):
            lms.append(frame.to_canonical(np.asarray(lm)[cascade.landmarks]))
            current.append(np.concatenate([_pad(a0, k), to_canonical_pose(p0, frame).vector]))
            goal.append(np.concatenate([_pad(a1, k), to_canonical_pose(p1, frame).vector]))
        current, goal = np.array(current), np.array(goal)
        train, held = group_split(groups, self.held_out_fraction, rng)
        threads = self.n_jobs or len(os.sched_getaffinity(0))  # OpenCV and numpy release the GIL for most of this
        self.streamed_ = self.stream_above is not None and len(grays) > self.stream_above
        if self.streamed_:
            d = len(cascade.landmarks) * (cascade.features.dim + 2)  # as Cascade.sample's
            rows = StreamedRows(canonical, lambda image: cascade.feature_image(image, compact=True),
                                lambda f, p, i: cascade.sample(f, constants, p, lms[i]), goal, train, held, d,
                                cascade.size, [f"identity {g!r}" for g in groups], self.scratch_dir, n_jobs=threads,
                                progress=self.progress)
            with rows:
                cascade.stages, self.stage_errors_, self.lambdas_ = learn_stages(
                    rows, current, goal, train, held, learner, self.n_stages, self.min_improvement,
                    self.per_parameter, self.progress)
            self.cascade_ = cascade
            return self
        # A sample's canonical image is the same at every stage: bin its gradients once
        # (single-precision integrals, 0.6 MB a sample: about 4 GB for 6500 samples).
        with ThreadPoolExecutor(threads) as pool:
            sources = list(pool.map(source, range(len(grays))))

        def features(current):
            return np.array([cascade.sample(f, constants, p, lm) for f, p, lm in zip(sources, current, lms)],
                            dtype=np.float32)

        cascade.stages, self.stage_errors_, self.lambdas_ = learn_stages(
            features, current, goal, train, held, learner, self.n_stages, self.min_improvement, self.per_parameter,
            self.progress)
        self.cascade_ = cascade
        return self


def learn_stages(features, current, goal, train, held, learner, n_stages, min_improvement=0.01, per_parameter=True,
                 progress=False):
    """Learn a cascade's stages (equations 13-15) by :func:`d3dmm.optim.descent.learn`.

    Parameters
    ----------
    features : callable
        ``features(current (n, p)) -> (n, d)``: the features at the current estimates (or
        their moments, streamed: :class:`d3dmm.training.streaming.StreamedRows`).
    current, goal : (n, p) float
        Start and target parameters per sample.
    train, held : (n,) bool
        Rows that learn, and held-out rows (other identities) that choose lambda and stop.
    learner : training.regressors.RidgeLearner or another learner
    n_stages : int
        At most.
    min_improvement : float
        With ``per_parameter``, a stage updates only the parameters whose held-out error it
        lowers by this fraction, and the cascade stops when it lowers none; else the cascade
        stops when a stage lowers the mean held-out error by less.
    per_parameter : bool
    progress : bool

    Returns
    -------
    stages : list of LinearRegressor
    errors : list of dict
        The start first, then after each stage: mean squared parameter error, each
        parameter divided by its spread at the start, on training and held-out rows, and
        per parameter on held-out ones (``held_out_per_parameter``; ``held_out_rms``: the
        root mean square error per parameter in its own units).
    lambdas : list
        The lambda each stage chose (per parameter with ``per_parameter``).
    """
    stages, errors, lambdas, _ = learn(features, current, goal, train, held, learner, n_stages, min_improvement,
                                       per_parameter, progress=progress, desc="cascade stages")
    return stages, errors, lambdas


def _pad(alpha, k):
    out = np.zeros(k)
    alpha = np.asarray(alpha, dtype=float)[:k]
    out[: len(alpha)] = alpha
    return out
