"""Landmarks found on the scan itself, by the surface's curvature (no image landmarks).

As Li, Hahn and Han (2012) locate the face on a 3D surface: principal curvatures of the
smoothed range image (its mean and Gaussian curvature and Koenderink's shape index), then
points with a known curvature signature, placed by the face's geometry:

1. the nose tip (iBUG 30): candidates are the caps (shape index near 1) standing farthest
   out of the surface round them;
2. from each candidate the model's mean face is placed on the scan (turned to a few yaws,
   then rigid ICP), and the candidate whose placement lies closest to the scan wins;
3. each landmark is the point of its curvature signature near the placed mean's vertex: the
   highest for the nose tip, the deepest for the sellion (27), the subnasale (33) and the
   inner eye corners (39, 42; where an eye is a hole, as scanners leave it, its deepest rim).

No cap standing :data:`MIN_TIP_HEIGHT_MM` out of the surface, or a mean face lying farther
than :data:`MAX_PLACEMENT_MM` from the scan wherever it is put: no face (:class:`NoFaceError`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from d3dmm.core.mesh import vertex_normals
from d3dmm.evaluation.rigid import rigid_icp

from .fit import ModelFit, fit_model
from .scan import Matching, Scan

# The smoothing of the depth before differentiating (mm): the scan's noise out, the nose in.
SMOOTH_MM = 2.5
# The surround a point's height is measured against (mm): wider than a nose.
SURROUND_MM = 14.0
# How far out of its surround a nose tip stands at least (mm); adult noses: about 15-25.
MIN_TIP_HEIGHT_MM = 6.0
# The points found: sellion, nose tip, subnasale, inner eye corners (iBUG indices), and
# their median distance (mm) from the true vertex on the synthetic scans (typical and hard
# defects, benchmarks/bench_registration.py), the spread they are weighed by in registration.
LANDMARKS = (27, 30, 33, 39, 42)
SPREAD_MM = {27: 1.8, 30: 0.9, 33: 1.3, 39: 2.6, 42: 2.6}
NOSE_TIP = 30
# Nose-tip candidates tried, the yaws the mean face is turned to from each (degrees), and
# every how-many-th mean vertex the rigid ICP uses (speed).
TIP_CANDIDATES = 2
YAWS_DEG = (-20.0, 0.0, 20.0)
FACE_STRIDE = 4
# The mean face placed on a face scan lies within this of it (trimmed mean distance, mm).
MAX_PLACEMENT_MM = 3.0
# The shape fits from the placed mean: count, components, prior weight (mm^2).
SHAPE_FITS = 6
SHAPE_COMPONENTS = 60
SHAPE_LAMBDA_MM2 = 3.0
# Points this close to a hole or the scan's edge (mm) are not candidates: derivatives there are not the face's.
BORDER_MM = 2.0


class NoFaceError(ValueError):
    """The scan's curvature shows no face."""


@dataclass(eq=False)
class SurfaceCurvature:
    """Curvature of a range image's surface, per pixel (NaN where invalid).

    Attributes
    ----------
    depth : (H, W) float, mm
        The smoothed depth.
    mean, gaussian : (H, W) float, 1/mm and 1/mm^2
        Mean curvature (positive where the surface bulges toward the camera) and Gaussian.
    shape_index : (H, W) float in [-1, 1]
        Koenderink's: 1 a cap, 0.5 a ridge, 0 a saddle, -0.5 a rut, -1 a cup (toward the camera).
    height : (H, W) float, mm
        How far each point stands toward the camera out of its surround.
    inside : (H, W) bool
        Valid and at least :data:`BORDER_MM` from a hole or the edge.
    """

    depth: np.ndarray
    mean: np.ndarray
    gaussian: np.ndarray
    shape_index: np.ndarray
    height: np.ndarray
    inside: np.ndarray


def _smooth(values, valid, sigma_px):
    """Normalised convolution: a Gaussian blur of the valid values only."""
    v = np.where(valid, values, 0.0)
    weight = ndimage.gaussian_filter(valid.astype(float), sigma_px)
    out = ndimage.gaussian_filter(v, sigma_px) / np.maximum(weight, 1e-9)
    return np.where(valid, out, np.nan)


def pixel_spacing_mm(points):
    """The range image's pixel pitch (mm): median distance of horizontal neighbours' x."""
    dx = np.abs(np.diff(points[..., 0], axis=1))
    dx = dx[np.isfinite(dx) & (dx > 0)]
    if len(dx) == 0:
        raise NoFaceError("no face found on the scan: fewer than two valid neighbouring pixels")
    return float(np.median(dx))


def surface_curvature(points):
    """:class:`SurfaceCurvature` of a range image ``points`` (H, W, 3), camera-frame mm, NaN where invalid."""
    valid = np.isfinite(points).all(axis=-1)
    pitch = pixel_spacing_mm(points)
    z = _smooth(points[..., 2].astype(float), valid, SMOOTH_MM / pitch)
    zy, zx = np.gradient(z, pitch)
    zxy, zxx = np.gradient(zx, pitch)
    zyy, _ = np.gradient(zy, pitch)
    g = 1.0 + zx**2 + zy**2
    # z grows away from the camera: a bump toward it is a minimum of z (positive second derivatives).
    gaussian = (zxx * zyy - zxy**2) / g**2
    mean = ((1 + zx**2) * zyy - 2 * zx * zy * zxy + (1 + zy**2) * zxx) / (2 * g**1.5)
    root = np.sqrt(np.maximum(mean**2 - gaussian, 0.0))
    k1, k2 = mean + root, mean - root
    shape_index = (2 / np.pi) * np.arctan2(k1 + k2, k1 - k2)
    surround = _smooth(points[..., 2].astype(float), valid, SURROUND_MM / pitch)
    height = surround - z
    inside = ndimage.binary_erosion(valid, iterations=max(1, int(round(BORDER_MM / pitch))), border_value=0)
    return SurfaceCurvature(z, mean, gaussian, shape_index, height, inside & np.isfinite(shape_index))


def _peaks(score, radius_px, count):
    """Up to ``count`` local maxima of ``score`` (finite), highest first, ``radius_px`` apart."""
    finite = np.where(np.isfinite(score), score, -np.inf)
    local = finite == ndimage.maximum_filter(finite, size=2 * radius_px + 1)
    rc = np.argwhere(local & np.isfinite(score))
    order = np.argsort(-finite[rc[:, 0], rc[:, 1]])
    return [tuple(rc[i]) for i in order[:count]]


@dataclass(eq=False)
class CurvatureLandmarks:
    """What :func:`find_landmarks` found.

    Attributes
    ----------
    points : dict of int -> (3,) float, camera-frame mm
        iBUG index (of :data:`LANDMARKS` the model defines) to the landmark on the scan.
    fit : ModelFit
        The 3DMM fitted to the scan's geometry alone, from which they are read.
    placement_mm : float
        How far the placed mean face lay from the scan (trimmed mean distance).
    """

    points: dict
    fit: object
    placement_mm: float


def find_landmarks(points, model):
    """Curvature landmarks of a face scan.

    The nose tip's candidates are the caps standing farthest out of the surface; from each,
    the model's mean face is placed (turned to a few yaws, then rigid ICP) and the one that
    lies on the scan best wins. From that placement the 3DMM is fitted to the scan's
    geometry alone (point to plane), and the landmarks are its landmark vertices: the
    curvature finds the face and the nose, the face's geometry the rest (an eye's corner
    often lies in a hole, where scanners leave the eye).

    Parameters
    ----------
    points : (H, W, 3) float, camera-frame mm; NaN where invalid
    model : MorphableModel
        Whose mean face and landmark vertices say where the landmarks lie relative to the tip.

    Returns
    -------
    CurvatureLandmarks

    Raises
    ------
    NoFaceError
        "no face found on the scan: ..." with what was missing.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points: expected shape (H, W, 3), got {points.shape}")
    ids = {i: int(model.landmark_ids[i]) for i in LANDMARKS if model.landmark_ids[i] >= 0}
    if NOSE_TIP not in ids:
        raise ValueError("curvature landmarks: the model defines no nose tip (iBUG 30)")
    c = surface_curvature(points)
    pitch = pixel_spacing_mm(points)
    surface = points.copy()
    surface[..., 2] = c.depth
    cap = c.inside & (c.shape_index > 0.5) & (c.mean > 0) & (c.height >= MIN_TIP_HEIGHT_MM)
    candidates = _peaks(np.where(cap, c.height, np.nan), max(1, int(round(15.0 / pitch))), TIP_CANDIDATES)
    if not candidates:
        raise NoFaceError(f"no face found on the scan: nothing stands out of it like a nose tip (a cap at least "
                          f"{MIN_TIP_HEIGHT_MM:g} mm out of the surface round it)")
    valid = np.isfinite(surface).all(axis=-1)
    cloud = surface[valid]
    tree = cKDTree(cloud)
    mean = model.mean
    face = mean[::FACE_STRIDE] - mean[ids[NOSE_TIP]]
    best = None
    for rc in candidates:
        tip = surface[rc]
        for yaw in np.radians(YAWS_DEG):
            turn = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
            start = face @ turn.T + tip
            rotation, translation = rigid_icp(start, cloud, iterations=15, trim=0.7, tree=tree)
            moved = start @ rotation.T + translation
            distance, _ = tree.query(moved)
            score = float(np.mean(np.sort(distance)[: int(0.7 * len(distance))]))
            if best is None or score < best[0]:
                best = (score, turn, rotation, translation, tip)
    score, turn, rotation, translation, tip = best
    if score > MAX_PLACEMENT_MM:
        raise NoFaceError(f"no face found on the scan: the mean face lies {score:.1f} mm from it at best "
                          f"(a face: under {MAX_PLACEMENT_MM:g})")
    # The placed mean, as a model fit: x -> (x - mean_tip) turn^T + tip, then the ICP's motion.
    offset = (tip - mean[ids[NOSE_TIP]] @ turn.T) @ rotation.T + translation
    k = min(SHAPE_COMPONENTS, model.n_components)
    fit = ModelFit(np.zeros(k), 1.0, rotation @ turn, offset)
    # The shape, from the scan's geometry alone: point-to-plane 3DMM fits to the closest points.
    scan = Scan(points, border_px=2)
    matching = Matching(10.0, 45.0, reject_border=True, point_to_plane=False)
    for _ in range(SHAPE_FITS):
        current = fit.vertices(model)
        raw, accepted, _, normals = scan.match_with_normals(current, vertex_normals(current, model.triangles), matching)
        if accepted.sum() < 3:
            break
        use = np.flatnonzero(accepted)[::FACE_STRIDE]  # a placement needs no full resolution
        fit = fit_model(model, use, raw[use], lam=SHAPE_LAMBDA_MM2 / FACE_STRIDE, n_components=k, init=fit,
                        iterations=2, normals=normals[use], tangent_weight=0.01, allow_scale=False)
    vertices = fit.vertices(model)
    return CurvatureLandmarks({i: vertices[v].astype(float) for i, v in ids.items()}, fit, score)

