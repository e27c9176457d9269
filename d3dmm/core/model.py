"""The morphable model value.

Model frame: x to the image right of a frontal face, y down, z away from the camera
(the nose points to -z), millimetres; a frontal face is posed by the identity rotation.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from d3dmm.core.landmarks import MIN_LANDMARKS, N_LANDMARKS
from d3dmm.core.regions import default_facial_component, narrowed_face, scan_visible_face, vertices_near

__all__ = ["MorphableModel", "default_facial_component", "vertices_near"]

ORTHONORMAL_TOLERANCE = 1e-4


@dataclass(frozen=True, eq=False)
class MorphableModel:
    """A linear shape model with landmarks, regions and an optional albedo model.

    Attributes
    ----------
    mean : (n, 3) float, millimetres, model frame
    basis : (3n, k) float
        Orthonormal columns, xyz interleaved per vertex, so a coefficient is the
        displacement in millimetres along its column.
    variances : (k,) float, mm^2, descending
        ``alpha / sqrt(variances)`` is the standardised coefficient.
    triangles : (m, 3) int
        Vertex ids, counter-clockwise seen from the camera of a frontal face.
    landmark_ids : (68,) int
        Vertex id of each iBUG 68-point landmark (0-based index), -1 where the model
        defines none; at least ``MIN_LANDMARKS`` (6) defined.
    regions : dict of str to (n,) bool
        At least ``face`` and ``facial_component``. ``face`` is narrowed to the part a
        frontal scan sees when it reaches beyond it, and defaults to that part (see
        :mod:`d3dmm.core.regions`).
    albedo_mean : (n, 3) float in [0, 1], optional
    albedo_basis : (3n, ka) float, optional
    albedo_variances : (ka,) float, optional
    metadata : dict
        JSON-serialisable description (source, seed, ...).
    """

    mean: np.ndarray
    basis: np.ndarray
    variances: np.ndarray
    triangles: np.ndarray
    landmark_ids: np.ndarray
    regions: dict = field(default_factory=dict)
    albedo_mean: np.ndarray | None = None
    albedo_basis: np.ndarray | None = None
    albedo_variances: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=float)
        if mean.ndim != 2 or mean.shape[1] != 3 or mean.shape[0] < 3:
            raise ValueError(f"model mean: expected shape (n, 3), got {mean.shape}")
        n = mean.shape[0]
        basis = np.asarray(self.basis, dtype=float)
        if basis.ndim != 2 or basis.shape[0] != 3 * n:
            raise ValueError(f"model basis: expected shape ({3 * n}, k), got {basis.shape}")
        variances = np.asarray(self.variances, dtype=float).reshape(-1)
        if variances.shape != (basis.shape[1],):
            raise ValueError(f"model variances: expected {basis.shape[1]} values, got {variances.size}")
        for name, value in (("mean", mean), ("basis", basis), ("variances", variances)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"model {name}: non-finite values")
        if np.any(variances <= 0):
            raise ValueError("model variances: expected positive values")
        if np.any(np.diff(variances) > 1e-9 * variances[0]):
            raise ValueError("model variances: expected descending order")
        gram = basis.T @ basis
        err = np.abs(gram - np.eye(gram.shape[0])).max() if gram.size else 0.0
        if err > ORTHONORMAL_TOLERANCE:
            raise ValueError(f"model basis: columns are not orthonormal (max |B^T B - I| = {err:.2e})")
        triangles = np.asarray(self.triangles)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.dtype.kind not in "iu":
            raise ValueError(f"model triangles: expected integer shape (m, 3), got {triangles.dtype} {triangles.shape}")
        if triangles.size and (triangles.min() < 0 or triangles.max() >= n):
            raise ValueError(f"model triangles: vertex ids outside [0, {n})")
        landmark_ids = np.asarray(self.landmark_ids)
        if landmark_ids.shape != (N_LANDMARKS,) or landmark_ids.dtype.kind not in "iu":
            raise ValueError(f"model landmark_ids: expected {N_LANDMARKS} integers, got {landmark_ids.dtype} {landmark_ids.shape}")
        if np.any(landmark_ids >= n) or np.any(landmark_ids < -1):
            raise ValueError(f"model landmark_ids: ids outside [0, {n}) (use -1 for undefined)")
        defined = int(np.count_nonzero(landmark_ids >= 0))
        if defined < MIN_LANDMARKS:
            raise ValueError(f"model landmark_ids: {defined} landmarks defined; d3dmm needs at least {MIN_LANDMARKS} "
                             "(a landmark mapping with the eyes, nose and mouth)")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "variances", variances)
        object.__setattr__(self, "triangles", triangles.astype(np.int64))
        object.__setattr__(self, "landmark_ids", landmark_ids.astype(np.int64))
        object.__setattr__(self, "regions", self._checked_regions(dict(self.regions), mean, triangles, landmark_ids))
        self._check_albedo(n)

    @staticmethod
    def _checked_regions(regions, mean, triangles, landmark_ids):
        n = mean.shape[0]
        for name, mask in regions.items():
            mask = np.asarray(mask)
            if mask.shape != (n,) or mask.dtype != bool:
                raise ValueError(f"model region {name!r}: expected ({n},) bool, got {mask.dtype} {mask.shape}")
            regions[name] = mask
        # The face as a frontal scan sees it (see d3dmm.core.regions): a whole-head region or
        # none at all is narrowed to that part.
        visible = scan_visible_face(mean, triangles, landmark_ids)
        face = narrowed_face(regions.get("face", np.ones(n, dtype=bool)), visible)
        if not face.any():
            corners = mean[triangles]
            area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
            flat = int(np.count_nonzero(area <= 1e-12 * max(float(np.ptp(mean)), 1.0) ** 2))
            if flat * 2 > len(triangles):  # no normals: the mesh, not the region, is at fault
                raise ValueError(f"model triangles: {flat} of {len(triangles)} have no area (repeated or collinear "
                                 "vertices)")
            raise ValueError("model region 'face': no vertex of it faces a frontal camera within the landmarks' hull")
        regions["face"] = face
        if "facial_component" not in regions:
            regions["facial_component"] = default_facial_component(mean, landmark_ids)
        for name, mask in regions.items():  # every region is scored: an empty one would be NaN everywhere
            if not mask.any():
                raise ValueError(f"model region {name!r}: no vertex")
        return regions

    def _check_albedo(self, n):
        parts = (self.albedo_mean, self.albedo_basis, self.albedo_variances)
        if all(p is None for p in parts):
            return
        if self.albedo_mean is None:
            raise ValueError("model albedo: albedo_basis or albedo_variances given without albedo_mean")
        albedo_mean = np.asarray(self.albedo_mean, dtype=float)
        if albedo_mean.shape != (n, 3) or not np.all(np.isfinite(albedo_mean)):
            raise ValueError(f"model albedo_mean: expected finite shape ({n}, 3), got {albedo_mean.shape}")
        object.__setattr__(self, "albedo_mean", albedo_mean)
        if self.albedo_basis is None and self.albedo_variances is None:
            return
        basis = np.asarray(self.albedo_basis, dtype=float)
        variances = np.asarray(self.albedo_variances, dtype=float).reshape(-1)
        if basis.ndim != 2 or basis.shape[0] != 3 * n or variances.shape != (basis.shape[1],):
            raise ValueError(
                f"model albedo_basis/albedo_variances: expected ({3 * n}, ka) and (ka,), got {basis.shape} and {variances.shape}"
            )
        object.__setattr__(self, "albedo_basis", basis)
        object.__setattr__(self, "albedo_variances", variances)

    # -- sizes -----------------------------------------------------------------
    @property
    def n_vertices(self):
        return self.mean.shape[0]

    @property
    def n_components(self):
        return self.basis.shape[1]

    @property
    def defined_landmarks(self):
        """(L,) int: the iBUG indices (0-based) that the model defines."""
        return np.flatnonzero(self.landmark_ids >= 0)

    @property
    def std(self):
        """(k,) float, mm: standard deviations of the shape coefficients."""
        return np.sqrt(self.variances)

    # -- shape ---------------------------------------------------------------
    def _coefficients(self, alpha):
        alpha = np.asarray(alpha, dtype=float).reshape(-1)
        if alpha.size > self.n_components:
            raise ValueError(f"alpha: {alpha.size} coefficients, the model has {self.n_components}")
        return alpha

    def instance(self, alpha=None):
        """Shape for coefficients ``alpha`` (mm; fewer than k means the rest are 0).

        Returns
        -------
        (n, 3) float, millimetres, model frame
        """
        if alpha is None:
            return self.mean.copy()
        alpha = self._coefficients(alpha)
        return self.mean + (self.basis[:, : alpha.size] @ alpha).reshape(-1, 3)

    def landmarks(self, alpha=None):
        """3D landmarks for coefficients ``alpha``.

        Returns
        -------
        (68, 3) float, millimetres, NaN for landmarks the model does not define
        """
        out = np.full((N_LANDMARKS, 3), np.nan)
        sub = self.landmark_submodel()
        out[sub.indices] = sub.shape(None if alpha is None else self._coefficients(alpha))
        return out

    def landmark_submodel(self, indices=None, n_components=None):
        """The model restricted to some landmarks (default: every defined one).

        Parameters
        ----------
        indices : (L,) int, optional
            iBUG indices (0-based), each defined by the model.
        n_components : int, optional

        Returns
        -------
        Submodel
        """
        indices = self.defined_landmarks if indices is None else np.asarray(indices, dtype=np.int64)
        vid = self.landmark_ids[indices]
        if np.any(vid < 0):
            raise ValueError(f"landmarks {indices[vid < 0].tolist()}: the model defines no vertex for them")
        return self.submodel(vid, n_components, indices=indices)

    def submodel(self, vertex_ids, n_components=None, indices=None):
        """The shape model of some vertices: their mean and basis rows (see :class:`Submodel`)."""
        vid = np.asarray(vertex_ids, dtype=np.int64)
        rows = (3 * vid[:, None] + np.arange(3)).reshape(-1)
        return Submodel(vid if indices is None else indices, vid, self.mean[vid], self.basis[rows, :n_components],
                        self.std[: self.basis.shape[1] if n_components is None else n_components])

    def sample_alpha(self, rng, n_components=None):
        """Draw coefficients (mm) from the Gaussian prior, ``(k,)`` or the first ``n_components``."""
        k = self.n_components if n_components is None else n_components
        return rng.standard_normal(k) * self.std[:k]

    def project_shape(self, vertices):
        """Least-squares coefficients (mm) of a shape in this model's frame: ``B^T (v - mean)``."""
        vertices = np.asarray(vertices, dtype=float)
        if vertices.shape != self.mean.shape:
            raise ValueError(f"vertices: expected shape {self.mean.shape}, got {vertices.shape}")
        return self.basis.T @ (vertices - self.mean).reshape(-1)

    def truncated(self, n_components):
        """The same model with only its first ``n_components`` shape components."""
        if not 1 <= n_components <= self.n_components:
            raise ValueError(f"n_components: expected 1..{self.n_components}, got {n_components}")
        return replace(self, basis=self.basis[:, :n_components], variances=self.variances[:n_components])

    # -- albedo --------------------------------------------------------------
    def albedo(self, beta=None):
        """Per-vertex albedo ``(n, 3)`` in [0, 1]: the mean plus ``basis @ beta``; grey without a model."""
        if self.albedo_mean is None:
            return np.full((self.n_vertices, 3), 0.7)
        out = self.albedo_mean
        if beta is not None and self.albedo_basis is not None:
            beta = np.asarray(beta, dtype=float).reshape(-1)
            out = out + (self.albedo_basis[:, : beta.size] @ beta).reshape(-1, 3)
        return np.clip(out, 0.0, 1.0)

    def sample_beta(self, rng):
        """Draw albedo coefficients from the prior; empty without an albedo basis."""
        if self.albedo_variances is None:
            return np.zeros(0)
        return rng.standard_normal(self.albedo_variances.size) * np.sqrt(self.albedo_variances)

    def vertices_near(self, centres, radius_mm):
        """(n,) bool: vertices of the mean within ``radius_mm`` of any of ``centres`` (c, 3), mm."""
        return vertices_near(self.mean, centres, radius_mm)


@dataclass(frozen=True, eq=False)
class Submodel:
    """A model's shape restricted to some vertices (its landmarks, say).

    Attributes
    ----------
    indices : (L,) int
        What the rows stand for: iBUG indices for a landmark submodel, else the vertex ids.
    vertex_ids : (L,) int
    mean : (L, 3) float, mm
    basis : (3L, k) float
        The basis rows, xyz interleaved per vertex.
    std : (k,) float, mm
        The components' standard deviations.
    """

    indices: np.ndarray
    vertex_ids: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    std: np.ndarray

    @property
    def n_components(self):
        return self.basis.shape[1]

    def shape(self, alpha=None):
        """(L, 3) float, mm: the vertices for coefficients ``alpha`` (mm; fewer than k: the rest 0)."""
        if alpha is None:
            return self.mean.copy()
        alpha = np.asarray(alpha, dtype=float).reshape(-1)[: self.n_components]
        return self.mean + (self.basis[:, : alpha.size] @ alpha).reshape(-1, 3)

    def standardised_basis(self):
        """(3L, k) float: the basis scaled by the standard deviations (mm per standardised unit)."""
        return self.basis * self.std
