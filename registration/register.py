"""Register a 3DMM template onto one depth scan and fit the regression targets.

1. Lift the 2D landmarks to 3D through the depth image (a landmark in a hole is dropped).
2. Similarity-align the model's landmarks to them, then a prior-regularised 3DMM fit to
   the landmarks; then fits to the closest scan points, point-to-plane and with the
   landmarks kept in (the scan fixes the surface, the landmarks the placement along it).
3. Optimal-step non-rigid ICP from that template, stiffness and landmark weight
   decreasing; matches are closest valid scan points, rejected when too far, when the
   normals disagree, or on the scan's border. The steps' conjugate gradients are
   preconditioned by a cached factor per template and stiffness (see ``nicp``).
4. With the prior (the paper's contribution), every iteration fits the 3DMM to the
   accepted matches, and each vertex without one takes its target from that fit, so
   holes are filled by the model's prior rather than by stiffness alone.
5. Equation 16: shape and pose fitted to the registered template are the targets.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from d3dmm.core.landmarks import check_landmarks
from d3dmm.core.mesh import vertex_normals

from .config import RegistrationConfig
from .fit import ModelFit, fit_model
from .lift import lift_landmarks
from .nicp import NICPSystem, reference_factor
from .scan import Matching, Scan

MIN_LANDMARKS = 4
# A face scan in millimetres spans about 100-300 mm; outside this range the units are wrong.
SCAN_EXTENT_RANGE_MM = (40.0, 1000.0)
# Gauss-Newton steps of the fit before NICP and of the target fit (both start near the
# answer; on the benchmark's scans 2 steps gave the same targets as 5 to 0.01 mm).
START_FIT_ITERATIONS = 3
TARGET_FIT_ITERATIONS = 3


@dataclass(eq=False)
class RegistrationResult:
    """A registered template and its equation-16 fit.

    Attributes
    ----------
    vertices : (n, 3) float, camera-frame mm
        The registered template, in correspondence with the model.
    observed : (n,) bool
        Vertices whose final target was a scan point (False: filled from the model or
        by stiffness).
    alpha : (k,) float, mm
        Target shape coefficients.
    pose : WeakPerspectivePose
        Target pose (for the sample's camera).
    fit : ModelFit
        The target fit as a similarity.
    scan_residual_mm : float
        Mean distance of observed vertices to their matches.
    target_rms_mm : float
        RMS distance between the registered template and the target fit.
    start : (n, 3) float, camera-frame mm
        The NICP start (the landmark and closest-point fits).
    landmarks_used : int
    diagnostics : list of dict
        One per NICP iteration: stiffness, landmark weight, accepted fraction, residual.
    seconds : float
    """

    vertices: np.ndarray
    observed: np.ndarray
    alpha: np.ndarray
    pose: object
    fit: ModelFit
    scan_residual_mm: float
    target_rms_mm: float
    start: np.ndarray
    landmarks_used: int
    diagnostics: list = field(default_factory=list)
    factorisations: int = 0
    cg_iterations: int = 0
    seconds: float = 0.0


def check_scan_units(points, model):
    """Refuse a scan whose size says it is not in millimetres (metres, say)."""
    valid = np.isfinite(points).all(axis=-1)
    if not valid.any():
        raise ValueError("scan: no valid pixel")
    p = points[valid]
    extent = float(np.max(np.percentile(p[:, :2], 99, axis=0) - np.percentile(p[:, :2], 1, axis=0)))
    lo, hi = SCAN_EXTENT_RANGE_MM
    if not lo <= extent <= hi:
        raise ValueError(
            f"scan: the valid points span {extent:g} units; a face in millimetres spans {lo:g}-{hi:g} "
            "(model and scan units disagree: metres instead of millimetres?)"
        )


def usable_landmarks(model, points, landmarks):
    """Landmarks the model defines and the scan has a depth for: ``(ids, targets)``."""
    landmarks = check_landmarks(landmarks, infinite="infinite values")
    lifted = lift_landmarks(points, landmarks)
    keep = np.isfinite(lifted[:, 0]) & (model.landmark_ids >= 0)
    if keep.sum() < MIN_LANDMARKS:
        raise ValueError(
            f"landmarks: only {int(keep.sum())} usable (defined by the model, finite, and on valid depth); "
            f"need at least {MIN_LANDMARKS}"
        )
    return model.landmark_ids[keep], lifted[keep]


@dataclass(eq=False)
class NICPStep:
    """One step of the non-rigid ICP, as :func:`nicp_steps` yields it.

    Attributes
    ----------
    level, iteration : int
        The stiffness level and the step within it.
    vertices : (n, 3) float, camera-frame mm
        The template after the step.
    fit : ModelFit
        The 3DMM fit to the step's accepted matches (with the prior; else the start's).
    diagnostics : dict
        Stiffness, landmark weight, accepted fraction and mean residual of the matches.
    """

    level: int
    iteration: int
    vertices: np.ndarray
    fit: ModelFit
    diagnostics: dict


class _ScanFit:
    """The prior-regularised 3DMM fits to a scan's matches, with the lifted landmarks kept in."""

    def __init__(self, model, lm_ids, lm_targets, config):
        self.model, self.lm_ids, self.lm_targets, self.c = model, lm_ids, lm_targets, config
        self.k = min(config.prior_components, model.n_components)
        self.all_ids = np.arange(model.n_vertices)

    def landmarks_only(self):
        return fit_model(self.model, self.lm_ids, self.lm_targets, lam=self.c.landmark_lambda_mm2, n_components=self.k)

    def __call__(self, targets, accepted, scan_normals, init, iterations):
        c, lm_ids = self.c, self.lm_ids
        if accepted.sum() < 3:
            return init
        ids, points_, weights = self.all_ids[accepted], targets[accepted], np.ones(int(accepted.sum()))
        plane = scan_normals[accepted] if c.fit_point_to_plane else None
        if c.fit_landmark_weight > 0:
            # The landmarks anchor the placement along the surface, which the scan cannot.
            ids, points_ = np.concatenate([ids, lm_ids]), np.concatenate([points_, self.lm_targets])
            lw = c.fit_landmark_weight**2
            if plane is not None:
                # Zero normal: only the isotropic part counts, so scale it back to full weight.
                plane = np.concatenate([plane, np.zeros((len(lm_ids), 3))])
                lw /= c.fit_tangent_weight
            weights = np.concatenate([weights, np.full(len(lm_ids), lw)])
        return fit_model(self.model, ids, points_, weights=weights, lam=c.fit_lambda_mm2, n_components=self.k,
                         init=init, iterations=iterations, normals=plane, tangent_weight=c.fit_tangent_weight)


def start_fit(model, scan, scan_fit, matching, config):
    """Phase 2: the 3DMM fit to the landmarks, then ``initial_fits`` fits to the closest scan points."""
    fit = scan_fit.landmarks_only()
    for _ in range(config.initial_fits):
        current = fit.vertices(model)
        raw, accepted, _, scan_normals = scan.match_with_normals(current, vertex_normals(current, model.triangles),
                                                                 matching)
        fit = scan_fit(raw, accepted, scan_normals, fit, START_FIT_ITERATIONS)
    return fit


def nicp_steps(model, scan, fit, scan_fit, matching, config, lm_ids, lm_targets):
    """Phases 3 and 4: optimal-step non-rigid ICP from ``fit``'s template, one step at a time.

    A generator, so a caller can watch, plot or stop the registration: it yields a
    :class:`NICPStep` after every step and returns the linear system (for its counts).
    """
    c = config
    start = fit.vertices(model)
    system = NICPSystem(start, model.triangles, rotation=fit.rotation)
    vertices = start
    lm_mask = np.zeros(model.n_vertices, dtype=bool)
    lm_mask[lm_ids] = True
    lm_target_full = np.zeros((model.n_vertices, 3))
    lm_target_full[lm_ids] = lm_targets
    for level, (alpha, beta) in enumerate(zip(c.stiffness, c.landmark_weight)):
        for it in range(c.iterations_per_level):
            normals = vertex_normals(vertices, model.triangles)
            raw, accepted, distance, scan_normals = scan.match_with_normals(vertices, normals, matching)
            targets = raw
            if c.point_to_plane:
                targets = vertices + np.sum((raw - vertices) * scan_normals, axis=1)[:, None] * scan_normals
            w2 = accepted.astype(float)
            if c.prior:
                fit = scan_fit(raw, accepted, scan_normals, fit, c.prior_fit_iterations)
                filled = fit.vertices(model)
                if c.fill_along_normal:
                    # Pull toward the fitted surface along its normal only: the model supplies
                    # the missing shape, stiffness keeps the tangential placement.
                    fn = vertex_normals(filled, model.triangles)
                    filled = vertices + np.sum((filled - vertices) * fn, axis=1)[:, None] * fn
                targets = np.where(accepted[:, None], targets, filled)
                w2 = np.where(accepted, 1.0, c.fill_weight**2)
            if beta > 0:
                b2 = np.where(lm_mask, beta**2, 0.0)
                merged = w2 + b2
                targets = np.where(lm_mask[:, None], (w2[:, None] * targets + b2[:, None] * lm_target_full)
                                   / np.maximum(merged, 1e-12)[:, None], targets)
                w2 = merged
            if c.shared_preconditioner and it == 0:
                # One cached factor per template and stiffness level: no factorisation per scan.
                system.adopt_factor(reference_factor(model.mean, model.triangles, alpha))
            refactor = it == 0 and not c.shared_preconditioner and (level == 0 or c.refactor_each_level)
            vertices = system.solve(alpha, w2, targets, refactor=refactor, rtol=c.cg_tolerance)
            yield NICPStep(level, it, vertices, fit, {
                "stiffness": alpha, "landmark_weight": beta, "accepted_fraction": float(accepted.mean()),
                "residual_mm": float(np.mean(distance[accepted])) if accepted.any() else None,
            })
    return system


def register(model, points, landmarks, pixels_per_mm, config=None):
    """Register the model's template onto one scan (the phases in the module docstring).

    Parameters
    ----------
    model : MorphableModel
    points : (H, W, 3) float, camera-frame mm; NaN where invalid
    landmarks : (68, 2) float, pixels; NaN where unknown
    pixels_per_mm : float
        The scan camera's resolution (for the target pose).
    config : RegistrationConfig, optional

    Returns
    -------
    RegistrationResult
    """
    start_time = time.perf_counter()
    c = config or RegistrationConfig()
    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected shape (H, W, 3), got {points.shape}")
    check_scan_units(points, model)
    lm_ids, lm_targets = usable_landmarks(model, points, landmarks)
    scan = Scan(points, border_px=c.border_px)
    # One closest-point query per step serves both: the 3DMM fits take the raw closest
    # points (with fit_point_to_plane, counting the residual along the scan normal, so the
    # model may slide to where its shape fits); NICP takes their feet on the tangent plane.
    matching = Matching(c.max_distance_mm, c.max_normal_angle_deg, reject_border=True, point_to_plane=False)
    scan_fit = _ScanFit(model, lm_ids, lm_targets, c)
    fit = start_fit(model, scan, scan_fit, matching, c)
    start = fit.vertices(model)
    vertices, diagnostics = start, []
    steps = nicp_steps(model, scan, fit, scan_fit, matching, c, lm_ids, lm_targets)
    while True:
        try:
            step = next(steps)
        except StopIteration as done:
            system = done.value
            break
        vertices, fit = step.vertices, step.fit
        diagnostics.append(step.diagnostics)
    # Phase 5. The final matches decide which vertices count as observed.
    _, accepted, distance = scan.match(vertices, vertex_normals(vertices, model.triangles), matching)
    target_fit = fit_model(model, np.arange(model.n_vertices), vertices, lam=c.target_lambda_mm2,
                           n_components=c.target_components or None, init=fit, iterations=TARGET_FIT_ITERATIONS)
    fitted = target_fit.vertices(model)
    return RegistrationResult(
        vertices=vertices,
        observed=accepted,
        alpha=target_fit.alpha,
        pose=target_fit.pose(pixels_per_mm),
        fit=target_fit,
        scan_residual_mm=float(np.mean(distance[accepted])) if accepted.any() else float("nan"),
        target_rms_mm=float(np.sqrt(np.mean(np.sum((fitted - vertices) ** 2, axis=1)))),
        start=start,
        landmarks_used=len(lm_ids),
        diagnostics=diagnostics,
        factorisations=system.factorisations,
        cg_iterations=system.cg_iterations,
        seconds=time.perf_counter() - start_time,
    )
