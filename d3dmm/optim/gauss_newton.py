"""Gauss-Newton with a Gaussian prior and a rotation-vector pose block.

The one Gauss-Newton loop of d3dmm (the pose and landmark fits, the registration's model
fit, the analysis-by-synthesis fitter). Each iteration asks a callback for the data terms at
the current parameters, adds the prior, optionally damps, solves the normal equations

    (sum_t J_t^T W_t J_t + P) dx = sum_t J_t^T W_t r_t - P (x - c)

and moves the parameters by ``dx``. Conventions:

- a residual is *target minus prediction*, ``r = y - f(x)``, and its Jacobian is the
  prediction's, ``J = df/dx``; the step then solves the equations above with a plus sign;
- the step vector has one layout for the whole fit, ``(n,)``; the parameters
  :class:`State` ``x`` share it, so the prior's precision ``P`` (diagonal, ``(n,)``) and
  centre ``c`` index both;
- a pose's rotation lives in :attr:`State.rotation` as a matrix; its three slots in the step
  are a rotation vector composed onto it (:class:`RotationBlock`), and those slots of ``x``
  stay 0.

Typical use: ``state = solve(terms, State(x0, R0), rotation=RotationBlock(k + 1),
prior=GaussianPrior(precision), iterations=10)``, or ``for it in iterate(...)`` to watch the
cost fall.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
from scipy.linalg.lapack import dgesv

from d3dmm.core.rotation import rotvec_to_matrix


@dataclass(frozen=True, eq=False)
class State:
    """Parameters of a fit.

    Attributes
    ----------
    x : (n,) float
        The parameters in the step's layout (units are the caller's). The slots of a
        :class:`RotationBlock` hold 0; a custom ``update`` may keep what it likes in its slots.
    rotation : (3, 3) float, optional
        The pose's rotation, when the fit has a :class:`RotationBlock`.
    """

    x: np.ndarray
    rotation: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Residuals:
    """A data term as residuals and their Jacobian.

    Its cost is ``sum_i w_i r_i^2``; it adds ``J^T W J`` and ``J^T W r`` to the normal equations.

    Attributes
    ----------
    r : (m,) float
        Target minus prediction, in the term's units.
    J : (m, n) float
        d prediction / d parameters, i.e. ``-dr/dx`` (the step's layout).
    weights : (m,) float, optional
        Per-residual weights (inverse variances, robust weights such as :func:`huber_weights`);
        default 1. For square-root weights, pass ``sqrt(w) r`` and ``sqrt(w) J`` instead.
    """

    r: np.ndarray
    J: np.ndarray
    weights: np.ndarray | None = None

    def normal(self):
        """``(H (n, n), g (n,), cost)`` of this term."""
        J, r, w = self.J, self.r, self.weights
        if w is None:
            # One operand transposed against itself: numpy computes the symmetric product.
            return J.T @ J, J.T @ r, float(r @ r)
        return J.T @ (J * w[:, None]), J.T @ (w * r), float(w @ (r * r))


@dataclass(frozen=True, eq=False)
class NormalEquations:
    """A data term already reduced to its normal equations (when the caller forms them cheaply).

    Attributes
    ----------
    H : (n, n) float
        ``J^T W J``.
    g : (n,) float
        ``J^T W r`` (residual = target minus prediction).
    cost : float, optional
        ``r^T W r`` at the current parameters, for the diagnostics (NaN when not given).
    """

    H: np.ndarray
    g: np.ndarray
    cost: float = float("nan")

    def normal(self):
        """``(H, g, cost)``."""
        return self.H, self.g, float(self.cost)


@dataclass(frozen=True, eq=False)
class GaussianPrior:
    """A Gaussian prior on the parameters, ``sum_j p_j (x_j - c_j)^2`` in the cost.

    Attributes
    ----------
    precision : (n,) float, or callable State -> (n,) float
        Inverse variance per slot in the cost's units (0: no prior on that slot; a rotation
        block's slots must be 0). A callable is evaluated at every iteration, for a prior
        whose weight depends on the current parameters (a data term measured in a scaled frame).
    centre : (n,) float, optional
        Default 0.
    """

    precision: np.ndarray | Callable[[State], np.ndarray]
    centre: np.ndarray | None = None

    def at(self, state):
        """``(p (n,), x - c (n,))`` at ``state``."""
        p = self.precision(state) if callable(self.precision) else self.precision
        d = state.x if self.centre is None else state.x - self.centre
        return p, d


@dataclass(frozen=True)
class RotationBlock:
    """Three step slots that are a rotation vector (radians) composed onto ``State.rotation``.

    Attributes
    ----------
    start : int
        The first slot.
    side : {"left", "right"}
        ``"left"``: ``R <- exp([dw]) R`` (the increment in the camera frame); ``"right"``:
        ``R <- R exp([dw])`` (in the model frame). The callback's Jacobian must match.
    """

    start: int
    side: str = "left"

    def __post_init__(self):
        if self.side not in ("left", "right"):
            raise ValueError(f"rotation block side: expected 'left' or 'right', got {self.side!r}")

    def compose(self, rotation, step):
        """The rotation ``(3, 3)`` moved by ``step[start : start + 3]``."""
        delta = rotvec_to_matrix(step[self.start : self.start + 3])
        return delta @ rotation if self.side == "left" else rotation @ delta


@dataclass(frozen=True, eq=False)
class Iteration:
    """One Gauss-Newton iteration's record.

    Attributes
    ----------
    iteration : int
        1 for the first.
    cost : float
        Data cost plus prior at the parameters the step was computed at (before it; NaN
        when a :class:`NormalEquations` term gives none), undamped.
    step_norm : float
        Euclidean norm of the step (mixed units: a diagnostic).
    step : (n,) float
    state : State
        The parameters after the step.
    """

    iteration: int
    cost: float
    step_norm: float
    step: np.ndarray
    state: State


def huber_weights(r, threshold, scale=1.0):
    """Huber's robust weights: 1 within ``threshold * scale`` of 0, ``threshold * scale / |r|`` past it.

    Parameters
    ----------
    r : (m,) float
        Residuals.
    threshold : float
        In units of ``scale``.
    scale : float
        The residuals' spread (e.g. ``1.4826 * median |r|``), their units.

    Returns
    -------
    (m,) float in (0, 1]
    """
    z = np.abs(r) / scale
    return np.where(z <= threshold, 1.0, threshold / np.maximum(z, 1e-12))


def default_update(state, step, rotation=None):
    """``x + step``, the rotation block (if any) composed onto the rotation and its slots kept 0."""
    x = state.x + step
    if rotation is None:
        return State(x, state.rotation)
    x[rotation.start : rotation.start + 3] = 0.0
    return State(x, rotation.compose(state.rotation, step))


def iterate(evaluate, state, *, iterations, rotation=None, prior=None, damping=0.0, tol=None,
            update=None) -> Iterator[Iteration]:
    """Gauss-Newton iterations, one :class:`Iteration` record yielded after each step.

    Parameters
    ----------
    evaluate : callable State -> term, sequence of terms, or None
        The data terms (:class:`Residuals`, :class:`NormalEquations`) at the current
        parameters, summed in the order given. None stops the iterations (no step).
    state : State
        The start.
    iterations : int
        At most this many steps.
    rotation : RotationBlock, optional
    prior : GaussianPrior, optional
    damping : float
        Levenberg-Marquardt's multiplicative damping: the diagonal of the normal matrix times
        ``1 + damping`` (after the prior). 0: plain Gauss-Newton.
    tol : float, optional
        Stop after a step whose largest entry in magnitude is below ``tol``.
    update : callable (State, step (n,)) -> State, optional
        How a step moves the parameters, for a pose that is not additive plus a rotation
        block (default :func:`default_update` with ``rotation``).

    Yields
    ------
    Iteration
    """
    for i in range(1, int(iterations) + 1):
        terms = evaluate(state)
        if terms is None:
            return
        if isinstance(terms, (Residuals, NormalEquations)):
            terms = (terms,)
        H = g = None
        cost = 0.0
        for term in terms:
            h, b, c = term.normal()
            if H is None:
                H, g = np.array(h, dtype=float), np.array(b, dtype=float)  # a copy: changed in place below
            else:
                H += h
                g += b
            cost += c
        if prior is not None:
            p, d = prior.at(state)
            H[np.diag_indices(len(p))] += p
            pd = p * d
            g -= pd
            cost += float(d @ pd)
        if damping:
            H[np.diag_indices(len(H))] *= 1.0 + damping
        step = solve_linear(H, g)
        state = update(state, step) if update is not None else default_update(state, step, rotation)
        yield Iteration(i, cost, float(np.sqrt(step @ step)), step, state)
        if tol is not None and np.abs(step).max() < tol:
            return


def solve_linear(H, g):
    """``H^-1 g`` (``g`` (n,) or (n, m)) by LAPACK's LU solve (numpy's ``solve`` costs several times more for the small
    systems of a fit's every step); numpy's error for a singular ``H``."""
    _, _, step, info = dgesv(H, g)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return step


def solve(evaluate, state, **options):
    """The parameters after :func:`iterate` runs to its end (the start if it takes no step).

    Parameters
    ----------
    evaluate, state, **options
        As :func:`iterate`.

    Returns
    -------
    State
    """
    for record in iterate(evaluate, state, **options):
        state = record.state
    return state
