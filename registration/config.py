"""``[registration]``: the settings of non-rigid ICP with a 3DMM prior (read by this package)."""

from __future__ import annotations

from dataclasses import dataclass, field

from d3dmm.config import check_positive, check_within


LANDMARK_SOURCES = ("image", "curvature", "both")


@dataclass
class RegistrationConfig:
    """``[registration]``: non-rigid ICP with a 3DMM prior (``registration`` package)."""

    prior: bool = True  # fill rejected/missing correspondences from a fitted 3DMM (false: plain NICP)
    prior_components: int = 120  # shape components of the in-loop 3DMM fits (at most the model's)
    landmark_lambda_mm2: float = 9.0  # prior weight of the landmark-only fit (landmark noise variance)
    prior_fit_iterations: int = 1  # Gauss-Newton steps of the in-loop 3DMM fit per NICP step
    fit_lambda_mm2: float = 3.0  # prior weight of the fits to correspondences
    initial_fits: int = 6  # 3DMM fits to closest points before NICP (0: start from the landmark fit)
    # Those fits' schedules, each spread evenly over them (``RegistrationConfig.initial_step``): shape
    # components coarse to fine (at most prior_components), the prior weight, and a factor on the
    # inexact landmarks' weight (annotated, outline, curvature points), which NICP's fits continue to 0
    initial_components: list = field(default_factory=lambda: [10, 20, 40, 80, 120])
    initial_lambda_mm2: list = field(default_factory=lambda: [10.0, 10.0, 3.0])
    initial_landmark_fade: list = field(default_factory=lambda: [1.0, 0.7, 0.5, 0.3])
    stiffness: list = field(default_factory=lambda: [3.0, 1.2, 0.8, 0.5])  # NICP stiffness per level
    landmark_weight: list = field(default_factory=lambda: [1.5, 0.8, 0.3, 0.0])  # landmark weight per level
    iterations_per_level: int = 1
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
    # weight of a landmark of 1 mm spread in those fits (per scan match: 1); each landmark weighs
    # this over its convention's spread in mm, squared (registration.landmarks)
    fit_landmark_weight: float = 10.0
    anneal_fit_landmarks: bool = True  # the fits' weight of inexact landmarks (annotated, curvature) follows landmark_weight's schedule
    landmark_source: str = "image"  # what places the template: image, curvature or both (registration.register)
    # with both: image landmarks farther than this from the curvature fit are dropped (annotated points
    # agreeing with the scan lie up to 19 mm from it on the synthetic scans: the fit is loose away from the nose)
    landmark_agreement_mm: float = 25.0
    fit_scale: bool = False  # fit a scale too (false: scan and model are both in mm, the size is the shape's)
    target_components: int = 0  # components of the equation-16 target fit (0: all)
    target_lambda_mm2: float = 0.1  # prior weight of the target fit

    def initial_step(self, i):
        """``(components, lambda_mm2, landmark_fade)`` of initial fit ``i`` (0-based): each schedule's
        entries share the ``initial_fits`` fits evenly, in order (a fade of 1 without annealing)."""
        def at(values):
            return values[min(i * len(values) // max(self.initial_fits, 1), len(values) - 1)]

        fade = at(self.initial_landmark_fade) if self.anneal_fit_landmarks else 1.0
        return min(int(at(self.initial_components)), self.prior_components), float(at(self.initial_lambda_mm2)), fade

    def start_fade(self):
        """The inexact landmarks' factor the initial fits end with (1 without them), where NICP's fits take it up."""
        return self.initial_step(self.initial_fits - 1)[2] if self.initial_fits > 0 else 1.0

    def validate(self, where):
        if len(self.stiffness) == 0 or len(self.stiffness) != len(self.landmark_weight):
            raise ValueError(f"{where} stiffness and landmark_weight: expected lists of the same non-zero length, "
                             f"got {len(self.stiffness)} and {len(self.landmark_weight)}")
        for key in ("prior_components", "iterations_per_level", "prior_fit_iterations", "max_distance_mm", "max_normal_angle_deg",
                    "cg_tolerance"):
            check_positive(where, key, getattr(self, key))
        for key in ("landmark_lambda_mm2", "fit_lambda_mm2", "fill_weight", "target_lambda_mm2", "border_px",
                    "initial_fits", "target_components", "fit_tangent_weight", "fit_landmark_weight"):
            if getattr(self, key) < 0:
                raise ValueError(f"{where} {key}: expected a value >= 0, got {getattr(self, key)}")
        for key in ("initial_components", "initial_lambda_mm2", "initial_landmark_fade"):
            if len(getattr(self, key)) == 0:
                raise ValueError(f"{where} {key}: expected a non-empty list")
        if any(int(k) != k or k < 1 for k in self.initial_components):
            raise ValueError(f"{where} initial_components: expected positive integers, got {self.initial_components}")
        if any(v < 0 for v in self.initial_lambda_mm2):
            raise ValueError(f"{where} initial_lambda_mm2: expected values >= 0, got {self.initial_lambda_mm2}")
        if any(not 0 <= v <= 1 for v in self.initial_landmark_fade):
            raise ValueError(f"{where} initial_landmark_fade: expected values in [0, 1], got {self.initial_landmark_fade}")
        if any(a <= 0 for a in self.stiffness):
            raise ValueError(f"{where} stiffness: expected positive values, got {self.stiffness}")
        if self.landmark_source not in LANDMARK_SOURCES:
            raise ValueError(f"{where} landmark_source: expected one of {', '.join(LANDMARK_SOURCES)}, "
                             f"got {self.landmark_source!r}")
        check_positive(where, "landmark_agreement_mm", self.landmark_agreement_mm)
        check_within(where, "max_normal_angle_deg", self.max_normal_angle_deg, 0.0, 180.0)
        check_within(where, "cg_tolerance", self.cg_tolerance, 0.0, 1.0)
