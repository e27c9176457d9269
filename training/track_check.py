"""Learning the tracker's failure check on synthetic tracking fits whose success is known.

Frames of synthetic videos of identities the benchmark's video does not show (seeds
``SEEDS``) are tracked from a previous estimate made from the truth and disturbed by a random
amount (from a little to far off the face; in the frames where the face has left or is covered
the truth is what it was before); a fit succeeded when its landmarks lie within ``SUCCESS_NME``
of the face's size of the true ones. A logistic regression (balanced classes, Newton's method through the Gauss-Newton core) on
the fit's own features (:data:`d3dmm.track.failure.FEATURES`) learns to tell them apart. Built on
first use for the default fitter and cached beside it (about half a minute).
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
from tqdm import tqdm

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.builtin import cache_dir
from d3dmm.track.failure import FEATURES, FailureCheck
from d3dmm.track.tracker import FrameFit, Tracker

from .faces import IdentitySource
from .scene import clutter
from .video import BACKGROUND_STREAM, frame_truth, render_frame, truth_landmarks

SEEDS = (101, 102)
FRAMES_PER_SEED = 150
SUCCESS_NME = 0.08
# Disturbances of the previous estimate, fractions of the face's size (one drawn per frame).
SHIFTS = (0.0, 0.03, 0.08, 0.2, 0.45, 0.8)
RECIPE = 1


def check_path(fitter_path):
    """Where the check for the fitter file ``fitter_path`` is cached."""
    desc = json.dumps([str(fitter_path), SEEDS, FRAMES_PER_SEED, SUCCESS_NME, SHIFTS, RECIPE, list(FEATURES)])
    return cache_dir() / "track" / f"failure-check-{hashlib.sha1(desc.encode()).hexdigest()[:12]}.npz"


def training_fits(fitter, seeds=None, n_frames=None, progress=True):
    """``(features (n, len(FEATURES)), failed (n,) bool)`` of disturbed tracking fits."""
    seeds = SEEDS if seeds is None else seeds
    n_frames = FRAMES_PER_SEED if n_frames is None else n_frames
    model = fitter.model
    rows, labels = [], []
    width, height, ppm = 640, 480, 1.5
    total = len(seeds) * n_frames
    with tqdm(total=total, desc="failure check fits", unit="fit", disable=not progress) as bar:
        for seed in seeds:
            face = IdentitySource(model, seed, 0.45, 0.04).identity(0)
            background = clutter(height, width, np.random.default_rng(np.random.SeedSequence([seed, BACKGROUND_STREAM])))
            rng = np.random.default_rng(seed)
            tracker = Tracker(fitter)
            settled_alpha = face.alpha[: tracker.n_shape] / model.std[: tracker.n_shape]
            last_seen = None
            for i in range(n_frames):
                bar.update()
                truth = frame_truth(i, n_frames, width, height, ppm, seed)
                image = render_frame(model, face, truth, background, width, height, ppm, seed, i)
                lm = truth_landmarks(model, face, truth.pose)
                known = lm[np.isfinite(lm).all(axis=1)]
                visible = bool(np.all((known >= 0) & (known < [width, height]))) and truth.occluder is None
                if visible:
                    last_seen = (truth.pose, lm)
                if last_seen is None:
                    continue
                pose, lm_prev = last_seen
                size = float(np.ptp(lm_prev[np.isfinite(lm_prev).all(axis=1)], axis=0).max())
                shift = rng.choice(SHIFTS) * size * rng.normal(size=2)
                factor = float(np.exp(rng.normal(0.0, 0.05 + 0.3 * (np.linalg.norm(shift) > 0.15 * size))))
                centre = np.nanmean(lm_prev, axis=0)
                disturbed = (lm_prev - centre) * factor + centre + shift
                prev_pose = WeakPerspectivePose(pose.log_scale + np.log(factor), pose.rotvec, pose.tx + shift[0],
                                                pose.ty + shift[1])
                # Half the fits with the identity settled (pose-only), half still learning it.
                tracker.identity = _identity(tracker, settled_alpha if rng.uniform() < 0.5 else None)
                tracker.previous = FrameFit(i - 1, "tracked", raw_pose=prev_pose, landmarks=disturbed)
                try:
                    fit = tracker._fit(i, image, *tracker._follow(image), "tracked")
                except ValueError:
                    continue  # the tracker re-detects without asking the check
                err = np.nanmean(np.linalg.norm(fit.landmarks - lm, axis=1)) / size
                rows.append(fit.features)
                labels.append(not (visible and err < SUCCESS_NME))
    return np.array(rows), np.array(labels)


def _identity(tracker, alpha_std):
    from d3dmm.track.identity import RunningIdentity

    identity = RunningIdentity(tracker.n_shape)
    if alpha_std is not None:
        for _ in range(identity.min_frames + 200):  # settled on the given shape
            identity.add(alpha_std)
    return identity


def learn_check(x, failed, penalty=1.0):
    """A :class:`FailureCheck` from features ``x (n, f)`` and labels ``failed (n,)``.

    Logistic regression with balanced class weights and an L2 penalty on the coefficients, by
    Newton's method (iteratively reweighted least squares) through the project's Gauss-Newton
    core (:mod:`d3dmm.optim.gauss_newton`): each iteration's normal equations are the weighted
    Hessian ``Z^T W Z`` and the gradient ``Z^T w (y - p)``.
    """
    from d3dmm.optim.gauss_newton import GaussianPrior, NormalEquations, State, solve

    failed = np.asarray(failed, dtype=bool)
    if failed.all() or not failed.any():
        raise ValueError(f"failure check: the training fits are all {'failures' if failed.all() else 'successes'}")
    mean, scale = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-9)
    z = np.column_stack([(x - mean) / scale, np.ones(len(x))])
    y = failed.astype(float)
    weight = np.where(failed, 0.5 / failed.mean(), 0.5 / (1 - failed.mean()))

    def terms(state):
        p = 1.0 / (1.0 + np.exp(-(z @ state.x)))
        w = weight * p * (1 - p)
        return NormalEquations(z.T @ (z * w[:, None]), z.T @ (weight * (y - p)))

    precision = np.r_[np.full(x.shape[1], penalty), 0.0]  # the intercept is not penalised
    fit = solve(terms, State(np.zeros(z.shape[1])), iterations=50, tol=1e-10, prior=GaussianPrior(precision))
    coef, intercept = fit.x[:-1], fit.x[-1]
    predicted = (z @ fit.x) > 0
    report = {"fits": int(len(x)), "failed": int(failed.sum()), "train_accuracy": float(np.mean(predicted == failed)),
              "missed_failures": int(np.sum(failed & ~predicted)), "false_alarms": int(np.sum(~failed & predicted)),
              "success_nme": SUCCESS_NME}
    return FailureCheck(coef, intercept, mean, scale, report=report)


def default_check(fitter_path, fitter, progress=True):
    """The cached failure check of a fitter file, built on first use (about half a minute)."""
    path = check_path(fitter_path)
    if path.is_file():
        try:
            return FailureCheck.load(path)
        except ValueError:
            pass  # a corrupt cache entry is rebuilt
    print(f"learning the tracker's failure check (first use, about half a minute); cached in {path}", file=sys.stderr)
    x, failed = training_fits(fitter, progress=progress)
    check = learn_check(x, failed)
    check.save(path)
    return check
