"""The whole TOML configuration: the sections read by training, and the one strict reader of a file.

``[data]``, ``[cascade]``, ``[evaluation]``, ``[mff]`` and ``[aam]`` are defined here, ``[model]`` in
``d3dmm.config`` and ``[registration]`` in ``d3dmm.registration.config``; :class:`Config` holds
all seven, and :func:`load_config` reads a file strictly (see ``d3dmm.config.read_sections``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from d3dmm.config import (ModelConfig, check_at_most, check_lambdas, check_positive, check_seed, check_within,
                          read_sections, read_toml)
from d3dmm.registration.config import RegistrationConfig

DEFECT_LEVELS = ("none", "typical", "hard")
LANDMARK_CONVENTIONS = ("vertices", "annotated")


# The documented maxima of counts (README "Configuration"), per section and key.
MAXIMA = {"data": {"identities": 100_000, "samples_per_identity": 100, "samples": 1_000_000},
          "cascade": {"stages": 100, "detector_stages": 100, "augmentations": 100, "detector_perturbations": 100,
                      "shape_components": 1000, "min_identities": 100_000, "min_samples": 1_000_000},
          "evaluation": {"folds": 100, "lambda_samples": 100_000, "bootstrap": 100_000, "register_jobs": 256,
                         "fold_jobs": 256, "slow_subset": 1_000_000, "joint_views": 100},
          "mff": {"shape_components": 1000, "albedo_components": 1000, "vertices": 1_000_000},
          "aam": {"levels": 6, "shape_components": 1000, "appearance_components": 1000, "cootes_perturbations": 100,
                  "iterations": 1000}}


def check_maxima(section, where, obj):
    """Refuse every count of ``section`` above its documented maximum (``MAXIMA``)."""
    for key, most in MAXIMA[section].items():
        if hasattr(obj, key):
            check_at_most(where, key, getattr(obj, key), most)


# The documented range of each numeric [data] key that has one.
_DATA_RANGES = {"height": (64, 8192), "width": (64, 8192), "pixels_per_mm": (0.05, 20.0), "scale_jitter": (0.0, 0.5),
                "yaw_deg": (0.0, 90.0), "pitch_deg": (0.0, 90.0), "roll_deg": (0.0, 180.0),
                "annotator_jitter": (0.0, 0.5), "annotator_bias": (0.0, 0.5), "specular": (0.0, 1.0),
                "albedo_detail": (0.0, 0.5), "depth_noise_mm": (0.0, 10.0), "detail_mm": (0.0, 10.0)}


@dataclass
class DataConfig:
    """``[data]``: the synthetic data set."""

    identities: int = 20
    samples_per_identity: int = 3
    seed: int = 0
    height: int = 480
    width: int = 640
    pixels_per_mm: float = 1.8
    scale_jitter: float = 0.08  # relative spread of the per-sample scale
    yaw_deg: float = 30.0  # poses are uniform within +- these
    pitch_deg: float = 15.0
    roll_deg: float = 10.0
    depth_noise_mm: float = 0.3
    defects: str = "typical"  # "none", "typical" (5-30% of face pixels invalid) or "hard" (30-40%)
    detail_mm: float = 0.45  # RMS of the fine detail the model cannot express
    # "annotated": as people annotate (training/annotation.py): the jaw on the face's visible
    # outline, the brows on the eyebrow's upper edge, the nose bridge on the ridge as seen, plus
    # the annotator's error; "vertices": each landmark is its model vertex projected.
    landmarks: str = "annotated"
    # "annotated": the annotator's random error per point and image, and systematic offset per
    # point (one per data set), standard deviations in outer-eye-corner distances (our choice).
    annotator_jitter: float = 0.015
    annotator_bias: float = 0.02
    # What a matte, shadowless world spares an analysis-by-synthesis fitter: highlights
    # (strength; 0: none), cast shadows, and albedo detail the albedo model cannot express
    # (relative RMS of a fine texture, and per-person eyebrow height and thickness; 0: none).
    specular: float = 0.25
    shadows: bool = True
    albedo_detail: float = 0.04
    previews: bool = False
    compress: bool = False  # zip-compress sample files (smaller, slower)
    # A view plan: [yaw_deg, pitch_deg] of each of V views (roll 0), e.g. [[0, 0], [-30, 0], [30, 0]];
    # an identity's sample j takes view j % V instead of a random pose (empty: random poses).
    views: list = field(default_factory=list, metadata={"items": "pairs"})

    def validate(self, where):
        for key in ("identities", "samples_per_identity", "height", "width"):
            check_positive(where, key, getattr(self, key))
        if self.height < 64 or self.width < 64:
            raise ValueError(f"{where} height/width: expected at least 64 px, got {self.height}x{self.width}")
        check_positive(where, "pixels_per_mm", self.pixels_per_mm)
        for key in ("scale_jitter", "yaw_deg", "pitch_deg", "roll_deg", "depth_noise_mm", "detail_mm"):
            if getattr(self, key) < 0:
                raise ValueError(f"{where} {key}: expected a value >= 0, got {getattr(self, key)}")
        for key, (low, high) in _DATA_RANGES.items():
            check_within(where, key, getattr(self, key), low, high)
        if self.landmarks not in LANDMARK_CONVENTIONS:
            raise ValueError(f"{where} landmarks: expected one of {', '.join(LANDMARK_CONVENTIONS)}, got {self.landmarks!r}")
        if self.defects not in DEFECT_LEVELS:
            raise ValueError(f"{where} defects: expected one of {DEFECT_LEVELS}, got {self.defects!r}")
        check_maxima("data", where, self)
        check_at_most(where, "identities * samples_per_identity", self.identities * self.samples_per_identity,
                      MAXIMA["data"]["samples"])
        check_seed(where, "seed", self.seed)
        check_views(where, self.views, self.samples_per_identity)


def check_views(where, views, samples_per_identity):
    """Refuse a view plan that is not V pairs (yaw, pitch) within +-90 degrees, or whose V does not
    divide ``samples_per_identity`` (each identity takes the plan's views in turn, whole)."""
    if not views:
        return
    check_at_most(where, "views", len(views), MAXIMA["data"]["samples_per_identity"])
    for v, (yaw, pitch) in enumerate(views):
        if not (-90.0 <= yaw <= 90.0 and -90.0 <= pitch <= 90.0):
            raise ValueError(f"{where} views: view {v} [yaw, pitch] = [{yaw:g}, {pitch:g}]: expected both within "
                             "[-90, 90] degrees")
    if samples_per_identity % len(views):
        raise ValueError(f"{where} views: {len(views)} views, but samples_per_identity = {samples_per_identity}: "
                         "expected a multiple of the number of views (each identity takes the views in turn)")


def data_settings(data):
    """``[data]`` as a data set records it (manifest, samples' ``made_with``): without ``views``
    when there is no view plan, so a data set made before the key, or without a plan, is still
    this config's."""
    settings = dataclasses.asdict(data)
    if not settings["views"]:
        del settings["views"]
    return settings


@dataclass
class CascadeConfig:
    """``[cascade]``: the landmark detector and the discriminative cascade."""

    stages: int = 5  # at most; training stops when a stage helps held-out faces by less than min_improvement
    shape_components: int = 20  # shape coefficients regressed (standard deviations)
    # The cascade's start: the landmark fit's shape and pose with the jaw on the model's outline
    # (for landmarks annotated as people do), "landmark_fit" (fixed vertices) or "mean_shape".
    start: str = "landmark_contour_fit"
    start_sigma_mm: float = 6.0  # landmark noise on the face (mm) that weighs the start's shape prior (annotated: biased)
    augmentations: int = 5  # disturbed face boxes (initialisations) per training image
    box_scale: float = 0.1  # boxes are scaled by up to +- this
    box_shift: float = 0.1  # and shifted by up to +- this of their size
    min_improvement: float = 0.01
    held_out_fraction: float = 0.2  # identities that choose lambda and stop the cascade
    lambdas: list = field(default_factory=lambda: [0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0])
    features: str = "hog"  # a kind of d3dmm.fit.features.FEATURES: "hog", or "patches" (raw intensity cells)
    updater: str = "ridge"  # "ridge" (one per stage), or "fixed" (the first stage's, repeated: AAM-style)
    per_parameter: bool = True  # lambda and the stop per parameter (else one lambda and one stop per stage)
    photometric: bool = False  # disturb the cascade's training images as photos differ from renders
    # Stream the cascade's training rows above this many augmented samples, and the landmark
    # detector's above this many disturbed boxes (memory bounded: no image's gradients or crops
    # held, moments instead of the feature matrix); 0: always.
    stream_above: int = 2000
    detector_stages: int = 4
    detector_perturbations: int = 4
    min_identities: int = 5  # training refuses fewer (the held-out identities choose lambda and the stop)
    min_samples: int = 10
    seed: int = 0

    def validate(self, where):
        for key in ("stages", "shape_components", "augmentations", "detector_stages", "detector_perturbations",
                    "min_identities", "min_samples"):
            check_positive(where, key, getattr(self, key))
        from d3dmm.fit.landmark_fit import START_KINDS

        if self.start not in START_KINDS:
            raise ValueError(f"{where} start: expected one of {', '.join(START_KINDS)}, got {self.start!r}")
        if not self.start_sigma_mm > 0:
            raise ValueError(f"{where} start_sigma_mm: expected a value > 0, got {self.start_sigma_mm}")
        if not 0 < self.held_out_fraction < 1:
            raise ValueError(f"{where} held_out_fraction: expected a value in (0, 1), got {self.held_out_fraction}")
        check_lambdas(where, "lambdas", self.lambdas)
        check_maxima("cascade", where, self)
        check_seed(where, "seed", self.seed)
        from d3dmm.fit.features import FEATURES

        if self.features not in FEATURES:
            raise ValueError(f"{where} features: expected one of {', '.join(FEATURES)}, got {self.features!r}")
        # The updater is checked against training.regressors.LEARNERS where it is learned.
        if self.stream_above < 0:
            raise ValueError(f"{where} stream_above: expected a sample count >= 0 (0: always stream), "
                             f"got {self.stream_above}")


@dataclass
class EvaluationConfig:
    """``[evaluation]``: identity-disjoint cross-validation."""

    # Methods scored, by registry name (training.methods.registry); empty: every one that can run here.
    methods: list = field(default_factory=list, metadata={"items": str})
    folds: int = 10
    seed: int = 0
    # px^2, chosen per fold (annotated landmarks are biased: they want more weight on the prior
    # than exact ones, whose best was 4-64)
    landmark_lambdas: list = field(default_factory=lambda: [16.0, 64.0, 256.0, 1024.0, 4096.0])
    eos_lambdas: list = field(default_factory=lambda: [10.0, 30.0, 100.0, 300.0, 1000.0])  # eos's lambda_identity grid
    lambda_samples: int = 40  # training samples that choose the baselines' lambdas in each fold
    bootstrap: int = 1000  # resamples of the test identities for the ratios' confidence intervals
    register_jobs: int = 2
    # Methods slow per fit (analysis-by-synthesis: mff, ours+mff) are scored on this many test
    # samples, one fixed random subset (0: every sample); ratios against them use the same subset.
    slow_subset: int = 300
    fold_jobs: int = 1  # folds run at once, each in its own process with one thread
    # Where every method's test landmarks come from, by the names `d3dmm fit --landmarker` uses:
    # "ours" (the fold's landmark detector), "dlib" (dlib's 68-point predictor in the same box),
    # "aam" (an AAM built per fold from the training images, [aam], started in the same box).
    landmarker: str = "ours"
    # K >= 2: the joint methods (ours_joint, landmark_joint, mff_joint) are scored too, each on
    # sets of K test samples of one identity fitted together (1: none, the runs of before).
    joint_views: int = 1

    def validate(self, where):
        if self.folds < 2:
            raise ValueError(f"{where} folds: expected at least 2, got {self.folds}")
        check_lambdas(where, "landmark_lambdas", self.landmark_lambdas)
        check_positive(where, "lambda_samples", self.lambda_samples)
        check_positive(where, "bootstrap", self.bootstrap)
        check_lambdas(where, "eos_lambdas", self.eos_lambdas)
        check_positive(where, "register_jobs", self.register_jobs)
        check_positive(where, "fold_jobs", self.fold_jobs)
        check_positive(where, "joint_views", self.joint_views)
        if self.slow_subset < 0:
            raise ValueError(f"{where} slow_subset: expected 0 (every sample) or a positive count, got {self.slow_subset}")
        if self.landmarker not in LANDMARKERS:
            raise ValueError(f"{where} landmarker: expected one of {', '.join(LANDMARKERS)}, got {self.landmarker!r}")
        check_maxima("evaluation", where, self)
        check_seed(where, "seed", self.seed)


LANDMARKERS = ("ours", "dlib", "aam")


@dataclass
class AAMConfig:
    """``[aam]``: an active appearance model (``d3dmm aam``; ``[evaluation] landmarker = "aam"``)."""

    levels: int = 3  # pyramid levels (each half the last's resolution)
    reference_size: float = 100.0  # the mean shape's landmark box's larger side in the reference frame, px
    shape_components: int = 20
    appearance_components: int = 40
    appearance: str = "pca"  # the appearance model (training.aam.appearance): "pca", "ppca" or "bppca"
    features: str = "grey"  # "grey" (normalised grey levels) or "igo" (image gradient orientations)
    fitter: str = "simultaneous"  # the fitter the AAM's landmarker runs (icia, simultaneous, forward_additive, cootes)
    iterations: int = 30  # at most, per level
    starts: int = 9  # starts tried at the coarsest level (the box's, then shifted round it; d3dmm.aam.fitters)
    cootes: bool = True  # learn the Cootes et al. (1998) update (the cootes fitter needs it)
    cootes_perturbations: int = 10  # displaced starts per training image
    cootes_scale: float = 0.1  # displacements uniform within +- these: relative scale,
    cootes_rotation_deg: float = 8.0  # rotation,
    cootes_shift: float = 0.08  # translation (of the reference size), and normal with these
    cootes_shape_sd: float = 1.0  # standard deviations (in the modes' own) for the shape
    cootes_appearance_sd: float = 0.5  # and the appearance
    seed: int = 0

    def validate(self, where):
        for key in ("levels", "reference_size", "shape_components", "appearance_components", "iterations",
                    "cootes_perturbations", "starts"):
            check_positive(where, key, getattr(self, key))
        check_at_most(where, "starts", self.starts, 9)
        check_within(where, "reference_size", self.reference_size, 20.0, 400.0)
        for key, high in (("cootes_scale", 0.5), ("cootes_rotation_deg", 45.0), ("cootes_shift", 0.5),
                          ("cootes_shape_sd", 3.0), ("cootes_appearance_sd", 3.0)):
            check_within(where, key, getattr(self, key), 0.0, high)
        if self.features not in ("grey", "igo"):
            raise ValueError(f"{where} features: expected one of grey, igo, got {self.features!r}")
        from d3dmm.aam.model import FITTER_NAMES

        if self.fitter not in FITTER_NAMES:
            raise ValueError(f"{where} fitter: expected one of {', '.join(FITTER_NAMES)}, got {self.fitter!r}")
        if self.fitter == "cootes" and not self.cootes:
            raise ValueError(f"{where} fitter: 'cootes' needs cootes = true (its update is learned)")
        from .aam.appearance import METHODS, PLANNED

        if self.appearance not in METHODS + PLANNED:
            raise ValueError(f"{where} appearance: expected one of {', '.join(METHODS)}, got {self.appearance!r}")
        check_maxima("aam", where, self)
        check_seed(where, "seed", self.seed)


@dataclass
class MffConfig:
    """``[mff]``: the analysis-by-synthesis baseline (``d3dmm.training.mff``)."""

    shape_components: int = 40  # shape components refined (the rest keep the start's values)
    albedo_components: int = 10  # albedo components fitted (models without albedo: a constant)
    vertices: int = 1500  # face vertices whose pixels are compared
    levels: list = field(default_factory=lambda: [4.0, 2.0, 1.0])  # pyramid downsampling, coarse to fine
    iterations: list = field(default_factory=lambda: [6.0, 4.0, 3.0])  # Gauss-Newton steps per level
    pixel_weight: float = 0.02  # weight of the pixel term (its residuals are correlated)
    landmark_sigma_mm: float = 6.0  # the landmarks' trusted accuracy on the face
    contour_sigma_px: float = 3.0  # the outline-to-edge residual's scale
    contour_truncate_px: float = 8.0  # edges farther than this from the outline are ignored
    huber: float = 2.0  # pixel residuals beyond this many robust sigmas are down-weighted
    # ours+mff: the shape prior centred on the cascade's result, as wide as its held-out error
    # per coefficient (else the model's prior, and the refinement forgets its start)
    cascade_prior: bool = True

    def validate(self, where):
        for key in ("shape_components", "vertices", "pixel_weight", "landmark_sigma_mm", "contour_sigma_px",
                    "contour_truncate_px", "huber"):
            check_positive(where, key, getattr(self, key))
        if self.albedo_components < 0:
            raise ValueError(f"{where} albedo_components: expected a count >= 0, got {self.albedo_components}")
        if not self.levels or len(self.levels) != len(self.iterations):
            raise ValueError(f"{where} levels and iterations: expected lists of the same non-zero length, "
                             f"got {len(self.levels)} and {len(self.iterations)}")
        for key in ("levels", "iterations"):
            values = getattr(self, key)
            if any(v < 1 or v > 64 or v != int(v) for v in values):
                raise ValueError(f"{where} {key}: expected whole numbers in 1..64, got {values}")
        check_maxima("mff", where, self)


@dataclass
class Config:
    """A whole config file: every section, in the order error messages list them."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    cascade: CascadeConfig = field(default_factory=CascadeConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    mff: MffConfig = field(default_factory=MffConfig)
    aam: AAMConfig = field(default_factory=AAMConfig)

    def to_dict(self):
        return dataclasses.asdict(self)


def run_settings(config):
    """``config`` as the settings a run directory records (crossval, learning-curve): the keys
    added with the AAM (``[evaluation] landmarker``, ``[aam]``) and the joint fit (``[evaluation]
    joint_views``, ``[data] views``) only where they change the run, so a
    directory made before them, or with their defaults, is still this run's."""
    settings = dataclasses.asdict(config)
    settings["data"] = data_settings(config.data)
    if settings["evaluation"]["landmarker"] == "ours":
        del settings["evaluation"]["landmarker"]
    if settings["evaluation"]["joint_views"] == 1:
        del settings["evaluation"]["joint_views"]
    if config.evaluation.landmarker != "aam":
        del settings["aam"]
    return settings


def config_from_dict(data, source="config"):
    """Build a :class:`Config` from a parsed TOML dict, checking every section and key."""
    return read_sections(Config(), data, source)


def load_config(path=None):
    """Read a config file; ``None`` gives the defaults."""
    if path is None:
        return Config()
    return config_from_dict(read_toml(path), source=str(path))
