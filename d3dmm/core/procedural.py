"""Procedural face surfaces on one face-only template mesh.

The built-in model is made the way the Basel Face Model was: a population of
distinct faces in full correspondence, then PCA. Here the faces come from a
parametric generator instead of scans. Each face is a relief ``h(u, v)`` over a
canonical face plane (``u`` right, ``v`` down, mm; origin at the nose tip) built
from anatomical terms (head curvature, eye sockets, brow ridge, nose, cheekbones,
lips, chin), a smooth warp of the plane (face width and height, eye spacing, nose
and chin length, jaw taper) and smooth random variation. Features move with the
warp, so a landmark is a fixed template vertex on every face.

The domain is an ellipse from just above the brows to below the chin, ears, neck
and forehead excluded, as in the paper's trimmed model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from d3dmm.core.landmarks import N_LANDMARKS

DOMAIN_CENTRE_V = 8.0
DOMAIN_HALF_WIDTH = 76.0
DOMAIN_HALF_HEIGHT = 80.0

# Canonical (u, v) of the iBUG 68 landmarks, mm. Index 0-16 is the jaw contour from
# the subject's right (image left of a frontal face) round the chin; fixed vertices,
# as 3DDFA defines them, not silhouette points.
_JAW = [(-68.0 * np.cos(np.pi * k / 16), -25.0 + 103.0 * np.sin(np.pi * k / 16)) for k in range(17)]
_BROWS = [(-55, -42), (-45, -47), (-35, -49), (-25, -48), (-16, -45),
          (16, -45), (25, -48), (35, -49), (45, -47), (55, -42)]
_NOSE = [(0, -30), (0, -20), (0, -10), (0, 0), (-12, 9), (-6, 11), (0, 12), (6, 11), (12, 9)]
_EYES = [(-47, -29), (-38, -33), (-26, -33), (-17, -29), (-26, -26), (-38, -26),
         (17, -29), (26, -33), (38, -33), (47, -29), (38, -26), (26, -26)]
_LIPS = [(-25, 36), (-16, 31), (-6, 28), (0, 29), (6, 28), (16, 31), (25, 36),
         (16, 42), (7, 45), (0, 46), (-7, 45), (-16, 42),
         (-22, 36), (-8, 34), (0, 34.5), (8, 34), (22, 36), (8, 37.5), (0, 38), (-8, 37.5)]
LANDMARK_UV = np.array(_JAW + _BROWS + _NOSE + _EYES + _LIPS, dtype=float)
assert LANDMARK_UV.shape == (N_LANDMARKS, 2)

# name: (mean, standard deviation); each drawn value is clipped to +-2.5 sd.
PARAMETERS = {
    "face_width": (1.0, 0.05), "face_height": (1.0, 0.05), "depth_scale": (1.0, 0.06),
    "head_rx": (90.0, 5.0), "jaw_taper": (0.28, 0.06), "chin_length": (0.0, 3.0),
    "eye_spacing": (0.0, 2.0), "eye_height": (0.0, 1.5), "socket_depth": (10.0, 2.0),
    "eyeball": (4.5, 0.8), "brow_ridge": (4.0, 1.5), "brow_height": (0.0, 1.5), "glabella": (3.0, 1.0),
    "nose_length": (0.0, 3.0), "nose_projection": (22.0, 3.0), "nose_width": (1.0, 0.12),
    "nose_bridge": (0.12, 0.05), "alae": (7.0, 1.5), "cheekbone": (4.0, 1.5), "cheekbone_width": (1.0, 0.08),
    "cheek_hollow": (2.0, 1.0), "mouth_width": (1.0, 0.08), "mouth_height": (0.0, 2.0),
    "upper_lip": (5.0, 1.2), "lower_lip": (5.0, 1.2), "maxilla": (7.0, 2.0),
    "chin": (5.0, 1.5), "chin_width": (1.0, 0.12),
    "skin_tone": (0.0, 1.0), "skin_red": (0.0, 1.0), "brow_dark": (0.6, 0.12), "lip_red": (0.0, 1.0),
    "iris": (0.0, 1.0),
}

# Smooth random variation: Gaussian bumps on a coarse grid of the face plane.
_RBF_GRID = 7
_RBF_SIGMA = 22.0
_RBF_SD_XY = 1.0
_RBF_SD_Z = 1.5


@dataclass(frozen=True, eq=False)
class Template:
    """The face-only template mesh in the canonical face plane.

    Attributes
    ----------
    uv : (n, 2) float, mm
    triangles : (m, 3) int, normals (right-hand rule) toward the camera (-z)
    landmark_ids : (68,) int, vertex ids
    rbf_weights : (n, g*g) float
        The smooth-variation bumps at each vertex (fixed per template, so computed once).
    """

    uv: np.ndarray
    triangles: np.ndarray
    landmark_ids: np.ndarray
    rbf_weights: np.ndarray


def _inside(uv, margin=0.0):
    du = uv[:, 0] / (DOMAIN_HALF_WIDTH - margin)
    dv = (uv[:, 1] - DOMAIN_CENTRE_V) / (DOMAIN_HALF_HEIGHT - margin)
    return du**2 + dv**2 <= 1.0


def make_template(spacing_mm=1.93):
    """Triangulate the face domain with vertices ``spacing_mm`` apart.

    Parameters
    ----------
    spacing_mm : float
        Vertex spacing; 1.93 mm gives 5998 vertices, 1.4 mm about 11k.

    Returns
    -------
    Template
    """
    if not 0.5 <= spacing_mm <= 10.0:
        raise ValueError(f"spacing_mm: expected 0.5 to 10 mm, got {spacing_mm}")
    perimeter = np.pi * (3 * (DOMAIN_HALF_WIDTH + DOMAIN_HALF_HEIGHT)
                         - np.sqrt((3 * DOMAIN_HALF_WIDTH + DOMAIN_HALF_HEIGHT) * (DOMAIN_HALF_WIDTH + 3 * DOMAIN_HALF_HEIGHT)))
    n_border = int(np.ceil(perimeter / spacing_mm))
    t = 2 * np.pi * np.arange(n_border) / n_border
    border = np.stack([DOMAIN_HALF_WIDTH * np.cos(t), DOMAIN_CENTRE_V + DOMAIN_HALF_HEIGHT * np.sin(t)], axis=1)
    # Hexagonal interior grid: near-equilateral triangles.
    dy = spacing_mm * np.sqrt(3) / 2
    rows = np.arange(-DOMAIN_HALF_HEIGHT, DOMAIN_HALF_HEIGHT + dy, dy)
    pts = []
    for i, y in enumerate(rows):
        xs = np.arange(-DOMAIN_HALF_WIDTH, DOMAIN_HALF_WIDTH + spacing_mm, spacing_mm) + (spacing_mm / 2) * (i % 2)
        pts.append(np.stack([xs, np.full_like(xs, y + DOMAIN_CENTRE_V)], axis=1))
    grid = np.concatenate(pts)
    grid = grid[_inside(grid, margin=0.6 * spacing_mm)]
    uv = np.concatenate([grid, border])
    # Snap the nearest grid vertex onto each landmark, so landmark vertices sit exactly.
    tree = cKDTree(uv[: len(grid)])
    _, nearest = tree.query(LANDMARK_UV)
    if len(np.unique(nearest)) != N_LANDMARKS:
        raise ValueError(f"spacing_mm: {spacing_mm} mm is too coarse to give each landmark its own vertex")
    uv[nearest] = LANDMARK_UV
    triangles = Delaunay(uv).simplices.astype(np.int64)
    a, b, c = uv[triangles[:, 0]], uv[triangles[:, 1]], uv[triangles[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    # With x right, y down, z forward, a normal toward -z needs a negative 2D cross product.
    flip = cross > 0
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    triangles = triangles[np.abs(cross) > 1e-9 * spacing_mm**2]
    return Template(uv=uv, triangles=triangles, landmark_ids=nearest.astype(np.int64), rbf_weights=_rbf_weights(uv))


def draw_parameters(rng):
    """Draw one identity's anatomical and albedo parameters.

    Returns
    -------
    dict
        The named parameters of ``PARAMETERS`` and ``rbf`` (g*g, 3) mm, the smooth
        random variation.
    """
    params = {}
    for name, (mean, sd) in PARAMETERS.items():
        params[name] = mean + sd * float(np.clip(rng.standard_normal(), -2.5, 2.5))
    params["rbf"] = rng.standard_normal((_RBF_GRID * _RBF_GRID, 3)) * np.array([_RBF_SD_XY, _RBF_SD_XY, _RBF_SD_Z])
    return params


def mean_parameters():
    """The parameters of the average face (no random variation)."""
    params = {name: mean for name, (mean, _) in PARAMETERS.items()}
    params["rbf"] = np.zeros((_RBF_GRID * _RBF_GRID, 3))
    return params


def _g(x, sigma):
    return np.exp(-((x / sigma) ** 2))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def relief(uv, p):
    """Height toward the camera ``(n,)`` in mm of a face at canonical points ``uv`` (n, 2)."""
    u, v = uv[:, 0], uv[:, 1]
    au = np.abs(u)
    head = 95.0 * np.sqrt(np.clip(1.0 - (u / p["head_rx"]) ** 2 - ((v + 5.0) / 120.0) ** 2, 0.02, 1.0))
    h = head
    # Nose: a ridge from the nasion to the tip, widening toward the tip.
    t = np.clip((v + 32.0) / 32.0, 0.0, 1.0)
    ridge = p["nose_projection"] * (p["nose_bridge"] + (1 - p["nose_bridge"]) * t**1.3)
    ridge = ridge * _sigmoid((v + 30.0) / 2.0) * _sigmoid(-(v - 6.0) / 2.5)
    width = p["nose_width"] * (5.0 + 6.0 * t**2)
    h = h + ridge * _g(u, width)
    h = h + p["alae"] * _g(au - 11.0 * p["nose_width"], 5.0) * _g(v - 4.0, 5.0)
    # Eyes: socket, eyeball in it, brow ridge above, glabella between.
    h = h - p["socket_depth"] * _g(au - 32.0, 15.0) * _g(v + 29.0, 11.0)
    h = h + p["eyeball"] * _g(au - 32.0, 9.0) * _g(v + 29.5, 6.0)
    h = h + p["brow_ridge"] * _g(au - 30.0, 20.0) * _g(v + 46.0, 7.0)
    h = h + p["glabella"] * _g(u, 10.0) * _g(v + 40.0, 8.0)
    # Cheeks.
    h = h + p["cheekbone"] * _g(au - 44.0 * p["cheekbone_width"], 14.0) * _g(v + 8.0, 12.0)
    h = h - p["cheek_hollow"] * _g(au - 42.0, 12.0) * _g(v - 30.0, 14.0)
    # Mouth: the maxilla's bulge, lips, the groove between them, philtrum.
    mw = p["mouth_width"]
    h = h + p["maxilla"] * _g(u, 28.0) * _g(v - 30.0, 20.0)
    h = h + p["upper_lip"] * np.exp(-((u / (20.0 * mw)) ** 4)) * _g(v - 31.0, 4.5)
    h = h + p["lower_lip"] * np.exp(-((u / (17.0 * mw)) ** 4)) * _g(v - 42.0, 5.0)
    h = h - 2.0 * np.exp(-((u / (24.0 * mw)) ** 4)) * _g(v - 36.0, 1.5)
    h = h - 0.8 * _g(u, 2.5) * _g(v - 20.0, 5.0)
    # Chin and the sulcus above it.
    h = h - 2.0 * _g(u, 14.0) * _g(v - 53.0, 4.0)
    h = h + p["chin"] * _g(u, 16.0 * p["chin_width"]) * _g(v - 67.0, 11.0)
    # Relative to the nose-tip plane's head depth, so depth_scale does not shift the face.
    return (h - 95.0) * p["depth_scale"]


def _rbf_weights(uv):
    centres_u = np.linspace(-DOMAIN_HALF_WIDTH, DOMAIN_HALF_WIDTH, _RBF_GRID)
    centres_v = np.linspace(DOMAIN_CENTRE_V - DOMAIN_HALF_HEIGHT, DOMAIN_CENTRE_V + DOMAIN_HALF_HEIGHT, _RBF_GRID)
    cu, cv = np.meshgrid(centres_u, centres_v)
    d2 = (uv[:, None, 0] - cu.reshape(-1)) ** 2 + (uv[:, None, 1] - cv.reshape(-1)) ** 2
    return np.exp(-d2 / (2 * _RBF_SIGMA**2))


def warp(uv, p):
    """Move the canonical plane points ``uv`` (n, 2) to the face's own x, y (n, 2), mm."""
    u, v = uv[:, 0], uv[:, 1]
    x = u + p["eye_spacing"] * np.tanh(u / 15.0) * _g(v + 30.0, 35.0)
    y = v.copy()
    y = y + p["eye_height"] * _g(v + 30.0, 25.0)
    y = y + p["brow_height"] * _g(v + 46.0, 10.0) * _g(u, 60.0)
    y = y + p["nose_length"] * _g(u, 15.0) * _g(v, 15.0)
    y = y + p["mouth_height"] * _g(u, 35.0) * _g(v - 36.0, 15.0)
    lower = np.clip((v - 30.0) / 58.0, 0.0, 1.0)
    y = y + p["chin_length"] * (3 * lower**2 - 2 * lower**3)
    jaw = np.clip((v - 10.0) / 78.0, 0.0, 1.0)
    x = x * (1.0 - p["jaw_taper"] * jaw**2)
    return np.stack([x * p["face_width"], y * p["face_height"]], axis=1)


def face_shape(template, params):
    """One face's vertices.

    Parameters
    ----------
    template : Template
    params : dict
        From :func:`draw_parameters` or :func:`mean_parameters`.

    Returns
    -------
    (n, 3) float, millimetres, model frame (x right, y down, z away from the camera)
    """
    xy = warp(template.uv, params)
    z = -relief(template.uv, params)
    out = np.column_stack([xy, z])
    out += template.rbf_weights @ params["rbf"]
    return out


def face_albedo(template, params):
    """One face's per-vertex albedo, ``(n, 3)`` RGB in [0, 1].

    Skin tone and redness vary; brows, irises, nostrils and lips are darker, so
    images carry the cues of a photograph. Optional ``brow_shift`` (mm, + lowers the
    eyebrows) and ``brow_width`` (mm) place a person's eyebrow hair off the population's
    (the built-in model's albedo is built without them).
    """
    u, v = template.uv[:, 0], template.uv[:, 1]
    au = np.abs(u)
    skin = np.array([0.78, 0.58, 0.47]) + params["skin_tone"] * np.array([0.07, 0.06, 0.05])
    skin = skin + params["skin_red"] * np.array([0.03, -0.01, -0.01])
    albedo = np.tile(skin, (len(u), 1))
    shift, width = params.get("brow_shift", 0.0), params.get("brow_width", 3.5)
    brow = _g(v + 49.0 - shift - 0.006 * (au - 35.0) ** 2, width) * _sigmoid((au - 13.0) / 1.5) * _sigmoid((58.0 - au) / 2.0)
    albedo *= 1.0 - np.clip(params["brow_dark"], 0.2, 0.9) * brow[:, None]
    eye = np.exp(-(((au - 32.0) / 14.0) ** 2 + ((v + 29.5) / 3.8) ** 2) ** 2)
    albedo = albedo * (1 - eye[:, None]) + eye[:, None] * np.array([0.86, 0.84, 0.80])
    iris = _g(np.hypot(au - 32.0, v + 29.5), 4.5) * eye
    iris_colour = np.array([0.30, 0.20, 0.12]) + params["iris"] * np.array([0.05, 0.06, 0.07])
    albedo = albedo * (1 - iris[:, None]) + iris[:, None] * np.clip(iris_colour, 0.05, 1)
    mw = params["mouth_width"]
    lips = np.exp(-((u / (21.0 * mw)) ** 4)) * (_g(v - 31.5, 3.0) + _g(v - 41.5, 4.0))
    lip_colour = np.array([0.66, 0.36, 0.36]) + params["lip_red"] * np.array([0.05, -0.03, -0.02])
    lips = np.clip(lips, 0, 1)
    albedo = albedo * (1 - lips[:, None]) + lips[:, None] * lip_colour
    dark = 0.6 * np.exp(-((u / (23.0 * mw)) ** 4)) * _g(v - 36.0, 1.0) + 0.6 * _g(au - 6.0, 2.5) * _g(v - 10.0, 1.8)
    albedo *= 1.0 - dark[:, None]
    return np.clip(albedo, 0.0, 1.0)
