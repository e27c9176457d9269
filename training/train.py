"""Training a fitter: landmark detector, augmented initialisations, cascade (``d3dmm train``)."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
from tqdm import tqdm

from d3dmm.fit.canonical import landmark_box
from d3dmm.io.dataset import Dataset
from d3dmm.fit.fitter import Fitter
from d3dmm.fit.fitter_meta import BoxCorrection, CascadeStart, FitterMeta, TrainingReport
from d3dmm.fit.landmark_fit import cascade_start
from d3dmm.io.sample import load_image_and_landmarks, load_sample
from d3dmm.io.targets import load_target

from .cascade import CascadeTrainer
from .config import CascadeConfig
from .detector import DetectorTrainer, disturb_box
from .images import SampleImages, StoredTrainingImage
from .regressors import check_updater


@dataclass(frozen=True, eq=False)
class TrainingImage:
    """What training needs of a sample: its image, landmarks and identity (not its depth).

    ``path`` is its sample file, where it came from one (:func:`load_training_set`): the
    baselines' lambdas are chosen on the depth read from it (:func:`choose_baseline_lambdas`).
    """

    image: np.ndarray
    landmarks: np.ndarray
    identity: str
    path: object = None


def load_training_set(data_dir, targets_dir=None, progress=True, model=None, hold_images=True):
    """Samples of a data set and their regression targets.

    Parameters
    ----------
    data_dir : str or Path
    targets_dir : str or Path, optional
        Registration results (``d3dmm register``) of this data set; without it, the
        synthetic ground truth (``alpha`` and ``pose`` in the samples) is used.
    model : MorphableModel, optional
        The model the targets will train: targets registered with another model, or with
        more coefficients than it has, are refused.
    hold_images : bool
        Else each sample's image stays in its file, read when asked for
        (:class:`d3dmm.training.images.StoredTrainingImage`): memory does not grow with
        the set (0.9 MB an image held), for sets of tens of thousands.

    Returns
    -------
    samples : list of TrainingImage (or StoredTrainingImage)
        Depth and ground truth are dropped on loading, so thousands fit in memory.
    targets : list of ((k,) float mm, WeakPerspectivePose)
    """
    from d3dmm.io.model_io import model_fingerprint
    from d3dmm.core.pose import WeakPerspectivePose

    data = Dataset(data_dir, targets_dir)
    fingerprint = None if model is None else model_fingerprint(model)
    if targets_dir is not None:
        data.check_targets(fingerprint)
    elif fingerprint is not None:
        check_samples_model(data, fingerprint)
    settings = data.manifest.get("data")
    samples, targets = [], []
    for entry in tqdm(data.entries, desc="load", unit="sample", disable=not progress):
        file = data.sample_path(entry)
        if targets_dir is not None:
            path = data.target_path(entry)
            if not path.is_file():
                continue  # registration failed for this sample: it has no target
            t = load_target(path)
            if t.meta.get("identity") != entry["identity"]:
                raise ValueError(f"{path}: the target of identity {t.meta.get('identity')!r}, but {file} is of "
                                 f"{entry['identity']!r} (targets of another data set?)")
            alpha = t.alpha
        else:
            sample = load_sample(file)
            if sample.alpha is None or sample.pose is None:
                raise ValueError(f"{entry['file']}: no ground truth; pass the registration targets (--targets)")
            _check_sample_of(file, entry, sample.identity, sample.meta.get("made_with"), settings, fingerprint)
            alpha = sample.alpha
        if model is not None and alpha.size > model.n_components:
            raise ValueError(f"{path if targets_dir is not None else file}: {alpha.size} shape coefficients, the model "
                             f"has {model.n_components}")
        if targets_dir is not None:
            targets.append((t.alpha, t.pose))
            image = TrainingImage(*load_image_and_landmarks(file), path=file)
            _check_sample_of(file, entry, image.identity)
        else:
            targets.append((sample.alpha, WeakPerspectivePose.from_vector(sample.pose)))
            image = TrainingImage(sample.image, sample.landmarks, sample.identity, path=file)
        samples.append(image if hold_images else StoredTrainingImage(image.landmarks, image.identity, file))
    if not samples:
        raise ValueError(f"{data_dir}: no sample with a target")
    return samples, targets


def check_samples_model(data, fingerprint):
    """Refuse training on a data set's ground truth with another model than the one it was
    made with: its coefficients are of that model (register the data with this one)."""
    own = data.model_fingerprint()
    if own is not None and own != fingerprint:
        raise ValueError(f"{data.path}: samples made with another model (fingerprint {own}) than the one given "
                         f"({fingerprint}); their ground truth is of that model: pass --targets registered with "
                         "this one")


def _check_sample_of(file, entry, identity, made=None, settings=None, fingerprint=None):
    """Refuse a sample file that is not its manifest entry's: of another identity, or (its
    meta's ``made_with``) of another data set or model, as a file linked from elsewhere is."""
    if identity != entry["identity"]:
        raise ValueError(f"{file}: a sample of identity {identity!r}, but the manifest's entry is of "
                         f"{entry['identity']!r} (a file of another data set?)")
    if not isinstance(made, dict):
        return
    if isinstance(settings, dict) and made.get("data") != settings:
        raise ValueError(f"{file}: made with other [data] settings (seed {made.get('seed')!r}) than its data set's "
                         f"(seed {settings.get('seed')!r}): a file of another data set?")
    if fingerprint is not None and made.get("model") != fingerprint:
        raise ValueError(f"{file}: made with another model (fingerprint {made.get('model')}) than the one given "
                         f"({fingerprint}); pass --targets registered with this one")


def initialisations(fitter_model, detector, samples, n, rng, box_scale, box_shift, n_shape, start, progress=False):
    """Augmented starts: per sample, ``n`` disturbed boxes, detected landmarks, and the
    cascade's start from them (:func:`d3dmm.fit.landmark_fit.cascade_start`, ``start`` a
    :class:`d3dmm.fit.fitter_meta.CascadeStart`).

    Returns
    -------
    list of (sample index, landmarks (68, 2), ((n_shape,) float std, WeakPerspectivePose))
    """
    out = []
    for i, s in enumerate(tqdm(samples, desc="cascade starts", unit="image", disable=not progress)):
        box = landmark_box(s.landmarks[detector.indices])
        image = s.image  # once: it may be read from its file
        for _ in range(n):
            lm = detector.detect(image, disturb_box(box, rng, box_scale, box_shift))
            out.append((i, lm, cascade_start(fitter_model, lm, n_shape, start.kind, start.sigma_mm)))
    return out


def check_training_size(samples, config):
    """Refuse a training set below ``[cascade] min_identities`` or ``min_samples``: with too few
    identities to hold some out, lambda and the stop are chosen on nothing and the fitter
    predicts nonsense."""
    identities = len({s.identity for s in samples})
    if identities < config.min_identities or len(samples) < config.min_samples:
        raise ValueError(f"training set: {identities} identities and {len(samples)} samples; training needs at least "
                         f"{config.min_identities} identities and {config.min_samples} samples "
                         f"([cascade] min_identities, min_samples)")


def train_detector(samples, config=None):
    """Train the landmark detector on training images and their true landmarks.

    Returns
    -------
    detector : LandmarkDetector
    report : dict
        ``detector_stage_errors`` and ``detector_lambdas``.
    """
    c = config or CascadeConfig()
    det = DetectorTrainer(c.detector_stages, c.detector_perturbations, tuple(c.lambdas), c.held_out_fraction, c.seed,
                          stream_above=c.stream_above, n_jobs=len(os.sched_getaffinity(0)))
    det.fit(SampleImages(samples), np.array([s.landmarks for s in samples]), [s.identity for s in samples])
    return det.detector_, {"detector_stage_errors": det.stage_errors_, "detector_lambdas": det.lambdas_}


def train_fitter(model, samples, targets, config=None, progress=True, detector=None, detector_report=None):
    """Train the detector (unless given) and the cascade.

    Parameters
    ----------
    model : MorphableModel
    samples : list of TrainingImage
    targets : list of ((k,) float mm, WeakPerspectivePose)
    config : CascadeConfig, optional
    detector : LandmarkDetector, optional
        Trained already on ``samples`` (:func:`train_detector`), with its ``detector_report``.

    Returns
    -------
    fitter : Fitter
    report : dict
        Stage errors of both learners, lambdas, counts and seconds.
    """
    c = config or CascadeConfig()
    check_updater(c.updater)  # before any work
    check_training_size(samples, c)
    rng = np.random.default_rng(c.seed)
    t0 = time.perf_counter()
    if detector is None:
        if progress:
            print(f"training the landmark detector on {len(samples)} images", file=sys.stderr)
        detector, detector_report = train_detector(samples, c)
    t1 = time.perf_counter()
    k = min(c.shape_components, model.n_components)
    start = CascadeStart(c.start, c.start_sigma_mm)
    starts = initialisations(model, detector, samples, c.augmentations, rng, c.box_scale, c.box_shift, k, start,
                             progress=progress)
    t2 = time.perf_counter()
    trainer = CascadeTrainer(c.stages, k, tuple(c.lambdas), c.min_improvement, c.held_out_fraction, c.seed,
                             features=c.features, updater=c.updater, per_parameter=c.per_parameter,
                             photometric=c.photometric, progress=progress, stream_above=c.stream_above)
    trainer.fit(
        model,
        SampleImages(samples, [i for i, _, _ in starts]),
        [first for _, _, first in starts],
        [(targets[i][0][:k] / model.std[:k], targets[i][1]) for i, _, _ in starts],
        np.array([lm for _, lm, _ in starts]),
        [samples[i].identity for i, _, _ in starts],
    )
    t3 = time.perf_counter()
    report = {
        **(detector_report or {}),
        "cascade_stage_errors": trainer.stage_errors_, "cascade_lambdas": trainer.lambdas_,
        "samples": len(samples), "augmented_samples": len(starts),
        "detector_seconds": t1 - t0, "initialisation_seconds": t2 - t1, "cascade_seconds": t3 - t2,
    }
    meta = FitterMeta(start=start, training=TrainingReport.from_report(report), config=asdict(c))
    return Fitter(model, detector, trainer.cascade_, meta), report


def train_complete_fitter(model, samples, targets, config, baselines=(), progress=True, box_correction_images=100):
    """:func:`train_fitter`, then what a fitter file holds besides its learners: each face
    detector's box correction (:func:`d3dmm.training.box_correction.learn_box_corrections`,
    for photographs) and the baselines' lambdas (:func:`choose_baseline_lambdas`, for
    ``d3dmm evaluate``), both chosen on the same samples (``d3dmm train``).

    Parameters
    ----------
    model : MorphableModel
    samples : list of TrainingImage
        With their files (:func:`load_training_set`).
    targets : list of ((k,) float mm, WeakPerspectivePose)
    config : Config
        ``[cascade]`` trains the fitter; ``[evaluation]`` sets the lambda choice.
    baselines : sequence of type
        The regularised method classes whose lambdas to choose
        (:func:`d3dmm.training.methods.registry.regularised_methods`; none: no lambdas). Each
        of ``[evaluation] lambda_samples`` samples is fitted by each with every value of its
        grid and scored against its depth.

    box_correction_images : int
        Renders the box corrections are learned on (the default fitter's first use takes fewer).

    Returns
    -------
    fitter : Fitter
    report : dict
        :func:`train_fitter`'s, with ``box_corrections``, ``baseline_lambdas`` (empty without
        ``baselines``) and their seconds (``box_correction_seconds``, ``lambda_seconds``).
    """
    from .box_correction import learn_box_corrections

    fitter, report = train_fitter(model, samples, targets, config.cascade, progress=progress)
    t0 = time.perf_counter()
    corrections = learn_box_corrections(samples, n_images=box_correction_images, seed=config.cascade.seed)
    t1 = time.perf_counter()
    lambdas = choose_baseline_lambdas(model, samples, targets, fitter.detector, config, baselines, progress)
    t2 = time.perf_counter()
    fitter.meta = replace(fitter.meta, box_corrections={k: BoxCorrection.from_dict(v, f"box_corrections.{k}")
                                                        for k, v in corrections.items()},
                          lambdas={k: v["lambda"] for k, v in lambdas.items()})
    report = {**report, "box_corrections": corrections, "baseline_lambdas": lambdas,
              "box_correction_seconds": t1 - t0, "lambda_seconds": t2 - t1}
    return fitter, report


# The random stream of the lambda choice at train time (a cross-validation fold draws its
# selection from ``[seed, fold]``, so a fold's numbers do not depend on it).
LAMBDA_STREAM = 13


def lambda_selection(model, files, detector, config, rng):
    """Training samples to choose the baselines' lambdas on, each with the landmarks the
    detector finds in a disturbed box round its true ones (as a test sample gets its start).

    Parameters
    ----------
    model : MorphableModel
    files : list of path
        The training samples' files; only the chosen ones are read, with their depth.
    detector : LandmarkDetector
    config : Config
        ``[evaluation] lambda_samples`` samples are chosen, their boxes disturbed by up to
        ``[cascade] box_scale`` and ``box_shift``.
    rng : numpy.random.Generator
        Draws the samples, then each one's box.

    Returns
    -------
    list of (d3dmm.evaluation.protocol.SampleScorer, (68, 2) float px)
    """
    from d3dmm.evaluation.protocol import SampleScorer

    c = config.cascade
    pick = rng.choice(len(files), min(config.evaluation.lambda_samples, len(files)), replace=False)
    selection = []
    for i in pick:
        s = load_sample(files[i])
        lm = detector.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
        selection.append((SampleScorer(model, s), lm))
    return selection


def choose_baseline_lambdas(model, samples, targets, detector, config, methods, progress=False):
    """Each regularised baseline's lambda, chosen on the fitter's training samples as a
    cross-validation fold chooses it on its training identities
    (:meth:`d3dmm.training.methods.base.RegularisedMethod.fit`, on a
    :func:`lambda_selection` drawn from ``[evaluation] seed`` and ``LAMBDA_STREAM``), for
    ``d3dmm evaluate`` to score the baselines with (:attr:`FitterMeta.lambdas`).

    Parameters
    ----------
    model : MorphableModel
    samples : list of TrainingImage
        With their files (:func:`load_training_set`).
    targets : list of ((k,) float mm, WeakPerspectivePose)
    detector : LandmarkDetector
        The fitter's.
    config : Config
    methods : sequence of type
        :class:`d3dmm.training.methods.base.RegularisedMethod` subclasses
        (:func:`d3dmm.training.methods.registry.regularised_methods`).

    Returns
    -------
    dict
        Method name to ``{"lambda": float, "grid": list of float, "face_rmse_mm": list of
        float}``: the value chosen, the values tried and each one's mean face RMSE (mm).
    """
    from .methods.base import TrainingSet

    if not methods:
        return {}
    if any(s.path is None for s in samples):
        raise ValueError("choosing the baselines' lambdas: the training samples need their files (load_training_set)")
    rng = np.random.default_rng([config.evaluation.seed, LAMBDA_STREAM])
    selection = lambda_selection(model, [s.path for s in samples], detector, config, rng)
    training = TrainingSet(model, samples, targets, config, detector, selection=selection)
    out = {}
    for cls in tqdm(methods, desc="baseline lambdas", disable=not progress):
        method = cls(model, config).fit(training)
        out[cls.name] = {"lambda": float(method.lambda_), "grid": [float(v) for v in getattr(config.evaluation, cls.grid)],
                         "face_rmse_mm": method.lambda_scores_}
    return out
