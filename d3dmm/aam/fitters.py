"""The four AAM fitters behind one interface: ``fit(image, initial_shape) -> AAMResult``.

Every fitter works coarse to fine over the model's pyramid in the fitting frame
(:func:`d3dmm.aam.image.fitting_frame`) and stops a level when its shape moves less than
``tolerance`` px (root mean square over the points) or after ``iterations`` steps. With
``starts`` > 1 the coarsest level runs from the start and from copies shifted round it
(``START_OFFSETS``), and the lowest final error goes on to the finer levels. Every shape mode
stays within ``MODE_LIMIT`` standard deviations. The Gauss-Newton ones run on the optimisation
core (:func:`d3dmm.optim.gauss_newton.iterate`):

- ``icia``: inverse compositional, project-out (Matthews and Baker 2004; the 2012 text's
  ICIA): the steepest-descent images ``grad A0 dW/dp`` of the mean appearance, projected out of
  the appearance basis (the gain on ``A0`` and the modes), and their Hessian are computed once
  per level; an iteration samples the image, forms ``SD^T r`` (a
  :class:`~d3dmm.optim.gauss_newton.NormalEquations` term with the precomputed Hessian) and
  composes the warp with the inverse of the increment (:func:`compose`: each vertex through the
  current warp's triangles round it, averaged, then the composed mesh projected onto the shape
  model), the core's ``update`` hook;
- ``simultaneous``: inverse compositional with the appearance parameters solved with the warp
  (Baker, Gross and Matthews 2003): the steepest-descent images of the current appearance
  ``A0 + sum lambda_i A_i`` are recomputed each iteration, the normal equations of
  ``[warp, lambda]`` assembled by blocks;
- ``forward_additive``: Lucas-Kanade, project-out: the Jacobian ``grad I(W) dW/dp`` of the
  warped image (its normalisation included) recomputed at every iteration, the step added to
  ``[q, p]`` (:class:`~d3dmm.optim.gauss_newton.Residuals`, the core forms ``J^T J``);
- ``cootes``: Cootes, Edwards and Taylor 1998: the update ``[q, p, lambda]`` predicted from
  the residual ``g_image - g_model`` by the matrix learned by regression (ridge, through the
  supervised-descent core, ``d3dmm.training.aam``), tried with the step sizes 1, 0.5, 0.25,
  0.125 until one lowers the error (none: the level has converged).

Convergence diagnostics: an error (mean squared residual per feature value, of the fitter's
own objective) that rises three iterations in a row (each rise more than ``RISE`` of the last
error: rounding-level wobbles near a minimum are no divergence) stops the fit as diverged, as
does a shape that leaves the frame or changes its size by more than ``MAX_SIZE_CHANGE`` times;
:attr:`AAMResult.converged` is then False, ``reason`` says why, and the shape is the diverging
level's lowest-error iterate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from threadpoolctl import threadpool_limits

from d3dmm.fit.canonical import check_image
from d3dmm.optim.gauss_newton import NormalEquations, Residuals, State, iterate

from .image import fitting_frame, image_gradients, normalise
from .model import FITTER_NAMES
from .warp import sample_bilinear

MODE_LIMIT = 3.0  # every shape mode stays within this many standard deviations of the mean
START_SHIFT = 0.08  # the extra starts' shift, of the start shape's size
START_OFFSETS = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1))
RISE = 0.01  # a rise of the error counts when it is more than this fraction of the last error
RISES = 3  # rises in a row that make a fit diverged
MAX_SIZE_CHANGE = 2.0  # a shape whose scale changes by more than this factor over a fit has diverged


@dataclass(eq=False)
class AAMResult:
    """One AAM fit.

    Attributes
    ----------
    shape : (n, 2) float, image px
        The fitted shape (for a diverged fit, the diverging level's lowest-error iterate: see
        ``converged``).
    initial_shape : (n, 2) float, image px
    parameters : (K,) float
        The last level's parameters: ``[q (4), p (k)]``, with ``lambda`` (m) for the fitters
        that carry the appearance (``simultaneous``, ``cootes``).
    errors : list of float
        The error at each iteration (before its step), coarse level first.
    error_levels : list of int
        The level of each error.
    converged : bool
        False when the fit diverged (see the module docstring).
    reason : str
        Why it stopped.
    method : str
    seconds : float
    """

    shape: np.ndarray
    initial_shape: np.ndarray
    parameters: np.ndarray
    errors: list = field(default_factory=list)
    error_levels: list = field(default_factory=list)
    converged: bool = True
    reason: str = ""
    method: str = ""
    seconds: float = 0.0

    @property
    def diverged(self):
        return not self.converged

    @property
    def iterations(self):
        return len(self.errors)


class _Diverged(Exception):
    def __init__(self, reason, params=None, level=None):
        super().__init__(reason)
        self.reason, self.params, self.level = reason, params, level


class _Monitor:
    """Errors of one fit: diverged after ``RISES`` rises in a row."""

    def __init__(self, rises=RISES):
        self.rises_allowed = rises
        self.errors, self.levels, self.rises, self.last = [], [], 0, None
        self.best, self.best_error = None, np.inf

    def add(self, error, level, params=None):
        """Record the error at ``params``; raise :class:`_Diverged` (with the level's lowest-error
        parameters) after ``RISES`` rises in a row."""
        if not np.isfinite(error):
            raise _Diverged("the error is not finite", self.best, level)
        if self.last is None or error < self.best_error:
            self.best, self.best_error = (None if params is None else np.array(params)), error
        self.errors.append(float(error))
        self.levels.append(int(level))
        if self.last is not None and error > self.last * (1.0 + RISE):
            self.rises += 1
        else:
            self.rises = 0
        self.last = error
        if self.rises_allowed is not None and self.rises >= self.rises_allowed:
            raise _Diverged(f"the error rose {self.rises} iterations in a row", self.best, level)


def compose(level, params, step):
    """``[q, p]`` of the current warp composed with the inverse of the increment ``step``.

    Matthews and Baker (2004, section 4.1.3): each mean-shape vertex moved back by the
    increment, ``s0_i - ds_i``, goes through the current piecewise affine warp of each triangle
    round it; the averages are the composed mesh, projected onto the shape model.
    """
    shape_model, frame = level.shape, level.frame
    vertex, corners, barycentric, averaging = _incidences(frame)
    current = shape_model.instance(params)
    ds = shape_model.full_basis @ step[: shape_model.n_parameters]  # (n, 2)
    db = np.einsum("ikc,ic->ik", barycentric, ds[vertex])  # the barycentric change of s0_i - ds_i
    moved = current[vertex] - np.einsum("ik,ikc->ic", db, current[corners])
    return shape_model.clamp(shape_model.project(averaging @ moved), MODE_LIMIT)


def _incidences(frame):
    """Per (vertex, triangle) incidence of the mesh, cached on the frame: the vertex, the
    triangle's corners (I, 3), d barycentric / d point there (I, 3, 2), and the (n, I) sparse
    mean over each vertex's incidences."""
    cached = getattr(frame, "_compose", None)
    if cached is None:
        vertex, tri, _ = frame.incidences
        to_barycentric = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
        barycentric = np.einsum("kb,iba->ika", to_barycentric, frame.warp.inverse[tri])
        counts = np.bincount(vertex, minlength=frame.warp.points.shape[0]).astype(float)
        averaging = sparse.csr_matrix((1.0 / counts[vertex], (vertex, np.arange(len(vertex)))),
                                      shape=(len(counts), len(vertex)))
        cached = frame._compose = (vertex, frame.triangles[tri], barycentric, averaging)
    return cached


class AAMFitter:
    """What every fitter shares: checks, the frame, the pyramid, the diagnostics.

    Parameters
    ----------
    aam : d3dmm.aam.model.AAM
    iterations : int or sequence of int
        At most this many per level (a sequence: per level, finest first).
    tolerance : float
        A level stops when an iteration moves the shape less than this (px RMS, level px).
    levels : sequence of int, optional
        The levels used (default all), run coarse to fine.
    rises : int or None
        Rises of the error in a row that stop a fit as diverged (None: never; a timing run).
    starts : int
        Starts tried at the coarsest level, at most 9 (the given shape, then shifted by
        ``START_SHIFT`` of its size, in turn); the lowest final error goes on.
    """

    name = ""
    carries_appearance = False

    def __init__(self, aam, iterations=30, tolerance=0.01, levels=None, rises=RISES, starts=1):
        self.aam = aam
        self.starts = int(starts)
        if not 1 <= self.starts <= len(START_OFFSETS):
            raise ValueError(f"AAM fitter starts: expected 1 to {len(START_OFFSETS)}, got {starts}")
        n = len(aam.levels)
        its = [int(iterations)] * n if np.ndim(iterations) == 0 else [int(v) for v in iterations]
        if len(its) != n or min(its) < 0:
            raise ValueError(f"AAM fitter iterations: expected one count >= 0 or {n} (one per level), got {iterations}")
        self.iterations = its
        self.tolerance = float(tolerance)
        self.levels = sorted(range(n) if levels is None else {int(v) for v in levels}, reverse=True)
        if not self.levels or min(self.levels) < 0 or max(self.levels) >= n:
            raise ValueError(f"AAM fitter levels: expected levels in 0..{n - 1}, got {levels}")
        self.rises = rises
        self._prepared = {l: self.prepare(aam.levels[l]) for l in self.levels}

    def prepare(self, level):
        """What a level's iterations reuse (computed once, at construction)."""
        return None

    def fit(self, image, initial_shape):
        """Fit the AAM to ``image`` from ``initial_shape``.

        Parameters
        ----------
        image : (H, W) or (H, W, 3) uint8 or float in [0, 1]
        initial_shape : (n, 2) float, image px

        Returns
        -------
        AAMResult

        Raises
        ------
        ValueError
            For an image :func:`~d3dmm.fit.canonical.check_image` refuses, a shape of another
            point count or with non-finite points, or one whose box lies outside the image or
            spans under 4 px.
        """
        image = check_image(image)
        start = check_initial_shape(initial_shape, self.aam.n_points, image.shape)
        # One BLAS thread: the products are small, and threads that wait for a busy core cost
        # far more than they give (a 7000 x 24 Gram matrix: 0.5 ms on one, 150 on two, loaded).
        with threadpool_limits(limits=1, user_api="blas"):
            return self._fit(image, start)

    def _fit(self, image, start):
        t0 = time.perf_counter()
        frame = fitting_frame(image, start, self.aam.shape.mean, len(self.aam.levels), self.aam.features, checked=True)
        shape = frame.to_frame(start)
        errors, error_levels = [], []
        params, reason, converged = np.zeros(0), "", True
        start_scale = np.sqrt(np.mean(np.sum((shape - shape.mean(axis=0)) ** 2, axis=1)))
        try:
            for j, l in enumerate(self.levels):
                level = self.aam.levels[l]
                # The coarsest level from each start; the finer ones from the best of them.
                starts = self._starts(level, shape * level.scale) if j == 0 else [shape * level.scale]
                runs = [self._run(level, l, frame.levels[l], s) for s in starts]
                run = min(runs, key=lambda r: (r[3] is not None, r[0]))
                _, params, reason, failed, monitor = run
                errors += monitor.errors
                error_levels += monitor.levels
                if params is not None:
                    shape = level.shape.instance(params) / level.scale
                if failed is not None:
                    raise failed
                _check_shape(shape, frame.levels[0].shape[1:], start_scale)
        except _Diverged as exc:
            converged, reason = False, exc.reason
        return AAMResult(frame.to_image(shape), start, np.asarray(params, dtype=float), errors, error_levels,
                         converged, reason, self.name, time.perf_counter() - t0)

    def _run(self, level, index, features, shape):
        """One level from ``shape``: ``(final error, params, reason, divergence or None, monitor)``;
        a diverged run gives its lowest-error parameters."""
        monitor = _Monitor(self.rises)
        try:
            params, reason = self.fit_level(level, self._prepared[index], features, shape, self.iterations[index],
                                            monitor, index)
            return (monitor.errors[-1] if monitor.errors else np.inf), params, reason, None, monitor
        except _Diverged as exc:
            return monitor.best_error, exc.params, exc.reason, exc, monitor
        except np.linalg.LinAlgError as exc:
            return np.inf, monitor.best, f"singular normal equations ({exc})", _Diverged(
                f"singular normal equations ({exc})"), monitor

    def _starts(self, level, shape):
        """The coarsest level's starts: ``shape``, then (``starts`` > 1) the same shifted by
        ``START_SHIFT`` of its size to the 8 points round it, in the order of ``START_OFFSETS``."""
        size = np.max(shape.max(axis=0) - shape.min(axis=0))
        return [shape + np.array(offset) * START_SHIFT * size for offset in START_OFFSETS[: self.starts]]

    def fit_level(self, level, prepared, features, shape, iterations, monitor, index):
        raise NotImplementedError

    # -- pieces every fitter uses ------------------------------------------------------------
    def sample(self, level, features, params):
        """The normalised texture ``(C P,)`` at ``params``, its spread, and the sample points (P, 2)."""
        points = level.frame.points(level.shape.instance(params))
        raw = sample_bilinear(features, points)
        texture, spread = normalise(raw, self.aam.features)
        return texture, spread, points, raw

    def _gauss_newton(self, level, evaluate, params, iterations, monitor, index, update=None):
        """The core's iterations with the diagnostics: ``(params, reason)``.

        The shape's move is read off the step: the bases are orthonormal, so a step of norm
        ``|dx|`` in the reference frame moves the points ``|dx| / sqrt(n)`` px RMS there, times the
        similarity's scale in the level's frame.
        """
        reason = f"{iterations} iterations"
        k = level.shape.n_parameters
        root = np.sqrt(level.shape.n_points)
        state = State(np.asarray(params, dtype=float))
        for record in iterate(evaluate, state, iterations=iterations, update=update):
            monitor.add(record.cost / self._n_values(level), index, state.x)
            matrix, _ = level.shape.similarity(state.x)
            moved = np.sqrt(record.step[:k] @ record.step[:k]) / root * np.sqrt(abs(np.linalg.det(matrix)))
            state = record.state
            if not np.all(np.isfinite(state.x)):
                raise _Diverged("the parameters are not finite", monitor.best, index)
            if moved < self.tolerance:
                reason = "converged (step below tolerance)"
                break
        return state.x, reason

    def _n_values(self, level):
        return len(level.appearance_mean)


def check_initial_shape(shape, n_points, image_shape, name="initial_shape"):
    """The start shape as (n, 2) float, refused when of another point count, not finite, spanning
    under 4 px or with its box outside the image."""
    shape = np.asarray(shape, dtype=float)
    if shape.shape != (n_points, 2):
        raise ValueError(f"{name}: expected ({n_points}, 2) points (the AAM's), got shape {shape.shape}")
    if not np.all(np.isfinite(shape)):
        raise ValueError(f"{name}: non-finite points")
    height, width = image_shape[:2]
    (x0, y0), (x1, y1) = shape.min(axis=0), shape.max(axis=0)
    box = tuple(round(float(v), 2) for v in (x0, y0, x1, y1))
    if max(x1 - x0, y1 - y0) < 4.0:
        raise ValueError(f"{name}: the points span {x1 - x0:.3g}x{y1 - y0:.3g} px; a face's span at least 4 px")
    if x1 < 0 or y1 < 0 or x0 > width - 1 or y0 > height - 1:
        raise ValueError(f"{name}: its box {box} lies outside the {width}x{height} image")
    return shape


def _check_shape(shape, frame_size, start_scale):
    height, width = frame_size
    inside = (shape[:, 0] >= 0) & (shape[:, 0] <= width - 1) & (shape[:, 1] >= 0) & (shape[:, 1] <= height - 1)
    if inside.mean() < 0.5:
        raise _Diverged("the shape left the image")
    scale = np.sqrt(np.mean(np.sum((shape - shape.mean(axis=0)) ** 2, axis=1)))
    if not (start_scale / MAX_SIZE_CHANGE <= scale <= start_scale * MAX_SIZE_CHANGE):
        raise _Diverged(f"the shape's size changed by more than {MAX_SIZE_CHANGE:g} times")


def _steepest_descent(gradient, jacobian):
    """``sum_d grad[c, d] dW_d/dparams``: (C P, K) from gradients (C, 2, P) and the warp's
    Jacobian (P, 2, K)."""
    c, p, k = gradient.shape[0], jacobian.shape[0], jacobian.shape[2]
    out = np.empty((c, p, k))
    for channel in range(c):  # two broadcast products a channel: far faster than an einsum
        np.multiply(gradient[channel, 0][:, None], jacobian[:, 0, :], out=out[channel])
        out[channel] += gradient[channel, 1][:, None] * jacobian[:, 1, :]
    return out.reshape(-1, k)


def _warp_jacobian(level, shape_jacobian):
    """(P, 2, K): the frame pixels' d position / d params, from the shape's (n, 2, K)."""
    n, _, k = shape_jacobian.shape
    return np.asarray(level.frame.weights @ shape_jacobian.reshape(n, 2 * k)).reshape(-1, 2, k)


class InverseCompositional(AAMFitter):
    """Project-out inverse compositional (see the module docstring)."""

    name = "icia"

    def prepare(self, level):
        a0 = level.appearance_mean.reshape(self.aam.channels, -1)
        sd = _steepest_descent(level.frame.gradient(a0), _warp_jacobian(level, level.shape.full_basis))
        basis = level.basis
        sd -= basis @ (basis.T @ sd)
        return self.update_of(sd)

    @staticmethod
    def update_of(sd):
        """A level's prepared update from its gradient matrix ``sd`` (CP, K): ``sd^T`` and ``sd^T sd``."""
        return {"sd_t": np.ascontiguousarray(sd.T), "hessian": sd.T @ sd}

    def fit_level(self, level, prepared, features, shape, iterations, monitor, index):
        sd_t, hessian, basis, a0 = prepared["sd_t"], prepared["hessian"], level.basis, level.appearance_mean

        def evaluate(state):
            texture = self.sample(level, features, state.x)[0]
            r = texture - a0  # the image side is the target, the template's warp the prediction
            b = basis.T @ r
            # |r projected out|^2 = |r|^2 - |B^T r|^2 (B orthonormal); SD is already projected out.
            return NormalEquations(hessian, sd_t @ r, float(r @ r - b @ b))

        return self._gauss_newton(level, evaluate, level.shape.clamp(level.shape.project(shape), MODE_LIMIT), iterations, monitor, index,
                                  update=lambda state, step: State(compose(level, state.x, step)))


class Simultaneous(AAMFitter):
    """Simultaneous inverse compositional (see the module docstring)."""

    name = "simultaneous"
    carries_appearance = True

    def prepare(self, level):
        c = self.aam.channels
        m = level.n_appearance
        gradient_0 = level.frame.gradient(level.appearance_mean.reshape(c, -1))
        modes = level.basis.T.reshape(m * c, -1)
        gradient_modes = level.frame.gradient(modes).reshape(m, c, 2, -1)
        return {"jacobian": _warp_jacobian(level, level.shape.full_basis), "gradient_0": gradient_0,
                "gradient_modes": np.ascontiguousarray(np.moveaxis(gradient_modes, 0, -1))}  # (C, 2, P, m)

    def fit_level(self, level, prepared, features, shape, iterations, monitor, index):
        basis, a0 = level.basis, level.appearance_mean
        k = level.shape.n_parameters
        m = level.n_appearance
        jac, g0, gm = prepared["jacobian"], prepared["gradient_0"], prepared["gradient_modes"]
        params = level.shape.clamp(level.shape.project(shape), MODE_LIMIT)
        texture = self.sample(level, features, params)[0]
        start = np.concatenate([params, basis.T @ (texture - a0)])

        def evaluate(state):
            lam = state.x[k:]
            texture = self.sample(level, features, state.x[:k])[0]
            r = texture - a0 - basis @ lam
            sd = _steepest_descent(g0 + gm @ lam, jac)
            cross = basis.T @ sd
            hessian = np.empty((k + m, k + m))
            hessian[:k, :k] = sd.T @ sd
            hessian[k:, :k] = cross
            hessian[:k, k:] = cross.T
            hessian[k:, k:] = np.eye(m)
            return NormalEquations(hessian, np.concatenate([sd.T @ r, basis.T @ r]), float(r @ r))

        def update(state, step):
            return State(np.concatenate([compose(level, state.x[:k], step[:k]), state.x[k:] + step[k:]]))

        x, reason = self._gauss_newton(level, evaluate, start, iterations, monitor, index, update=update)
        return x, reason


class ForwardAdditive(AAMFitter):
    """Project-out forward additive Gauss-Newton, Lucas-Kanade (see the module docstring)."""

    name = "forward_additive"

    def fit_level(self, level, prepared, features, shape, iterations, monitor, index):
        basis, a0 = level.basis, level.appearance_mean
        gradients = image_gradients(features)
        c = features.shape[0]
        flat_gradients = gradients.reshape(2 * c, *features.shape[1:])
        grey = self.aam.features == "grey"

        def evaluate(state):
            texture, spread, points, _ = self.sample(level, features, state.x)
            grad = sample_bilinear(flat_gradients, points).reshape(c, 2, -1)
            jac = _steepest_descent(grad, _warp_jacobian(level, level.shape.shape_jacobian(state.x)))
            if grey:  # d/dp of (g - mean g) / std g
                jac -= jac.mean(axis=0)
                jac -= np.outer(texture, texture @ jac / len(texture))
                jac /= spread
            r = a0 - texture  # the template is the target, the warped image the prediction
            jac -= basis @ (basis.T @ jac)
            r = r - basis @ (basis.T @ r)
            return Residuals(r, jac)

        return self._gauss_newton(level, evaluate, level.shape.clamp(level.shape.project(shape), MODE_LIMIT), iterations, monitor, index,
                                  update=lambda state, step: State(level.shape.clamp(state.x + step, MODE_LIMIT)))


# The step sizes Cootes et al. (1998) try, in order, until the error falls.
COOTES_STEPS = (1.0, 0.5, 0.25, 0.125)


class Cootes(AAMFitter):
    """Cootes, Edwards and Taylor 1998: the learned linear update with its step search."""

    name = "cootes"
    carries_appearance = True

    def prepare(self, level):
        if level.cootes is None:
            raise ValueError("AAM fitter cootes: the AAM holds no update matrix (built without the Cootes regression)")
        return None

    def fit_level(self, level, prepared, features, shape, iterations, monitor, index):
        basis, a0 = level.basis, level.appearance_mean
        k = level.shape.n_parameters
        n = len(a0)

        def residual(x):
            texture = self.sample(level, features, x[:k])[0]
            r = texture - a0 - basis @ x[k:]
            return r, float(r @ r) / n

        params = level.shape.clamp(level.shape.project(shape), MODE_LIMIT)
        texture = self.sample(level, features, params)[0]
        x = np.concatenate([params, basis.T @ (texture - a0)])
        r, error = residual(x)
        reason = f"{iterations} iterations"
        for _ in range(iterations):
            monitor.add(error, index, x)
            update = level.cootes.predict(r)
            for step in COOTES_STEPS:
                candidate = level.shape.clamp(x + step * update, MODE_LIMIT)
                r_new, e_new = residual(candidate)
                if e_new < error:
                    break
            else:
                reason = "converged (no step lowers the error)"
                break
            moved = level.shape.instance(candidate[:k]) - level.shape.instance(x[:k])
            x, r, error = candidate, r_new, e_new
            if np.sqrt(np.mean(np.sum(moved**2, axis=1))) < self.tolerance:
                reason = "converged (step below tolerance)"
                break
        return x, reason


FITTERS = {cls.name: cls for cls in (InverseCompositional, Simultaneous, ForwardAdditive, Cootes)}
assert tuple(FITTERS) == FITTER_NAMES  # the names an AAM file may ask for


def make_fitter(name, aam, **options):
    """The fitter of ``name`` (``FITTERS``: icia, simultaneous, forward_additive, cootes) for ``aam``."""
    if name not in FITTERS:
        raise ValueError(f"AAM fitter: unknown {name!r} (known: {', '.join(FITTERS)})")
    return FITTERS[name](aam, **options)
