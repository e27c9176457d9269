import numpy as np
import pytest

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.fit.posefit import fit_pose


def test_recovers_pose_exactly(small_model):
    lm = small_model.landmarks()
    truth = WeakPerspectivePose.from_euler(1.7, 25, -12, 8, tx=310, ty=250)
    got = fit_pose(lm, truth.project(lm))
    np.testing.assert_allclose(got.vector, truth.vector, atol=1e-8)
    np.testing.assert_allclose(got.euler, truth.euler, atol=1e-6)


def test_noisy_landmarks_give_a_close_pose(small_model):
    lm = small_model.landmarks()
    truth = WeakPerspectivePose.from_euler(1.7, -20, 10, -5, tx=300, ty=240)
    noisy = truth.project(lm) + np.random.default_rng(0).normal(0, 1.0, (68, 2))
    got = fit_pose(lm, noisy)
    assert np.abs(np.subtract(got.euler, truth.euler)).max() < 2.0
    assert abs(got.scale / truth.scale - 1) < 0.01


def test_bad_input():
    with pytest.raises(ValueError, match="at least 4 matching"):
        fit_pose(np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        fit_pose(np.full((5, 3), np.nan), np.zeros((5, 2)))
