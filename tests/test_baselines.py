import numpy as np
import pytest

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.fit.landmark_fit import landmark_linear_fit, mean_shape_fit


def test_linear_fit_explains_exact_landmarks(small_model):
    m = small_model
    rng = np.random.default_rng(3)
    alpha = m.sample_alpha(rng, 10)
    truth = WeakPerspectivePose.from_euler(1.6, 10, -5, 2, tx=300, ty=250)
    lm2d = truth.project(m.landmarks(alpha))
    got_alpha, got_pose = landmark_linear_fit(m, lm2d, lam=1e-4, n_components=10, iterations=8)
    residual = np.linalg.norm(got_pose.project(m.landmarks(got_alpha)) - lm2d, axis=1)
    assert residual.max() < 0.05
    _, mean_pose = mean_shape_fit(m, lm2d)
    mean_residual = np.linalg.norm(mean_pose.project(m.landmarks()) - lm2d, axis=1)
    assert mean_residual.mean() > 10 * residual.mean()
    # The shape it finds is the true one where the landmarks constrain it.
    assert np.abs(got_alpha[:10] - alpha).max() / m.std[0] < 0.05


def test_prior_pulls_toward_the_mean(small_model):
    m = small_model
    lm2d = WeakPerspectivePose.from_euler(1.6, 0, 0, 0, 300, 250).project(m.landmarks(m.std[:5] * 2))
    weak, _ = landmark_linear_fit(m, lm2d, lam=1e-4, n_components=20)
    strong, _ = landmark_linear_fit(m, lm2d, lam=1e4, n_components=20)
    assert np.linalg.norm(strong / m.std) < 0.5 * np.linalg.norm(weak / m.std)


def test_too_few_landmarks(small_model):
    lm = np.full((68, 2), np.nan)
    lm[:3] = 1.0
    with pytest.raises(ValueError, match="3 usable"):
        landmark_linear_fit(small_model, lm)
