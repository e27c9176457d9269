"""An active appearance model: shape model, reference frame, appearance per pyramid level; its file.

- Shape: ``N(s0 + S p; q)``: the mean shape ``s0`` (centred, at the reference frame's scale)
  plus orthonormal modes ``S`` (Procrustes-aligned PCA), under a global similarity ``N`` whose
  four parameters ``q`` are coefficients of the orthonormalised similarity basis of ``s0``
  (scale-rotation ``s0`` and its quarter turn, the two translations; Matthews and Baker 2004,
  section 4.2). ``S`` is orthogonal to that basis, so ``q`` and then ``p`` of any shape are two
  projections (:meth:`ShapeModel.project`), exactly for a shape of the model.
- Reference frame (per level): the integer pixels of the mean shape's Delaunay triangulation,
  at the level's scale (level ``l`` is the frame shrunk by ``2**l``), with their triangle and
  barycentric coordinates, so the warp to a shape is one sparse product.
- Appearance (per level): mean ``A0`` and orthonormal modes ``A`` of the shape-free features
  (grey levels, normalised to zero mean and unit variance, or image gradient orientations),
  and optionally the Cootes et al. (1998) update matrix learned by regression.

The file is one ``.npz`` without pickle (:func:`save_aam`, :func:`load_aam`), format
``AAM_FORMAT_VERSION``; every field's shape is checked on loading, naming the file and field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from d3dmm.io.fileio import NpzReader, save_npz

from .warp import PiecewiseAffine

AAM_FORMAT_VERSION = 1
FEATURES = ("grey", "igo")  # the feature images an AAM models (d3dmm.aam.image)
FITTER_NAMES = ("icia", "simultaneous", "forward_additive", "cootes")  # d3dmm.aam.fitters.FITTERS
FEATURE_CHANNELS = {"grey": 1, "igo": 2}
MAX_LEVELS = 8
MAX_REFERENCE_PX = 1024  # the reference frame's larger side at the finest level, at most


@dataclass(eq=False)
class ShapeModel:
    """The shape model ``N(mean + basis p; q)`` (see the module docstring).

    Attributes
    ----------
    mean : (n, 2) float
        Centred on the origin, in reference frame pixels.
    basis : (2n, k) float
        Orthonormal columns orthogonal to the similarity basis, x and y interleaved per point.
    variances : (k,) float
        Of ``p`` over the training shapes (px^2 of the reference frame).
    """

    mean: np.ndarray
    basis: np.ndarray
    variances: np.ndarray

    def __post_init__(self):
        self.mean = np.asarray(self.mean, dtype=float)
        self.basis = np.asarray(self.basis, dtype=float)
        self.variances = np.asarray(self.variances, dtype=float)
        n = len(self.mean)
        self.norm = float(np.linalg.norm(self.mean))
        if not self.norm > 0:
            raise ValueError("shape model: the mean shape is one point")
        perp = np.column_stack([-self.mean[:, 1], self.mean[:, 0]])
        ones_x = np.tile([1.0, 0.0], n)
        ones_y = np.tile([0.0, 1.0], n)
        self.similarity_basis = np.column_stack([self.mean.ravel() / self.norm, perp.ravel() / self.norm,
                                                 ones_x / np.sqrt(n), ones_y / np.sqrt(n)])
        # Both bases side by side: the warp's Jacobian at the identity, per point (n, 2, 4 + k).
        self.full_basis = np.hstack([self.similarity_basis, self.basis]).reshape(n, 2, -1)

    @property
    def n_points(self):
        return len(self.mean)

    @property
    def n_modes(self):
        return self.basis.shape[1]

    @property
    def n_parameters(self):
        """4 similarity parameters and the modes."""
        return 4 + self.n_modes

    def scaled(self, factor, modes=None):
        """The same model in a frame ``factor`` times as large (a pyramid level: 1 / 2**l), with
        its first ``modes`` modes (default all)."""
        k = self.n_modes if modes is None else int(modes)
        return ShapeModel(self.mean * factor, self.basis[:, :k], self.variances[:k] * factor**2)

    def similarity(self, q):
        """``(M (2, 2), t (2,))`` of the similarity with parameters ``q`` (4,): ``x -> M x + t``."""
        a, b = q[0] / self.norm, q[1] / self.norm
        root = np.sqrt(self.n_points)
        return np.array([[1.0 + a, -b], [b, 1.0 + a]]), np.array([q[2] / root, q[3] / root])

    def similarity_parameters(self, matrix, t):
        """``q`` (4,) of the similarity ``x -> matrix x + t`` (its scale-rotation part is read
        as ``[[c, -s], [s, c]]``)."""
        c, s = 0.5 * (matrix[0, 0] + matrix[1, 1]), 0.5 * (matrix[1, 0] - matrix[0, 1])
        root = np.sqrt(self.n_points)
        return np.array([(c - 1.0) * self.norm, s * self.norm, t[0] * root, t[1] * root])

    def instance(self, params):
        """The shape (n, 2) of parameters ``[q (4), p (k)]``."""
        params = np.asarray(params, dtype=float)
        matrix, t = self.similarity(params[:4])
        y = self.mean + (self.basis @ params[4 : self.n_parameters]).reshape(-1, 2)
        return y @ matrix.T + t

    def project(self, shape):
        """``[q, p]`` of the model's shape nearest ``shape`` (n, 2): ``q`` by projection onto the
        similarity basis, then ``p`` of the shape with that similarity undone."""
        shape = np.asarray(shape, dtype=float)
        q = self.similarity_basis.T @ (shape - self.mean).ravel()
        matrix, t = self.similarity(q)
        y = (shape - t) @ np.linalg.inv(matrix).T
        return np.concatenate([q, self.basis.T @ (y - self.mean).ravel()])

    def clamp(self, params, limit):
        """``params`` with each mode's coefficient within ``limit`` standard deviations (a copy;
        the similarity and anything past the modes as they are)."""
        out = np.array(params, dtype=float)
        bound = limit * np.sqrt(self.variances)
        out[4 : self.n_parameters] = np.clip(out[4 : self.n_parameters], -bound, bound)
        return out

    def shape_jacobian(self, params):
        """d shape / d params at ``params``: (n, 2, 4 + k)."""
        matrix, _ = self.similarity(params[:4])
        n, k = self.n_points, self.n_modes
        y = self.mean + (self.basis @ params[4 : self.n_parameters]).reshape(-1, 2)
        out = np.empty((n, 2, 4 + k))
        out[:, :, 0] = y / self.norm
        out[:, 0, 1], out[:, 1, 1] = -y[:, 1] / self.norm, y[:, 0] / self.norm
        out[:, :, 2] = [1.0 / np.sqrt(n), 0.0]
        out[:, :, 3] = [0.0, 1.0 / np.sqrt(n)]
        out[:, :, 4:] = np.einsum("ab,nbk->nak", matrix, self.basis.reshape(n, 2, k))
        return out


@dataclass(eq=False)
class ReferenceFrame:
    """The pixels of a pyramid level's reference frame and their place in the mesh.

    Attributes
    ----------
    mean : (n, 2) float
        The mean shape at this level (centred, level pixels).
    triangles : (t, 3) int
    origin : (2,) int
        The frame's image pixel (0, 0) is the point ``origin`` of the centred coordinates.
    size : (height, width)
    pixels : (P, 2) float
        The frame's pixels inside the mesh (centred coordinates), row by row.
    rows, cols : (P,) int
        Their place in the frame's ``size`` image.
    """

    mean: np.ndarray
    triangles: np.ndarray

    def __post_init__(self):
        self.warp = PiecewiseAffine(self.mean, self.triangles)
        lo = np.floor(self.mean.min(axis=0)).astype(int)
        hi = np.ceil(self.mean.max(axis=0)).astype(int)
        self.origin = lo
        self.size = (int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1))
        if max(self.size) > MAX_REFERENCE_PX:
            raise ValueError(f"reference frame: {self.size[1]}x{self.size[0]} px, at most {MAX_REFERENCE_PX} a side")
        ys, xs = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
        grid = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
        which, bary = self.warp.locate(grid)
        inside = which >= 0
        self.pixels = grid[inside]
        self.which, self.bary = which[inside], bary[inside]
        self.rows = (self.pixels[:, 1] - lo[1]).astype(np.intp)
        self.cols = (self.pixels[:, 0] - lo[0]).astype(np.intp)
        if len(self.pixels) < 16:
            raise ValueError(f"reference frame: {len(self.pixels)} pixels inside the mean shape; at least 16")
        # Mean shape vertices -> pixels (P, n), and the warp's Jacobian at the identity is its
        # product with the shape basis.
        self.weights = self.warp.weights(self.which, self.bary)

    @property
    def n_pixels(self):
        return len(self.pixels)

    def points(self, shape):
        """Where the frame's pixels land for the mesh moved onto ``shape`` (n, 2): (P, 2)."""
        return self.weights @ shape

    def image(self, values, fill=0.0):
        """Values (P,) or (C, P) laid out as the frame's image(s) (fill outside the mesh)."""
        values = np.asarray(values)
        lead = values.shape[:-1]
        out = np.full(lead + self.size, fill, dtype=values.dtype if values.dtype.kind == "f" else float)
        out[..., self.rows, self.cols] = values
        return out

    def gradient(self, values):
        """The frame's image gradient (d/dx, d/dy) of ``values`` (C, P) at its pixels: (C, 2, P).

        Outside the mesh, each pixel takes its nearest inside pixel's value first, so the
        border's central differences see the face, not the background.
        """
        from scipy import ndimage

        values = np.atleast_2d(values)
        inside = np.zeros(self.size, bool)
        inside[self.rows, self.cols] = True
        _, (ri, ci) = ndimage.distance_transform_edt(~inside, return_indices=True)
        out = np.empty((len(values), 2, self.n_pixels))
        for c, v in enumerate(values):
            img = self.image(v.astype(float))[ri, ci]
            gy, gx = np.gradient(img)
            out[c, 0], out[c, 1] = gx[self.rows, self.cols], gy[self.rows, self.cols]
        return out

    @cached_property
    def incidences(self):
        """The (vertex, triangle, corner) incidences of the mesh: three (I,) int arrays."""
        tri = self.triangles
        return (tri.reshape(-1), np.repeat(np.arange(len(tri)), 3), np.tile(np.arange(3), len(tri)))


@dataclass(eq=False)
class AAMLevel:
    """One pyramid level: the frame shrunk by ``scale``, its appearance, the Cootes update.

    Attributes
    ----------
    scale : float
        1 / 2**level: level pixels per frame pixel.
    shape : ShapeModel
        At this level's scale.
    frame : ReferenceFrame
    appearance_mean : (C P,) float
        ``A0``, channel by channel.
    appearance_basis : (C P, m) float, orthonormal columns
    appearance_variances : (m,) float
    cootes : LinearRegressor or None
        Residual ``(C P,)`` to parameter update ``[q, p, lambda]`` (4 + k + m + 1,).
    basis : (C P, m + 1) float, orthonormal columns
        What the fitters project out or solve for: the direction of ``A0`` (a gain on the mean
        appearance: a sampled texture has unit variance, ``A0`` less, and the gain absorbs the
        difference) and the modes, orthonormalised.
    """

    scale: float
    shape: ShapeModel
    frame: ReferenceFrame
    appearance_mean: np.ndarray
    appearance_basis: np.ndarray
    appearance_variances: np.ndarray
    cootes: object = None

    def __post_init__(self):
        columns = np.column_stack([self.appearance_mean, self.appearance_basis])
        q, r = np.linalg.qr(columns)
        self.basis = q * np.where(np.diag(r) < 0, -1.0, 1.0)

    @property
    def n_appearance(self):
        """Appearance parameters a fit carries: the gain on ``A0`` and the modes."""
        return self.basis.shape[1]


@dataclass(eq=False)
class AAM:
    """An active appearance model (see the module docstring).

    Attributes
    ----------
    shape : ShapeModel
        At the finest level (the reference frame's scale).
    triangles : (t, 3) int
        The mean shape's Delaunay triangulation.
    levels : list of AAMLevel
        Finest first (``levels[l].scale == 2**-l``).
    features : {"grey", "igo"}
    box_shape : (n, 2) float
        The mean of the training shapes in their landmark box (centre 0, larger side 1): where
        a fit from a face box starts.
    meta : dict
        How it was built (JSON).
    """

    shape: ShapeModel
    triangles: np.ndarray
    levels: list
    features: str = "grey"
    box_shape: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_points(self):
        return self.shape.n_points

    @property
    def channels(self):
        return FEATURE_CHANNELS[self.features]

    def start_in_box(self, box):
        """The start shape (n, 2) for a landmark box (x0, y0, x1, y1): ``box_shape`` placed in it."""
        x0, y0, x1, y1 = (float(v) for v in box)
        side = max(x1 - x0, y1 - y0)
        return self.box_shape * side + [(x0 + x1) / 2, (y0 + y1) / 2]

    def start_from_points(self, points, indices):
        """The mean shape placed by a similarity onto known points: ``points`` (m, 2) of the
        landmarks ``indices`` (m,), m >= 3 (the curvature start's five)."""
        from d3dmm.core.similarity import similarity_2d

        s, rotation, t = similarity_2d(self.shape.mean[np.asarray(indices)], points)
        return s * self.shape.mean @ rotation.T + t


def level_modes(n_modes, n_levels):
    """Shape modes per level, finest first: all at the finest, half as many a level coarser (at
    least 2): a coarse level, which sees the face's layout, moves the shape's large modes only."""
    return [int(min(n_modes, max(2, n_modes // 2**level))) for level in range(n_levels)]


def make_levels(shape, triangles, n_levels, modes=None):
    """The shape model and reference frame of each level, finest first: ``[(scale, shape, frame)]``.

    ``modes``: the shape modes of each level (default :func:`level_modes`)."""
    modes = level_modes(shape.n_modes, n_levels) if modes is None else modes
    out = []
    for level in range(n_levels):
        scale = 0.5**level
        scaled = shape.scaled(scale, modes[level])
        out.append((scale, scaled, ReferenceFrame(scaled.mean, triangles)))
    return out


def save_aam(aam, path):
    """Write ``aam`` to one ``.npz`` (no pickle), atomically."""
    arrays = {"format_version": np.array(AAM_FORMAT_VERSION), "shape/mean": aam.shape.mean,
              "shape/basis": aam.shape.basis, "shape/variances": aam.shape.variances, "triangles": aam.triangles,
              "box_shape": aam.box_shape}
    for l, level in enumerate(aam.levels):
        arrays[f"level{l}/appearance_mean"] = level.appearance_mean
        arrays[f"level{l}/appearance_basis"] = level.appearance_basis
        arrays[f"level{l}/appearance_variances"] = level.appearance_variances
        if level.cootes is not None:
            arrays.update(level.cootes.to_arrays(f"level{l}/cootes/"))
    meta = {**aam.meta, "features": aam.features, "levels": len(aam.levels),
            "level_modes": [level.shape.n_modes for level in aam.levels]}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    save_npz(path, arrays)


def load_aam(path):
    """Read an AAM file.

    Raises
    ------
    ValueError
        Naming the file: another format version, a missing field, a field of the wrong shape
        or dtype, non-finite values, triangle ids outside the points, a basis that is not
        orthonormal, an unknown feature kind.
    """
    from d3dmm.fit.regressor import LinearRegressor

    r = NpzReader(path)
    r.version(AAM_FORMAT_VERSION, "AAM format")
    meta = r.json("meta")
    if not isinstance(meta, dict):
        raise ValueError(f"{r.path}: field 'meta' must be a JSON object")
    features, n_levels = meta.get("features"), meta.get("levels")
    if features not in FEATURES:
        raise ValueError(f"{r.path}: meta field 'features': expected one of {', '.join(FEATURES)}, got {features!r}")
    if type(n_levels) is not int or not 1 <= n_levels <= MAX_LEVELS:
        raise ValueError(f"{r.path}: meta field 'levels': expected an integer 1..{MAX_LEVELS}, got {n_levels!r}")
    if meta.get("fitter", "icia") not in FITTER_NAMES:
        raise ValueError(f"{r.path}: meta field 'fitter': expected one of {', '.join(FITTER_NAMES)}, got "
                         f"{meta.get('fitter')!r}")
    for key, high in (("iterations", 1000), ("starts", 9)):
        value = meta.get(key, 1)
        if type(value) is not int or not 1 <= value <= high:
            raise ValueError(f"{r.path}: meta field {key!r}: expected an integer 1..{high}, got {value!r}")
    mean = r.get("shape/mean", kind="f", shape=(None, 2), finite=True)
    n = len(mean)
    if n < 3:
        raise ValueError(f"{r.path}: field 'shape/mean' has {n} points, at least 3")
    basis = r.get("shape/basis", kind="f", shape=(2 * n, None), finite=True)
    k = basis.shape[1]
    variances = r.get("shape/variances", kind="f", shape=(k,), finite=True)
    triangles = r.get("triangles", kind="iu", shape=(None, 3))
    if len(triangles) == 0 or triangles.min() < 0 or triangles.max() >= n:
        raise ValueError(f"{r.path}: field 'triangles': vertex ids must lie in 0..{n - 1}")
    box_shape = r.get("box_shape", kind="f", shape=(n, 2), finite=True)
    _check_orthonormal(r.path, "shape/basis", basis)
    if np.any(variances < 0):
        raise ValueError(f"{r.path}: field 'shape/variances' has negative values")
    if abs(mean.mean(axis=0)).max() > 1e-6 * max(1.0, np.abs(mean).max()):
        raise ValueError(f"{r.path}: field 'shape/mean' is not centred on the origin")
    modes = meta.get("level_modes", level_modes(k, n_levels))
    if (not isinstance(modes, list) or len(modes) != n_levels
            or not all(type(v) is int and 0 <= v <= k for v in modes)):
        raise ValueError(f"{r.path}: meta field 'level_modes': expected {n_levels} integers in 0..{k}, got {modes!r}")
    try:
        shape = ShapeModel(mean, basis, variances)
        geometry = make_levels(shape, triangles, n_levels, modes)
    except ValueError as exc:
        raise ValueError(f"{r.path}: {exc}") from None
    similar = np.abs(shape.similarity_basis.T @ basis).max() if k else 0.0
    if similar > 1e-6:
        raise ValueError(f"{r.path}: field 'shape/basis' is not orthogonal to the mean shape's similarity basis")
    channels = FEATURE_CHANNELS[features]
    levels = []
    for l, (scale, level_shape, frame) in enumerate(geometry):
        size = channels * frame.n_pixels
        a0 = r.get(f"level{l}/appearance_mean", kind="f", shape=(size,), finite=True)
        basis_a = r.get(f"level{l}/appearance_basis", kind="f", shape=(size, None), finite=True)
        _check_orthonormal(r.path, f"level{l}/appearance_basis", basis_a)
        variances_a = r.get(f"level{l}/appearance_variances", kind="f", shape=(basis_a.shape[1],), finite=True)
        cootes = None
        if f"level{l}/cootes/w" in r:
            cootes = LinearRegressor.from_arrays(r, f"level{l}/cootes/", size,
                                                 level_shape.n_parameters + basis_a.shape[1] + 1)
        levels.append(AAMLevel(scale, level_shape, frame, a0, basis_a, variances_a, cootes))
    return AAM(shape, triangles.astype(np.int64), levels, features, box_shape, meta)


def _check_orthonormal(path, name, basis, tolerance=1e-6):
    if basis.shape[1] > basis.shape[0]:
        raise ValueError(f"{path}: field {name!r} has more columns ({basis.shape[1]}) than rows ({basis.shape[0]})")
    gram = basis.T @ basis
    if basis.shape[1] and np.abs(gram - np.eye(len(gram))).max() > tolerance:
        raise ValueError(f"{path}: field {name!r}: the columns are not orthonormal")
