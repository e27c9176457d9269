"""The fitting-method interface every method of the evaluation implements.

A method is built from a model and the config, learns from training samples with
:meth:`FittingMethod.fit` (scikit-learn's shape: it returns ``self``, learned state in
attributes ending in ``_``) and fits one image from a starting estimate with
:meth:`FittingMethod.fit_image`, which returns a :class:`d3dmm.fit.result.FitResult`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from d3dmm.fit.result import FitResult


@dataclass(frozen=True, eq=False)
class Start:
    """A starting estimate for one image.

    Attributes
    ----------
    landmarks : (68, 2) float, px
        Initial landmarks (NaN where unknown): the fold's landmark detector's, the same
        for every method.
    alpha : (k,) float, mm, optional
        A previous shape (a warm start), or, for a method with ``needs_target``, the
        sample's registration target.
    pose : WeakPerspectivePose, optional
        Likewise.
    """

    landmarks: np.ndarray
    alpha: np.ndarray | None = None
    pose: object = None


@dataclass(eq=False)
class TrainingSet:
    """What a method may learn from: the training identities of a fold.

    Attributes
    ----------
    model : MorphableModel
    images : list of training.train.TrainingImage
        Image, true 2D landmarks and identity per training sample.
    targets : list of ((k,) float mm, WeakPerspectivePose)
        The registration targets (or the synthetic ground truth) of ``images``.
    config : d3dmm.training.config.Config
    detector : d3dmm.fit.detector.LandmarkDetector
        The landmark detector learned from ``images`` (it gives every method's start).
    detector_report : dict
        Its stage errors and lambdas.
    selection : list of (d3dmm.evaluation.protocol.SampleScorer, (68, 2) float)
        Some training samples with the detector's landmarks, for a method that chooses
        its regularisation by the face RMSE it reaches (:func:`choose_by_face_rmse`).
    shared : dict
        What one method learned and another builds on, by method name (``ours+mff``
        refines the cascade ``ours`` trained).
    """

    model: object
    images: list
    targets: list
    config: object
    detector: object = None
    detector_report: dict = field(default_factory=dict)
    selection: list = field(default_factory=list)
    shared: dict = field(default_factory=dict)


class FittingMethod:
    """Base class: a method that learns nothing and fits nothing until a subclass says how.

    Class attributes
    ----------------
    name : str
        The registry name (``[evaluation] methods``).
    label : str
        For figures.
    needs_target : bool
        The method reads the sample's registration target from its start (an oracle).
    in_figure : bool
        Its fits are kept per fold and drawn in the sample panel.
    split_error : bool
        Its error is split into shape and pose on synthetic ground truth (two renders more).
    slow : bool
        Slow per fit: the evaluation scores it on ``[evaluation] slow_subset`` test samples only.
    joint : bool
        Fits K images of one face together (:class:`d3dmm.training.methods.joint.JointMethod`):
        scored only with ``[evaluation] joint_views`` K >= 2.
    """

    name = ""
    label = ""
    needs_target = False
    in_figure = False
    split_error = False
    slow = False
    joint = False

    def __init__(self, model, config):
        self.model = model
        self.config = config

    @classmethod
    def unavailable(cls):
        """Why the method cannot run here (a missing optional package), or None."""
        return None

    def fit(self, samples):
        """Learn from a :class:`TrainingSet`; returns ``self``. The default learns nothing."""
        return self

    def from_fitter(self, fitter):
        """Take what a trained :class:`d3dmm.fit.fitter.Fitter` knows, for scoring without a
        training set (``d3dmm evaluate``); returns ``self``. The default needs nothing."""
        return self

    def fit_image(self, image, start):
        """Fit one image from a :class:`Start`; returns a :class:`d3dmm.fit.result.FitResult`."""
        raise NotImplementedError(f"method {self.name!r}: fit_image is not implemented")

    def result(self, alpha, pose, start):
        """A :class:`FitResult` of this method from its shape (mm) and pose."""
        return FitResult(alpha, pose, self.model, start.landmarks, method=self.name)


class RegularisedMethod(FittingMethod):
    """A method with one regularisation weight, chosen on the training folds.

    ``fit`` takes the value of ``[evaluation] <grid>`` whose fits of the training set's
    selection samples have the lowest mean face RMSE (``lambda_``, every value's score in
    ``lambda_scores_``); without a training set, ``from_fitter`` takes the lambda chosen so
    on the fitter's training set (its metadata's ``lambdas[name]``, written by ``d3dmm
    train``), or the middle of the grid for a fitter that records none (``lambda_scores_``
    None either way). A subclass sets ``grid`` and implements
    ``fit_with(landmarks, image_shape, value) -> (alpha, pose)``.
    """

    grid = ""  # the [evaluation] key of the values tried

    def fit_with(self, landmarks, image_shape, value):
        raise NotImplementedError(f"method {self.name!r}: fit_with is not implemented")

    def fit(self, samples):
        self.lambda_, self.lambda_scores_ = choose_by_face_rmse(getattr(self.config.evaluation, self.grid),
                                                                self.fit_with, samples.selection, self.model)
        return self

    def from_fitter(self, fitter):
        grid = getattr(self.config.evaluation, self.grid)
        self.lambda_ = float(fitter.meta.lambdas.get(self.name, grid[len(grid) // 2]))
        self.lambda_scores_ = None
        return self

    def fit_image(self, image, start):
        return self.result(*self.fit_with(start.landmarks, image.shape[:2], self.lambda_), start)


def posed(model, sample, alpha, pose):
    """A fit's vertices ``(n, 3)`` in the sample's camera frame, mm."""
    return pose.to_camera(model.instance(alpha), sample.pixels_per_mm)


def choose_by_face_rmse(grid, fit, selection, model):
    """The value of ``grid`` whose fits of the selection samples have the lowest mean face RMSE.

    Parameters
    ----------
    grid : sequence of float
    fit : callable ``(landmarks, image_shape, value) -> (alpha, pose)``
    selection : list of (SampleScorer, (68, 2) landmarks)
    model : MorphableModel

    Returns
    -------
    value : float
    scores : list of float
        Mean face RMSE (mm) per grid value.
    """
    scores = []
    for value in grid:
        errors = [scorer.score(posed(model, scorer.sample, *fit(lm, scorer.sample.image.shape[:2], value))).face
                  for scorer, lm in selection]
        scores.append(float(np.mean(errors)))
    return float(grid[int(np.argmin(scores))]), scores
