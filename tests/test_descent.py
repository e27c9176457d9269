"""The optimisation core's supervised descent (run and learn) and its ridge solve."""

import numpy as np
import pytest

from d3dmm.fit.regressor import LinearRegressor
from d3dmm.optim import descent, ridge
from d3dmm.training.regressors import RidgeLearner


def _linear_problem(n=300, p=3, d=8, noise=0.05, seed=0):
    """Features a fixed linear map of the remaining error, plus per-sample noise no stage can remove."""
    rng = np.random.default_rng(seed)
    goal = rng.normal(size=(n, p))
    mix = rng.normal(size=(p, d))
    jitter = noise * rng.normal(size=(n, d))

    def features(current):
        return ((goal - current) @ mix + jitter).astype(np.float32)

    held = np.repeat(np.arange(30), n // 30) >= 24  # 6 of 30 identities held out
    return features, goal, held


def test_learned_stages_lower_the_error_as_they_promise_and_run_replays_them():
    features, goal, held = _linear_problem()
    start = np.zeros_like(goal)
    learner = RidgeLearner([1e-6, 1.0, 1e3])
    stages, errors, lambdas, history = descent.learn(features, start, goal, ~held, held, learner, 6,
                                                     min_improvement=0.01, per_parameter=False)
    # The first stage explains all but the noise; a later one that helps held-out rows by
    # less than 1% is not kept.
    assert 1 <= len(stages) < 6 and len(errors) == len(stages) + 1 == len(history) + 1 == len(lambdas) + 1
    assert errors[1]["held_out"] < 0.05 * errors[0]["held_out"]
    for before, after in zip(errors, errors[1:]):
        assert after["held_out"] <= 0.99 * before["held_out"]
    # run applies the learnt stages as learn applied them (here to the whole batch at once).
    x, steps = descent.run(stages, features, start)
    assert len(steps) == len(stages)
    for step, moved in zip(steps, history):
        np.testing.assert_array_equal(step, moved)
    np.testing.assert_array_equal(x, steps[-1])
    assert np.all(start == 0)  # the start is not moved in place


def test_the_first_stage_is_the_least_squares_fit():
    features, goal, held = _linear_problem()
    start = np.zeros_like(goal)
    stages, _, lambdas, _ = descent.learn(features, start, goal, ~held, held, RidgeLearner([1e-9]), 1,
                                          min_improvement=None, per_parameter=False)
    assert lambdas == [1e-9]
    x = features(start)[~held].astype(np.float64)
    design = np.column_stack([x, np.ones(len(x))])
    coef = np.linalg.lstsq(design, (goal - start)[~held], rcond=None)[0]
    # float32 features, centred in single precision: agreement to about 1e-5.
    np.testing.assert_allclose(stages[0].w, coef[:-1], atol=1e-5)
    np.testing.assert_allclose(stages[0].b, coef[-1], atol=1e-5)


def test_per_parameter_updates_only_what_helps_and_none_keeps_every_stage():
    features, goal, held = _linear_problem(p=3, d=40)
    noise = np.random.default_rng(9).normal(size=len(goal))
    goal[:, 2] = noise - noise[~held].mean()  # in place: the features' goal too; no offset to learn
    # A parameter no feature sees: the features as if it were always at its goal.
    invisible = lambda current: features(np.column_stack([current[:, :2], goal[:, 2]]))  # noqa: E731
    start = np.zeros_like(goal)
    learner = RidgeLearner([1e-3, 1e6], per_parameter=True, tolerance=0.01)
    stages, errors, lambdas, _ = descent.learn(invisible, start, goal, ~held, held, learner, 5,
                                               min_improvement=0.01, per_parameter=True)
    assert len(stages) >= 1 and lambdas[0] == [1e-3, 1e-3, 1e6]  # the invisible one takes the strong prior
    assert np.all(stages[0].w[:, 2] == 0) and stages[0].b[2] == 0  # never updated
    assert errors[1]["held_out_per_parameter"][2] == errors[0]["held_out_per_parameter"][2]
    fixed, errors, _, history = descent.learn(invisible, start, goal, ~held, held, RidgeLearner([1e-3]), 4,
                                              min_improvement=None, per_parameter=True, scale=np.ones(3))
    assert len(fixed) == len(history) == 4 and len(errors) == 5
    assert np.any(fixed[0].w[:, 2] != 0)  # kept whole: no column is dropped
    np.testing.assert_allclose(errors[0]["held_out_rms"], np.sqrt((goal[held] ** 2).mean(axis=0)))


def test_run_keeps_the_start_shape_and_has_one_entry_per_stage():
    stages = [LinearRegressor(np.eye(4) * 0.5, np.zeros(4)), LinearRegressor(np.eye(4) * 0.5, np.ones(4))]
    start = np.arange(4.0).reshape(2, 2)  # (L, 2) points; the stages' updates are flat (2L,)
    x, history = descent.run(stages, lambda shape: shape.reshape(-1), start)
    assert len(history) == 2 and all(h.shape == (2, 2) for h in history)
    np.testing.assert_array_equal(history[0], 1.5 * start)
    np.testing.assert_array_equal(x, 1.5 * 1.5 * start + 1)
    x, history = descent.run([], lambda shape: shape.reshape(-1), start)
    assert history == [] and np.array_equal(x, start) and x is not start


def _centred(x, y):
    return x - x.mean(axis=0), y - y.mean(axis=0)


@pytest.mark.parametrize("n, d", [(80, 12), (15, 40)])
def test_ridge_fit_is_the_closed_form_primal_and_dual_alike(n, d):
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(n, d)), rng.normal(size=(n, 3))
    xc, yc = _centred(x, y)
    for lam in (0.5, np.array([0.01, 1.0, 30.0])):
        # (X^T X + lam I)^-1 X^T y on centred data, column by column for per-target penalties.
        lams = np.broadcast_to(lam, (3,))
        direct = np.column_stack([np.linalg.solve(xc.T @ xc + lams[j] * np.eye(d), xc.T @ yc[:, j])
                                  for j in range(3)])
        w_primal, b_primal = ridge.fit(x, y, lam, dual=False)
        w_dual, b_dual = ridge.fit(x, y, lam, dual=True)
        np.testing.assert_allclose(w_primal, direct, rtol=0, atol=1e-8)
        np.testing.assert_allclose(w_dual, direct, rtol=0, atol=1e-8)
        np.testing.assert_allclose(w_primal, w_dual, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b_primal, y.mean(0) - x.mean(0) @ direct, atol=1e-8)
        np.testing.assert_allclose(b_dual, b_primal, atol=1e-8)
        np.testing.assert_array_equal(ridge.fit(x, y, lam)[0], w_primal if n >= d else w_dual)  # form by size


def test_solve_per_target_is_each_column_with_its_own_penalty():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(10, 10))
    gram, rhs = a @ a.T, rng.normal(size=(10, 4))
    lam = np.array([1.0, 5.0, 1.0, 0.1])
    out = ridge.solve(gram, rhs, lam)
    for j in range(4):
        np.testing.assert_allclose(out[:, j], np.linalg.solve(gram + lam[j] * np.eye(10), rhs[:, j]), atol=1e-10)
    assert np.array_equal(gram, a @ a.T)  # the Gram matrix is left for the next penalty
    with pytest.raises(ValueError, match="expected one penalty or 4"):
        ridge.solve(gram, rhs, [1.0, 2.0])


def test_sweep_scores_each_penalty_on_the_held_out_rows():
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(60, 5)), rng.normal(size=(60, 2))
    train = np.arange(60) < 45
    scale = np.array([1.0, 2.0])
    mx, my, gram, rhs = ridge.normal_equations(x[train], y[train])
    errors = ridge.sweep(gram, rhs, lambda w: x[~train] @ w + (my - mx @ w), y[~train], [0.1, 10.0], scale)
    for lam, row in zip([0.1, 10.0], errors):
        w, b = ridge.fit(x[train], y[train], lam)
        np.testing.assert_allclose(row, (((y[~train] - x[~train] @ w - b) / scale) ** 2).mean(axis=0), rtol=1e-12)
