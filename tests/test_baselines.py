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


def test_the_variable_projection_fit_reaches_the_joint_least_squares_minimum(small_model):
    """The landmark fit (shape solved at each pose, Gauss-Newton on the pose) against scipy's
    least_squares on shape and pose together, on noisy landmarks of a turned face."""
    from scipy.optimize import least_squares

    from d3dmm.core.rotation import rotvec_to_matrix
    from d3dmm.fit.landmark_fit import START_ITERATIONS

    m, k, lam = small_model, 12, 9.0
    rng = np.random.default_rng(5)
    truth = WeakPerspectivePose.from_euler(1.4, 25, -8, 4, tx=320, ty=240)
    lm2d = truth.project(m.landmarks(m.sample_alpha(rng, k))) + rng.normal(0, 2.0, (68, 2))
    use = m.defined_landmarks
    sub = m.landmark_submodel(use, k)
    prior = np.sqrt(lam / m.variances[:k])

    def residuals(p):
        shape = sub.shape(p[:k]) @ rotvec_to_matrix(p[k + 1 : k + 4]).T
        r = lm2d[use] - (np.exp(p[k]) * shape[:, :2] + p[k + 4 :])
        return np.concatenate([r.reshape(-1), prior * p[:k]])

    _, start = mean_shape_fit(m, lm2d)
    x0 = np.concatenate([np.zeros(k), [start.log_scale], start.rotvec, [start.tx, start.ty]])
    ref = least_squares(residuals, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    alpha, pose = landmark_linear_fit(m, lm2d, lam=lam, n_components=k, pose=start, iterations=30)
    ours = np.concatenate([alpha[:k], [pose.log_scale], pose.rotvec, [pose.tx, pose.ty]])
    # At least as low a cost as scipy's (which stops within about 1e-5 standard deviations of the
    # minimum along its flattest direction, where it lands depending on its start's last digits).
    assert np.sum(residuals(ours) ** 2) <= np.sum(residuals(ref) ** 2) * (1 + 1e-12)
    np.testing.assert_allclose(alpha[:k] / m.std[:k], ref[:k] / m.std[:k], atol=5e-5)
    np.testing.assert_allclose(pose.project(m.landmarks(alpha)), WeakPerspectivePose(
        ref[k], ref[k + 1 : k + 4], ref[k + 4], ref[k + 5], 0.0).project(m.landmarks(np.r_[ref[:k]])), atol=1e-4)
    # The start's few steps land near it.
    few, few_pose = landmark_linear_fit(m, lm2d, lam=lam, n_components=k, pose=start, iterations=START_ITERATIONS)
    assert np.abs(few_pose.project(m.landmarks(few)) - pose.project(m.landmarks(alpha))).max() < 0.5


def test_no_shape_components_is_a_pose_fit(small_model):
    truth = WeakPerspectivePose.from_euler(1.5, 12, -4, 3, tx=300, ty=200)
    alpha, pose = landmark_linear_fit(small_model, truth.project(small_model.landmarks()), n_components=0)
    assert np.abs(alpha).max() == 0.0
    np.testing.assert_allclose(pose.euler, truth.euler, atol=1e-6)
    assert pose.scale == pytest.approx(1.5, rel=1e-9)
