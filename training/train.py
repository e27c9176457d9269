"""Training a fitter: landmark detector, augmented initialisations, cascade (``d3dmm train``)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from d3dmm.canonical import landmark_box
from d3dmm.config import CascadeConfig
from d3dmm.dataset import Dataset
from d3dmm.fitter import Fitter
from d3dmm.posefit import fit_pose
from d3dmm.sample import load_image_and_landmarks, load_sample
from d3dmm.targets import load_target

from .cascade import CascadeTrainer
from .detector import DetectorTrainer, disturb_box
from .regressors import check_updater


@dataclass(frozen=True, eq=False)
class TrainingImage:
    """What training needs of a sample: its image, landmarks and identity (not its depth)."""

    image: np.ndarray
    landmarks: np.ndarray
    identity: str


def load_training_set(data_dir, targets_dir=None, progress=True):
    """Samples of a data set and their regression targets.

    Parameters
    ----------
    data_dir : str or Path
    targets_dir : str or Path, optional
        Registration results (``d3dmm register``); without it, the synthetic ground truth
        (``alpha`` and ``pose`` in the samples) is used.

    Returns
    -------
    samples : list of TrainingImage
        Depth and ground truth are dropped on loading, so thousands fit in memory.
    targets : list of ((k,) float mm, WeakPerspectivePose)
    """
    from d3dmm.pose import WeakPerspectivePose

    data = Dataset(data_dir, targets_dir)
    samples, targets = [], []
    for entry in tqdm(data.entries, desc="load", unit="sample", disable=not progress):
        file = data.sample_path(entry)
        if targets_dir is not None:
            path = data.target_path(entry)
            if not path.is_file():
                continue  # registration failed for this sample: it has no target
            t = load_target(path)
            targets.append((t.alpha, t.pose))
            samples.append(TrainingImage(*load_image_and_landmarks(file)))
        else:
            sample = load_sample(file)
            if sample.alpha is None or sample.pose is None:
                raise ValueError(f"{entry['file']}: no ground truth; pass the registration targets (--targets)")
            targets.append((sample.alpha, WeakPerspectivePose.from_vector(sample.pose)))
            samples.append(TrainingImage(sample.image, sample.landmarks, sample.identity))
    if not samples:
        raise ValueError(f"{data_dir}: no sample with a target")
    return samples, targets


def initialisations(fitter_model, detector, samples, n, rng, box_scale, box_shift):
    """Augmented starts: per sample, ``n`` disturbed boxes, detected landmarks, mean-shape pose.

    Returns
    -------
    list of (sample index, landmarks (68, 2), WeakPerspectivePose)
    """
    mean_lm = fitter_model.landmarks()
    out = []
    for i, s in enumerate(samples):
        box = landmark_box(s.landmarks[detector.indices])
        for _ in range(n):
            lm = detector.detect(s.image, disturb_box(box, rng, box_scale, box_shift))
            use = detector.indices[np.isin(detector.indices, fitter_model.defined_landmarks)]
            out.append((i, lm, fit_pose(mean_lm[use], lm[use])))
    return out


def train_detector(samples, config=None):
    """Train the landmark detector on training images and their true landmarks.

    Returns
    -------
    detector : LandmarkDetector
    report : dict
        ``detector_stage_errors`` and ``detector_lambdas``.
    """
    c = config or CascadeConfig()
    det = DetectorTrainer(c.detector_stages, c.detector_perturbations, tuple(c.lambdas), c.held_out_fraction, c.seed)
    det.fit([s.image for s in samples], np.array([s.landmarks for s in samples]), [s.identity for s in samples])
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
    rng = np.random.default_rng(c.seed)
    t0 = time.perf_counter()
    if detector is None:
        detector, detector_report = train_detector(samples, c)
    t1 = time.perf_counter()
    starts = initialisations(model, detector, samples, c.augmentations, rng, c.box_scale, c.box_shift)
    t2 = time.perf_counter()
    k = min(c.shape_components, model.n_components)
    trainer = CascadeTrainer(c.stages, k, tuple(c.lambdas), c.min_improvement, c.held_out_fraction, c.seed,
                             features=c.features, updater=c.updater, per_parameter=c.per_parameter,
                             photometric=c.photometric, progress=progress)
    trainer.fit(
        model,
        [samples[i].image for i, _, _ in starts],
        [(np.zeros(k), pose) for _, _, pose in starts],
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
    fitter = Fitter(model, detector, trainer.cascade_, meta={"config": asdict(c), "training": report})
    return fitter, report
