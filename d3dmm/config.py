"""TOML configuration: one section per stage, every key with a default in code.

An unknown section or key, or a value of the wrong type, is a ``ValueError`` that
names the file, the section and the key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_toml(path):
    """Parse a TOML file; a missing or malformed file is a ``ValueError`` naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from exc


@dataclass
class ModelConfig:
    """``[model]``: which morphable model to use."""

    path: str = "builtin"  # "builtin" or a .npz / .mat / .h5 file
    landmarks: str = ""  # eos landmark mapping TOML, needed for BFM files
    regions: str = ""  # optional JSON region file
    seed: int = 0  # built-in model: population seed
    identities: int = 200  # built-in model: population size
    spacing_mm: float = 1.93  # built-in model: vertex spacing (1.93 mm: 6k vertices)
    components: int = 0  # shape components kept; 0 keeps all

    def validate(self, where):
        _positive(where, "identities", self.identities, minimum=3)
        _positive(where, "spacing_mm", self.spacing_mm)
        _within(where, "spacing_mm", self.spacing_mm, 0.5, 20.0)  # 0.5 mm: about 90k vertices
        if self.components < 0:
            raise ValueError(f"{where} components: expected 0 (all) or a positive count, got {self.components}")


DEFECT_LEVELS = ("none", "typical", "hard")
LANDMARK_CONVENTIONS = ("vertices", "annotated")


# The documented range of each numeric [data] key that has one.
_DATA_RANGES = {"height": (64, 8192), "width": (64, 8192), "pixels_per_mm": (0.05, 20.0), "scale_jitter": (0.0, 0.5),
                "yaw_deg": (0.0, 90.0), "pitch_deg": (0.0, 90.0), "roll_deg": (0.0, 180.0),
                "annotator_jitter": (0.0, 0.5), "annotator_bias": (0.0, 0.5), "specular": (0.0, 1.0),
                "albedo_detail": (0.0, 0.5)}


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

    def validate(self, where):
        for key in ("identities", "samples_per_identity", "height", "width"):
            _positive(where, key, getattr(self, key))
        if self.height < 64 or self.width < 64:
            raise ValueError(f"{where} height/width: expected at least 64 px, got {self.height}x{self.width}")
        _positive(where, "pixels_per_mm", self.pixels_per_mm)
        for key in ("scale_jitter", "yaw_deg", "pitch_deg", "roll_deg", "depth_noise_mm", "detail_mm"):
            if getattr(self, key) < 0:
                raise ValueError(f"{where} {key}: expected a value >= 0, got {getattr(self, key)}")
        for key, (low, high) in _DATA_RANGES.items():
            _within(where, key, getattr(self, key), low, high)
        if self.landmarks not in LANDMARK_CONVENTIONS:
            raise ValueError(f"{where} landmarks: expected one of {', '.join(LANDMARK_CONVENTIONS)}, got {self.landmarks!r}")
        if self.defects not in DEFECT_LEVELS:
            raise ValueError(f"{where} defects: expected one of {DEFECT_LEVELS}, got {self.defects!r}")


@dataclass
class RegistrationConfig:
    """``[registration]``: non-rigid ICP with a 3DMM prior (``registration`` package)."""

    prior: bool = True  # fill rejected/missing correspondences from a fitted 3DMM (false: plain NICP)
    prior_components: int = 120  # shape components of the in-loop 3DMM fits (at most the model's)
    landmark_lambda_mm2: float = 9.0  # prior weight of the landmark-only fit (landmark noise variance)
    prior_fit_iterations: int = 1  # Gauss-Newton steps of the in-loop 3DMM fit per NICP step
    fit_lambda_mm2: float = 3.0  # prior weight of the fits to correspondences
    initial_fits: int = 2  # 3DMM fits to closest points before NICP (0: start from the landmark fit)
    stiffness: list = field(default_factory=lambda: [3.0, 1.2, 0.5])  # NICP stiffness per level
    landmark_weight: list = field(default_factory=lambda: [1.5, 0.5, 0.0])  # landmark weight per level
    iterations_per_level: int = 2
    shared_preconditioner: bool = True  # precondition CG with one factor per template (else one per scan)
    refactor_each_level: bool = False  # new Cholesky factor per stiffness level (else one, reused by CG)
    cg_tolerance: float = 1e-3  # relative residual at which a step's conjugate gradients stop
    fill_weight: float = 1.0  # weight of a model-filled target relative to an observed one
    fill_along_normal: bool = False  # a filled vertex moves to the fitted surface along its normal only (else to its fitted place)
    max_distance_mm: float = 10.0  # reject matches farther than this
    max_normal_angle_deg: float = 45.0  # reject matches whose normals differ more
    border_px: int = 2  # scan pixels this close to a hole or the outline are border
    point_to_plane: bool = True  # pull vertices onto the scan's tangent plane (no sliding along it)
    fit_point_to_plane: bool = True  # 3DMM fits to the scan count residuals along its normal
    fit_tangent_weight: float = 0.01  # ... and along the surface times this weight
    fit_landmark_weight: float = 10.0  # weight of each lifted landmark in those fits (per scan match: 1)
    # ... for landmarks annotated as people do: a few mm off their vertices, weighed as
    # heavily as exact ones they pull the fit away from the scan (scale runs off, 2-5x).
    annotated_landmark_weight: float = 1.0
    target_components: int = 0  # components of the equation-16 target fit (0: all)
    target_lambda_mm2: float = 0.1  # prior weight of the target fit

    def validate(self, where):
        if len(self.stiffness) == 0 or len(self.stiffness) != len(self.landmark_weight):
            raise ValueError(f"{where} stiffness and landmark_weight: expected lists of the same non-zero length, "
                             f"got {len(self.stiffness)} and {len(self.landmark_weight)}")
        for key in ("prior_components", "iterations_per_level", "prior_fit_iterations", "max_distance_mm", "max_normal_angle_deg",
                    "cg_tolerance"):
            _positive(where, key, getattr(self, key))
        for key in ("landmark_lambda_mm2", "fit_lambda_mm2", "fill_weight", "target_lambda_mm2", "border_px",
                    "initial_fits", "target_components", "fit_tangent_weight", "fit_landmark_weight",
                    "annotated_landmark_weight"):
            if getattr(self, key) < 0:
                raise ValueError(f"{where} {key}: expected a value >= 0, got {getattr(self, key)}")
        if any(a <= 0 for a in self.stiffness):
            raise ValueError(f"{where} stiffness: expected positive values, got {self.stiffness}")
        _within(where, "max_normal_angle_deg", self.max_normal_angle_deg, 0.0, 180.0)
        _within(where, "cg_tolerance", self.cg_tolerance, 0.0, 1.0)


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
    detector_stages: int = 4
    detector_perturbations: int = 4
    min_identities: int = 5  # training refuses fewer (the held-out identities choose lambda and the stop)
    min_samples: int = 10
    seed: int = 0

    def validate(self, where):
        for key in ("stages", "shape_components", "augmentations", "detector_stages", "detector_perturbations",
                    "min_identities", "min_samples"):
            _positive(where, key, getattr(self, key))
        from d3dmm.fit.landmark_fit import START_KINDS

        if self.start not in START_KINDS:
            raise ValueError(f"{where} start: expected one of {', '.join(START_KINDS)}, got {self.start!r}")
        if not self.start_sigma_mm > 0:
            raise ValueError(f"{where} start_sigma_mm: expected a value > 0, got {self.start_sigma_mm}")
        if not 0 < self.held_out_fraction < 1:
            raise ValueError(f"{where} held_out_fraction: expected a value in (0, 1), got {self.held_out_fraction}")
        if not self.lambdas or any(v <= 0 for v in self.lambdas):
            raise ValueError(f"{where} lambdas: expected positive values, got {self.lambdas}")
        from d3dmm.fit.features import FEATURES

        if self.features not in FEATURES:
            raise ValueError(f"{where} features: expected one of {', '.join(FEATURES)}, got {self.features!r}")
        # The updater is checked against training.regressors.LEARNERS where it is learned.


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

    def validate(self, where):
        if self.folds < 2:
            raise ValueError(f"{where} folds: expected at least 2, got {self.folds}")
        if not self.landmark_lambdas or any(v <= 0 for v in self.landmark_lambdas):
            raise ValueError(f"{where} landmark_lambdas: expected positive values, got {self.landmark_lambdas}")
        _positive(where, "lambda_samples", self.lambda_samples)
        _positive(where, "bootstrap", self.bootstrap)
        if not self.eos_lambdas or any(v <= 0 for v in self.eos_lambdas):
            raise ValueError(f"{where} eos_lambdas: expected positive values, got {self.eos_lambdas}")
        _positive(where, "register_jobs", self.register_jobs)
        _positive(where, "fold_jobs", self.fold_jobs)
        if self.slow_subset < 0:
            raise ValueError(f"{where} slow_subset: expected 0 (every sample) or a positive count, got {self.slow_subset}")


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
            _positive(where, key, getattr(self, key))
        if self.albedo_components < 0:
            raise ValueError(f"{where} albedo_components: expected a count >= 0, got {self.albedo_components}")
        if not self.levels or len(self.levels) != len(self.iterations):
            raise ValueError(f"{where} levels and iterations: expected lists of the same non-zero length, "
                             f"got {len(self.levels)} and {len(self.iterations)}")
        for key in ("levels", "iterations"):
            values = getattr(self, key)
            if any(v < 1 or v != int(v) for v in values):
                raise ValueError(f"{where} {key}: expected whole numbers >= 1, got {values}")


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    cascade: CascadeConfig = field(default_factory=CascadeConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    mff: MffConfig = field(default_factory=MffConfig)

    def to_dict(self):
        return dataclasses.asdict(self)


def _within(where, key, value, low, high):
    """Refuse a number outside [low, high] (the documented range of the key)."""
    if not low <= value <= high:
        raise ValueError(f"{where} {key}: expected a value in [{low:g}, {high:g}], got {value:g}")


def _positive(where, key, value, minimum=None):
    if minimum is not None and value < minimum:
        raise ValueError(f"{where} {key}: expected at least {minimum}, got {value}")
    if not value > 0:
        raise ValueError(f"{where} {key}: expected a positive value, got {value}")


def _coerce(where, key, value, expected, items=None):
    if expected is bool:
        if isinstance(value, bool):
            return value
    elif expected is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif expected is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ValueError(f"{where} {key}: expected a finite number, got {value!r}")
            return float(value)
    elif expected is str:
        if isinstance(value, str):
            return value
    elif expected is list:
        if items is str:
            if isinstance(value, list) and all(isinstance(v, str) for v in value):
                return list(value)
            raise ValueError(f"{where} {key}: expected a list of strings, got {value!r}")
        if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            if not all(math.isfinite(v) for v in value):
                raise ValueError(f"{where} {key}: expected finite numbers, got {value!r}")
            return [float(v) for v in value]
        raise ValueError(f"{where} {key}: expected a list of numbers, got {value!r}")
    raise ValueError(f"{where} {key}: expected {expected.__name__}, got {type(value).__name__} {value!r}")


def config_from_dict(data, source="config"):
    """Build a :class:`Config` from a parsed TOML dict, checking every section and key."""
    config = Config()
    sections = {f.name: f for f in dataclasses.fields(Config)}
    for name, table in data.items():
        if name not in sections:
            raise ValueError(f"{source}: unknown section [{name}] (known: {', '.join(sections)})")
        if not isinstance(table, dict):
            raise ValueError(f"{source}: [{name}] must be a table")
        section = getattr(config, name)
        keys = {f.name: f for f in dataclasses.fields(section)}
        where = f"{source}: [{name}]"
        for key, value in table.items():
            if key not in keys:
                known = ", ".join(keys) or "none yet"
                raise ValueError(f"{where} unknown key {key!r} (known: {known})")
            expected = type(getattr(section, key))
            setattr(section, key, _coerce(where, key, value, expected, keys[key].metadata.get("items")))
    for name in sections:
        getattr(config, name).validate(f"{source}: [{name}]")
    return config


def load_config(path=None):
    """Read a config file; ``None`` gives the defaults."""
    if path is None:
        return Config()
    return config_from_dict(read_toml(path), source=str(path))
