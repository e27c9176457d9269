"""Register a 3DMM template onto one depth scan and fit the regression targets.

1. The landmark terms (:mod:`registration.landmarks`, by the landmarks' convention): 2D
   landmarks lifted to 3D through the depth image (a landmark in a hole is dropped), or an
   annotated jaw held to the template's outline; or landmarks found on the scan by its
   curvature (:mod:`registration.curvature`), or both.
2. A prior-regularised 3DMM fit to the landmarks; then fits to the closest scan points,
   point-to-plane and with the landmarks kept in (the scan fixes the surface, the
   landmarks the placement along it).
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

from d3dmm.core.mesh import vertex_normals

from .config import RegistrationConfig
from .fit import ModelFit, fit_model
from .curvature import find_landmarks
from .landmarks import VERTEX_SPREAD_MM, LandmarkTerms, check_convention
from .nicp import NICPSystem, reference_factor
from .scan import Matching, Scan

# Fewer template vertices matched to the scan than this registers nothing (the settings reject every match).
MIN_MATCHES = 3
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
    landmark_source : str
        What placed the template (``image``, ``curvature`` or ``both``).
    landmarks_dropped : list of int
        With ``both``: the image landmarks (iBUG indices) that disagreed with the curvature ones.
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
    landmark_source: str = "image"
    landmarks_dropped: list = field(default_factory=list)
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
    """The prior-regularised 3DMM fits to a scan's matches, with the landmark terms kept in."""

    def __init__(self, model, terms, config):
        self.model, self.terms, self.c = model, terms, config
        self.k = min(config.prior_components, model.n_components)
        self.all_ids = np.arange(model.n_vertices)

    def landmarks_only(self):
        """The landmark fit: placed by the vertex-held points, then refitted with every term."""
        c, terms = self.c, self.terms
        ids, targets, weights, _, _ = terms.rows(self.model, None, 1.0)
        fit = fit_model(self.model, ids, targets, weights=weights, lam=c.landmark_lambda_mm2, n_components=self.k,
                        allow_scale=c.fit_scale)
        if terms.outline:
            ids, targets, weights, normals, tangent = terms.rows(self.model, fit, 1.0)
            fit = fit_model(self.model, ids, targets, weights=weights, lam=c.landmark_lambda_mm2, n_components=self.k,
                            init=fit, normals=normals, tangent_weight=tangent, allow_scale=c.fit_scale)
        return fit

    def __call__(self, targets, accepted, scan_normals, init, iterations, landmark_factor=1.0, components=None,
                 lam=None):
        """The fit to the accepted matches from ``init``; ``components`` and ``lam`` (default the
        in-loop fits' ``prior_components`` and ``fit_lambda_mm2``) as the initial fits' schedule says."""
        c = self.c
        if accepted.sum() < 3:
            return init
        n = int(accepted.sum())
        ids, points_, weights = self.all_ids[accepted], targets[accepted], np.ones(n)
        normals = scan_normals[accepted] if c.fit_point_to_plane else np.zeros((n, 3))
        tangent = np.full(n, c.fit_tangent_weight if c.fit_point_to_plane else 1.0)
        if c.fit_landmark_weight > 0:
            # The landmarks anchor the placement along the surface, which the scan cannot.
            lm = self.terms.rows(self.model, init, c.fit_landmark_weight, landmark_factor)
            ids, points_, weights, normals, tangent = (np.concatenate([a, b]) for a, b in
                                                       zip((ids, points_, weights, normals, tangent), lm))
        return fit_model(self.model, ids, points_, weights=weights, lam=c.fit_lambda_mm2 if lam is None else lam,
                         n_components=self.k if components is None else components, init=init, iterations=iterations,
                         normals=normals, tangent_weight=tangent, allow_scale=c.fit_scale)


def landmark_terms(model, points, landmarks, pixels_per_mm, convention, config):
    """The landmark terms of ``config.landmark_source``: ``(terms, curvature or None, dropped image indices)``."""
    source = config.landmark_source
    found = find_landmarks(points, model) if source != "image" else None
    if source == "curvature":
        return LandmarkTerms.from_curvature(model, found), found, []
    terms = LandmarkTerms.from_scan(model, points, landmarks, pixels_per_mm, convention)
    if source == "image":
        return terms, None, []
    kept, dropped = terms.agreeing(model, found.fit, config.landmark_agreement_mm)
    if len(kept) == 0:
        raise ValueError(f"image and curvature landmarks disagree: every image landmark lies farther than "
                         f"{config.landmark_agreement_mm:g} mm from the template placed by the curvature landmarks "
                         f"({', '.join(str(i) for i in sorted(found.points))})")
    return kept + LandmarkTerms.from_curvature(model, found), found, dropped


def start_fit(model, scan, scan_fit, matching, config, start=None):
    """Phase 2: the 3DMM fit to the landmarks (or ``start``, a fit already made), then
    ``initial_fits`` fits to the closest scan points.

    Those fits go coarse to fine (``initial_components``: a few components first, so the scan
    shapes the face before the fine ones can follow the landmarks' errors; a fit with fewer
    components than its start keeps only those), their prior weight falls
    (``initial_lambda_mm2``), and the inexact landmarks fade (``initial_landmark_fade``): the scan
    fixes the surface, and then the shape model, rather than the annotations, the template's
    place along it.
    """
    fit = scan_fit.landmarks_only() if start is None else start
    for i in range(config.initial_fits):
        current = fit.vertices(model)
        raw, accepted, _, scan_normals = scan.match_with_normals(current, vertex_normals(current, model.triangles),
                                                                 matching)
        components, lam, fade = config.initial_step(i)
        fit = scan_fit(raw, accepted, scan_normals, fit, START_FIT_ITERATIONS, fade, components=components, lam=lam)
    return fit


def nicp_steps(model, scan, fit, scan_fit, matching, config):
    """Phases 3 and 4: optimal-step non-rigid ICP from ``fit``'s template, one step at a time.

    A generator, so a caller can watch, plot or stop the registration: it yields a
    :class:`NICPStep` after every step and returns the linear system (for its counts).
    """
    c = config
    start = fit.vertices(model)
    system = NICPSystem(start, model.triangles, rotation=fit.rotation)
    vertices = start
    terms = scan_fit.terms
    # NICP pulls the vertex-held landmarks only, each by its spread (the outline is the fits').
    lm_mask = np.zeros(model.n_vertices, dtype=bool)
    lm_mask[terms.ids] = True
    lm_target_full = np.zeros((model.n_vertices, 3))
    lm_target_full[terms.ids] = terms.targets
    lm_scale = np.zeros(model.n_vertices)
    lm_scale[terms.ids] = VERTEX_SPREAD_MM / terms.spread
    peak = max(c.landmark_weight)  # the fits' landmark factor: the schedule over its largest value,
    carried = c.start_fade()  # from where the initial fits left it
    for level, (alpha, beta) in enumerate(zip(c.stiffness, c.landmark_weight)):
        for it in range(c.iterations_per_level):
            normals = vertex_normals(vertices, model.triangles)
            raw, accepted, distance, scan_normals = scan.match_with_normals(vertices, normals, matching)
            targets = raw
            if c.point_to_plane:
                targets = vertices + np.sum((raw - vertices) * scan_normals, axis=1)[:, None] * scan_normals
            w2 = accepted.astype(float)
            if c.prior:
                # The fits' landmark weight follows NICP's schedule: to zero once the scan holds the template.
                factor = carried * (beta / peak if peak > 0 else 0.0) if c.anneal_fit_landmarks else 1.0
                fit = scan_fit(raw, accepted, scan_normals, fit, c.prior_fit_iterations, factor)
                filled = fit.vertices(model)
                if c.fill_along_normal:
                    # Pull toward the fitted surface along its normal only: the model supplies
                    # the missing shape, stiffness keeps the tangential placement.
                    fn = vertex_normals(filled, model.triangles)
                    filled = vertices + np.sum((filled - vertices) * fn, axis=1)[:, None] * fn
                targets = np.where(accepted[:, None], targets, filled)
                w2 = np.where(accepted, 1.0, c.fill_weight**2)
            if beta > 0:
                b2 = np.where(lm_mask, (beta * lm_scale) ** 2, 0.0)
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


def register(model, points, landmarks, pixels_per_mm, config=None, *, convention=None):
    """Register the model's template onto one scan (the phases in the module docstring).

    Parameters
    ----------
    model : MorphableModel
    points : (H, W, 3) float, camera-frame mm; NaN where invalid
    landmarks : (68, 2) float, pixels; NaN where unknown
    pixels_per_mm : float
        The scan camera's resolution (for the target pose and the outline terms).
    config : RegistrationConfig, optional
    convention : {"vertices", "annotated"}
        Which convention the landmarks follow (:mod:`registration.landmarks`); required with
        image landmarks, since the two are registered differently and the landmarks cannot tell.

    ``config.landmark_source`` chooses what places the template: ``image`` (``landmarks``),
    ``curvature`` (landmarks found on the scan, :mod:`registration.curvature`; ``landmarks``
    may be None) or ``both`` (the image landmarks farther than ``landmark_agreement_mm`` from
    the template fitted to the curvature landmarks dropped, the curvature ones added).

    Returns
    -------
    RegistrationResult
    """
    start_time = time.perf_counter()
    c = config or RegistrationConfig()
    if c.landmark_source != "curvature":
        check_convention(convention)
    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected shape (H, W, 3), got {points.shape}")
    check_scan_units(points, model)
    terms, found, dropped = landmark_terms(model, points, landmarks, pixels_per_mm, convention, c)
    scan = Scan(points, border_px=c.border_px)
    # One closest-point query per step serves both: the 3DMM fits take the raw closest
    # points (with fit_point_to_plane, counting the residual along the scan normal, so the
    # model may slide to where its shape fits); NICP takes their feet on the tangent plane.
    matching = Matching(c.max_distance_mm, c.max_normal_angle_deg, reject_border=True, point_to_plane=False)
    scan_fit = _ScanFit(model, terms, c)
    fit = start_fit(model, scan, scan_fit, matching, c, found.fit if c.landmark_source == "curvature" else None)
    start = fit.vertices(model)
    vertices, diagnostics = start, []
    steps = nicp_steps(model, scan, fit, scan_fit, matching, c)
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
    if accepted.sum() < MIN_MATCHES:
        raise ValueError(f"scan: {int(accepted.sum())} of the template's {model.n_vertices} vertices have a scan match "
                         f"(need {MIN_MATCHES}): [registration] border_px = {c.border_px}, max_distance_mm = "
                         f"{c.max_distance_mm:g} or max_normal_angle_deg = {c.max_normal_angle_deg:g} rejects the rest")
    target_fit = fit_model(model, np.arange(model.n_vertices), vertices, lam=c.target_lambda_mm2,
                           n_components=c.target_components or None, init=fit, iterations=TARGET_FIT_ITERATIONS,
                           allow_scale=c.fit_scale)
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
        landmarks_used=len(terms),
        landmark_source=c.landmark_source,
        landmarks_dropped=dropped,
        diagnostics=diagnostics,
        factorisations=system.factorisations,
        cg_iterations=system.cg_iterations,
        seconds=time.perf_counter() - start_time,
    )
