"""The Gauss-Newton core: prior, rotation block, robust weights, diagnostics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from d3dmm.optim.gauss_newton import (GaussianPrior, NormalEquations, Residuals, RotationBlock, State,
                                      huber_weights, iterate, solve)


def _skew(v):
    """(m, 3, 3): ``[v]_x`` per row, so ``_skew(v) @ w = v x w``."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


@pytest.fixture
def linear(rng):
    """A linear least-squares problem ``y ~ A x`` with a Gaussian prior, and its closed-form MAP answer."""
    a = rng.normal(size=(40, 7))
    y = a @ rng.normal(size=7) + rng.normal(0, 0.1, 40)
    w = rng.uniform(0.5, 2.0, 40)
    precision = np.array([0.0, 0.5, 2.0, 1.0, 0.0, 3.0, 0.1])
    centre = rng.normal(size=7)
    exact = np.linalg.solve(a.T @ (w[:, None] * a) + np.diag(precision), a.T @ (w * y) + precision * centre)
    return a, y, w, GaussianPrior(precision, centre), exact


def test_a_linear_problem_with_a_prior_reaches_its_closed_form_answer(linear):
    a, y, w, prior, exact = linear
    got = solve(lambda s: Residuals(y - a @ s.x, a, w), State(np.zeros(7)), prior=prior, iterations=2)
    np.testing.assert_allclose(got.x, exact, rtol=1e-10, atol=1e-12)
    # The same term as normal equations formed by the caller gives the same step.
    normal = solve(lambda s: NormalEquations(a.T @ (w[:, None] * a), a.T @ (w * (y - a @ s.x))), State(np.zeros(7)),
                   prior=prior, iterations=2)
    np.testing.assert_allclose(normal.x, exact, rtol=1e-10, atol=1e-12)


def test_terms_add_up(linear):
    a, y, w, prior, exact = linear
    # The residuals split into two terms (one weighted, one not) give the one problem's answer.
    top, bottom = slice(0, 25), slice(25, 40)
    terms = lambda s: [Residuals((y - a @ s.x)[top], a[top], w[top]),
                       Residuals(np.sqrt(w[bottom]) * (y - a @ s.x)[bottom], np.sqrt(w[bottom])[:, None] * a[bottom])]
    got = solve(terms, State(np.zeros(7)), prior=prior, iterations=2)
    np.testing.assert_allclose(got.x, exact, rtol=1e-10, atol=1e-12)


def test_damped_iterations_are_recorded_one_by_one_and_their_cost_falls(linear):
    a, y, w, prior, exact = linear

    def cost(x):
        return w @ (y - a @ x) ** 2 + prior.precision @ (x - prior.centre) ** 2

    records = list(iterate(lambda s: Residuals(y - a @ s.x, a, w), State(np.zeros(7)), prior=prior, damping=0.5,
                           iterations=25))
    assert [r.iteration for r in records] == list(range(1, 26))
    costs = np.array([r.cost for r in records])
    # Each record's cost is the one at the parameters its step started from.
    np.testing.assert_allclose(costs[0], cost(np.zeros(7)), rtol=1e-12)
    np.testing.assert_allclose(costs[1:], [cost(r.state.x) for r in records[:-1]], rtol=1e-12)
    assert np.all(np.diff(costs) <= 1e-12 * costs[0]) and costs[-1] < 0.5 * costs[0]
    np.testing.assert_allclose([r.step_norm for r in records], [np.linalg.norm(r.step) for r in records])
    # Damped, the steps shrink geometrically towards the undamped answer.
    assert records[-1].step_norm < 1e-3 * records[0].step_norm
    np.testing.assert_allclose(records[-1].state.x, exact, atol=1e-3)
    # With a tolerance the iterations stop at the first step below it.
    stopped = list(iterate(lambda s: Residuals(y - a @ s.x, a, w), State(np.zeros(7)), prior=prior, damping=0.5,
                           iterations=100, tol=1e-6))
    assert np.abs(stopped[-1].step).max() < 1e-6 <= min(np.abs(r.step).max() for r in stopped[:-1])
    assert len(stopped) < 100


def test_a_callback_can_stop_the_iterations(linear):
    a, y, w, prior, _ = linear
    start = State(np.zeros(7))
    assert solve(lambda s: None, start, iterations=5) is start
    calls = []

    def twice(state):
        calls.append(state)
        return Residuals(y - a @ state.x, a) if len(calls) <= 2 else None

    assert len(list(iterate(twice, start, iterations=5))) == 2 and len(calls) == 3


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_rotation_block_recovers_a_known_rotation(rng, side):
    points = rng.normal(size=(30, 3)) * 50.0
    truth = Rotation.from_rotvec([0.4, -0.7, 0.3]).as_matrix()
    shift = np.array([3.0, -1.0, 2.0])
    targets = points @ truth.T + shift

    def residuals(state):
        # Parameters (rotation vector, translation); the model R p + t.
        rot, t = state.rotation, state.x[3:]
        rotated = points @ rot.T
        j = np.zeros((len(points), 3, 6))
        # d(exp([w]) R p)/dw = -[R p]_x; d(R exp([w]) p)/dw = -R [p]_x.
        j[:, :, :3] = -_skew(rotated) if side == "left" else -rot @ _skew(points)
        j[:, :, 3:] = np.eye(3)
        return Residuals((targets - rotated - t).ravel(), j.reshape(-1, 6))

    got = solve(residuals, State(np.zeros(6), np.eye(3)), rotation=RotationBlock(0, side), iterations=12)
    np.testing.assert_allclose(got.rotation, truth, atol=1e-10)
    np.testing.assert_allclose(got.x, [0, 0, 0, *shift], atol=1e-9)  # the rotation's slots stay 0
    np.testing.assert_allclose(got.rotation @ got.rotation.T, np.eye(3), atol=1e-12)


def test_a_custom_update_and_a_state_dependent_prior_are_used():
    # One positive parameter moved multiplicatively, x <- x exp(step) (so d x / d step = x), its
    # prior's weight 1 / x^2 evaluated at every iteration.
    seen = []

    def precision(state):
        seen.append(float(state.x[0]))
        return np.array([1.0 / state.x[0] ** 2])

    got = solve(lambda s: Residuals(np.array([4.0 - s.x[0]]), np.array([[s.x[0]]])), State(np.array([1.0])),
                prior=GaussianPrior(precision), update=lambda s, step: State(s.x * np.exp(step)), iterations=30)
    assert seen[0] == 1.0 and len(seen) == 30 and got.x[0] > 0
    # At the fixed point the step is 0: J^T r = p(x) x, i.e. x (4 - x) = 1 / x.
    x = got.x[0]
    np.testing.assert_allclose(x * (4.0 - x), 1.0 / x, rtol=1e-10)


def test_huber_weights_down_weight_an_outlier_measurably(rng):
    np.testing.assert_allclose(huber_weights(np.array([0.0, 1.0, -2.0, 4.0, -10.0]), 2.0), [1, 1, 1, 0.5, 0.2])
    np.testing.assert_allclose(huber_weights(np.array([3.0, 12.0]), 2.0, scale=3.0), [1, 0.5])
    # A line through noisy points, one of them far off.
    t = np.linspace(-1, 1, 30)
    a = np.column_stack([np.ones_like(t), t])
    truth = np.array([0.5, 2.0])
    y = a @ truth + rng.normal(0, 0.05, len(t))
    y[3] += 20.0

    def robust(state):
        r = y - a @ state.x
        return Residuals(r, a, huber_weights(r, 1.345, 1.4826 * np.median(np.abs(r)) + 1e-9))

    plain = solve(lambda s: Residuals(y - a @ s.x, a), State(np.zeros(2)), iterations=3)
    huber = solve(robust, State(np.zeros(2)), iterations=30)
    assert np.linalg.norm(plain.x - truth) > 0.5
    assert np.linalg.norm(huber.x - truth) < 0.05 * np.linalg.norm(plain.x - truth)


def test_a_bad_rotation_side_is_named():
    with pytest.raises(ValueError, match="rotation block side: expected 'left' or 'right', got 'up'"):
        RotationBlock(0, "up")
