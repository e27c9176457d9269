"""Optimal-step non-rigid ICP (Amberg, Romdhani, Vetter, CVPR 2007): one step's sparse system.

Each template vertex ``v_i`` gets an affine transform ``X_i`` (4 x 3) and moves to
``[v_i, 1] X_i``. One step minimises

    alpha^2 sum_(i,j) |(X_i - X_j) G|^2  +  sum_i w_i^2 |[v_i, 1] X_i - u_i|^2,

(stiffness over mesh edges, ``G = diag(1, 1, 1, gamma)``; a data target ``u_i`` with
weight ``w_i`` per vertex: closest scan points, landmarks and model-filled targets all
merge into one target per vertex, since two quadratic pulls on one point are one pull
toward their weighted mean). Its normal equations are ``A X = B`` with
``A = alpha^2 (L kron G^2) + blockdiag(w_i^2 v~_i v~_i^T)``, ``L`` the edge Laplacian:
the pattern is fixed per template, so it is computed once and only values change.
Coordinates are centred and scaled to about unit size so ``gamma = 1`` balances the
linear and translational parts, and may be rotated into the model's orientation: the
cost is invariant to a rotation of the frame (stiffness and data term are Frobenius
norms, and ``G`` commutes with ``diag(R, 1)``), and in the model's orientation the
normal matrices of different scans differ only by the face's shape and the weights,
so one factor per template preconditions them all (:func:`reference_factor`).
"""

from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp

from d3dmm.core.mesh import mesh_edges


class _Pattern:
    """The normal matrix's sparsity pattern for one mesh topology (computed once, cached)."""

    def __init__(self, n, triangles, gamma):
        edges = mesh_edges(triangles)
        m = len(edges)
        incidence = sp.coo_matrix(
            (np.r_[np.ones(m), -np.ones(m)], (np.r_[np.arange(m), np.arange(m)], np.r_[edges[:, 0], edges[:, 1]])),
            shape=(m, n),
        ).tocsr()
        laplacian = (incidence.T @ incidence).tocoo()
        g2 = np.array([1.0, 1.0, 1.0, gamma**2])
        # Stiffness entries: L[i, j] * g2[c] at (4i + c, 4j + c).
        c = np.arange(4)
        s_rows = (4 * laplacian.row[:, None] + c).reshape(-1)
        s_cols = (4 * laplacian.col[:, None] + c).reshape(-1)
        self.s_vals = (laplacian.data[:, None] * g2).reshape(-1)
        # Data entries: dense 4 x 4 blocks on the diagonal.
        a, b = np.meshgrid(c, c, indexing="ij")
        d_rows = (4 * np.arange(n)[:, None] + a.reshape(-1)).reshape(-1)
        d_cols = (4 * np.arange(n)[:, None] + b.reshape(-1)).reshape(-1)
        size = 4 * n
        # The union pattern in CSC order, and where each term's entries land in it.
        s_keys = s_cols.astype(np.int64) * size + s_rows
        d_keys = d_cols.astype(np.int64) * size + d_rows
        keys = np.unique(np.concatenate([s_keys, d_keys]))
        self.s_pos = np.searchsorted(keys, s_keys)
        self.d_pos = np.searchsorted(keys, d_keys)
        self.indices = (keys % size).astype(np.int32)
        cols = keys // size
        self.indptr = np.searchsorted(cols, np.arange(size + 1)).astype(np.int32)
        self.edges = edges
        self.nnz = len(keys)
        self.size = size


_PATTERNS = {}


def _pattern(n, triangles, gamma):
    key = (n, float(gamma), hashlib.sha1(np.ascontiguousarray(triangles, dtype=np.int64).tobytes()).hexdigest())
    if key not in _PATTERNS:
        if len(_PATTERNS) > 4:
            _PATTERNS.clear()
        _PATTERNS[key] = _Pattern(n, triangles, gamma)
    return _PATTERNS[key]


class NICPSystem:
    """The step system of optimal-step NICP for one template.

    Parameters
    ----------
    vertices : (n, 3) float, mm
        The template the affine transforms act on.
    triangles : (m, 3) int
    gamma : float
        Weight of the translational part in the stiffness term.
    scale_mm : float, optional
        Coordinate unit; default the template's RMS radius.
    rotation : (3, 3) float, optional
        The template's orientation (model to camera); the system is set up in the
        model's orientation, which changes no solution.
    """

    def __init__(self, vertices, triangles, gamma=1.0, scale_mm=None, rotation=None):
        vertices = np.asarray(vertices, dtype=float)
        n = len(vertices)
        self.n = n
        self.centre = vertices.mean(axis=0)
        self.unit = float(scale_mm or np.sqrt(np.mean(np.sum((vertices - self.centre) ** 2, axis=1))))
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
        v = (vertices - self.centre) @ self.rotation / self.unit
        self.vh = np.column_stack([v, np.ones(n)])  # (n, 4)
        pattern = _pattern(n, triangles, gamma)
        self.edges = pattern.edges
        self._s_pos, self._d_pos, self._s_vals = pattern.s_pos, pattern.d_pos, pattern.s_vals
        self.indices, self.indptr = pattern.indices, pattern.indptr
        self.nnz, self.size = pattern.nnz, pattern.size
        self._outer = (self.vh[:, :, None] * self.vh[:, None, :]).reshape(n, 16)
        self.factorisations = 0
        self.cg_iterations = 0
        self._factor = None
        self._x = None

    def matrix_values(self, alpha, weights2):
        """CSC values of the normal matrix for stiffness ``alpha`` and squared weights ``(n,)``."""
        values = np.bincount(self._s_pos, self._s_vals * alpha**2, minlength=self.nnz)
        values += np.bincount(self._d_pos, (self._outer * weights2[:, None]).reshape(-1), minlength=self.nnz)
        return values

    def matrix(self, alpha, weights2):
        """The normal matrix as ``scipy.sparse.csc_matrix`` (4n, 4n)."""
        return sp.csc_matrix((self.matrix_values(alpha, weights2), self.indices, self.indptr), shape=(self.size,) * 2)

    def rhs(self, weights2, targets):
        """Right-hand side ``(4n, 3)`` for targets ``(n, 3)`` in mm."""
        u = (np.asarray(targets, dtype=float) - self.centre) @ self.rotation / self.unit
        return (weights2[:, None, None] * self.vh[:, :, None] * u[:, None, :]).reshape(self.size, 3)

    def apply(self, x):
        """Deformed vertices ``(n, 3)`` in mm for transforms ``x`` (4n, 3)."""
        x = x.reshape(self.n, 4, 3)
        return np.einsum("na,nac->nc", self.vh, x) * self.unit @ self.rotation.T + self.centre

    def factor(self, alpha, weights2):
        """Cholesky-factor the normal matrix (cholespy reads its lower triangle)."""
        from cholespy import CholeskySolverF, MatrixType

        lower = sp.tril(self.matrix(alpha, weights2)).tocsc()
        lower.sort_indices()
        # Single precision: the factor only preconditions CG (and starts it), and float32
        # factors and solves faster; the iterations themselves run in float64.
        self._factor = CholeskySolverF(self.size, lower.indptr.astype(np.int32), lower.indices.astype(np.int32),
                                       lower.data.astype(np.float32), MatrixType.CSC)
        self.factorisations += 1

    def adopt_factor(self, factor):
        """Precondition with ``factor`` (of a similar system, e.g. :func:`reference_factor`)
        until CG fails to converge, when this system gets its own. The warm start stays."""
        self._factor = factor

    def _precondition(self, r):
        out = np.zeros(r.shape, dtype=np.float32)
        self._factor.solve(np.ascontiguousarray(r, dtype=np.float32), out)
        return out.astype(np.float64)

    def solve(self, alpha, weights2, targets, refactor=False, rtol=1e-4, max_cg=30):
        """One step: the transforms minimising the cost, as deformed vertices ``(n, 3)``, mm.

        A factorisation is expensive (about 0.4 s for 6k vertices), a solve with it
        cheap, so the last factor serves as the preconditioner of conjugate gradients,
        warm-started from the previous step, while only the weights or the stiffness
        changed a little. ``refactor`` (or CG not converging in ``max_cg`` iterations)
        makes a new factor for this system.
        """
        b = np.ascontiguousarray(self.rhs(weights2, targets))
        a = self.matrix(alpha, weights2).tocsr()
        if refactor or self._factor is None:
            self.factor(alpha, weights2)
            self._x = None
        x, converged = self._pcg(a, b, rtol, max_cg)
        if not converged:
            self.factor(alpha, weights2)
            self._x = None
            x, _ = self._pcg(a, b, rtol, max_cg)
        self._x = x
        return self.apply(x)

    def _pcg(self, a, b, rtol, max_iter):
        """Conjugate gradients on the three right-hand sides at once, preconditioned by the factor."""
        x = self._x.copy() if self._x is not None else self._precondition(b)
        r = b - a @ x
        norm_b = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
        if (np.linalg.norm(r, axis=0) / norm_b).max() < rtol:
            return x, True
        z = self._precondition(r)
        p = z.copy()
        rz = np.sum(r * z, axis=0)
        for _ in range(max_iter):
            ap = a @ p
            step = rz / np.sum(p * ap, axis=0)
            x += step * p
            r -= step * ap
            self.cg_iterations += 1
            if (np.linalg.norm(r, axis=0) / norm_b).max() < rtol:
                return x, True
            z = self._precondition(r)
            rz_new = np.sum(r * z, axis=0)
            p = z + (rz_new / rz) * p
            rz = rz_new
        return x, False


_REFERENCE = {}


def reference_factor(mean, triangles, alpha, gamma=1.0):
    """A cached single-precision factor of the system of a template's mean shape (model
    orientation, unit weights, stiffness ``alpha``), to precondition every scan's system."""
    mean = np.ascontiguousarray(mean, dtype=np.float64)
    key = (float(alpha), float(gamma), hashlib.sha1(mean.tobytes()).hexdigest(),
           hashlib.sha1(np.ascontiguousarray(triangles, dtype=np.int64).tobytes()).hexdigest())
    if key not in _REFERENCE:
        if len(_REFERENCE) > 4:
            _REFERENCE.clear()
        system = NICPSystem(mean, triangles, gamma)
        system.factor(alpha, np.ones(len(mean)))
        _REFERENCE[key] = system._factor
    return _REFERENCE[key]
