import numpy as np
import pytest

from d3dmm.io.builtin import build_builtin_model, builtin_model
from d3dmm.core.landmarks import NOSE_TIP
from d3dmm.core.model import MorphableModel, default_facial_component


def test_basis_orthonormal_and_variances_descending(default_model):
    b = default_model.basis
    assert np.abs(b.T @ b - np.eye(b.shape[1])).max() < 1e-5
    assert np.all(np.diff(default_model.variances) <= 0)
    assert default_model.n_components >= 150


def test_default_resolution_and_landmarks(default_model):
    assert 5000 <= default_model.n_vertices <= 10000
    assert len(default_model.defined_landmarks) == 68
    assert len(np.unique(default_model.landmark_ids)) == 68


def test_instance_zero_is_mean_and_landmarks_follow_instance(default_model, rng):
    m = default_model
    np.testing.assert_array_equal(m.instance(np.zeros(m.n_components)), m.mean)
    alpha = m.sample_alpha(rng)
    shape = m.instance(alpha)
    np.testing.assert_allclose(m.landmarks(alpha), shape[m.landmark_ids], atol=1e-9)
    np.testing.assert_allclose(m.project_shape(shape), alpha, atol=1e-8)


def test_realistic_scale(default_model):
    mean = default_model.mean
    width = np.ptp(mean[:, 0])
    assert 130 <= width <= 160
    lm = default_model.landmarks()
    # Nose projection: tip in front of the alar base (landmarks 31 and 35), mm.
    alar = lm[[31, 35], 2].mean()
    projection = alar - lm[NOSE_TIP, 2]
    assert 15 <= projection <= 30
    # Population faces vary: the width's standard deviation across the prior is several mm.
    rng = np.random.default_rng(0)
    widths = [np.ptp(default_model.instance(default_model.sample_alpha(rng))[:, 0]) for _ in range(50)]
    assert 3.0 < np.std(widths) < 15.0
    assert 125 <= min(widths) and max(widths) <= 170


def test_build_is_deterministic_and_seeded():
    a = build_builtin_model(seed=5, n_identities=20, spacing_mm=3.0)
    b = build_builtin_model(seed=5, n_identities=20, spacing_mm=3.0)
    c = build_builtin_model(seed=6, n_identities=20, spacing_mm=3.0)
    np.testing.assert_array_equal(a.basis, b.basis)
    assert np.abs(a.mean - c.mean).max() > 0.1


def test_builtin_model_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("D3DMM_CACHE_DIR", str(tmp_path))
    a = builtin_model(seed=1, n_identities=10, spacing_mm=4.0)
    files = list((tmp_path / "models").glob("*.npz"))
    assert len(files) == 1
    b = builtin_model(seed=1, n_identities=10, spacing_mm=4.0)
    np.testing.assert_array_equal(a.basis, b.basis)


def test_facial_component_within_25mm(small_model):
    m = small_model
    mask = default_facial_component(m.mean, m.landmark_ids)
    np.testing.assert_array_equal(mask, m.regions["facial_component"])
    tip = m.mean[m.landmark_ids[NOSE_TIP]]
    near_tip = np.linalg.norm(m.mean - tip, axis=1) < 25
    assert mask[near_tip].all()
    assert 0.1 < mask.mean() < 0.6
    assert m.regions["face"].all()


def test_subset_of_landmarks(small_model):
    ids = small_model.landmark_ids.copy()
    ids[:17] = -1  # no jaw contour, as real models often leave it out
    m = MorphableModel(small_model.mean, small_model.basis, small_model.variances, small_model.triangles, ids)
    lm = m.landmarks()
    assert np.isnan(lm[:17]).all() and np.isfinite(lm[17:]).all()
    assert len(m.defined_landmarks) == 51


def test_invalid_models_are_refused(small_model):
    m = small_model
    with pytest.raises(ValueError, match="not orthonormal"):
        MorphableModel(m.mean, m.basis * 2, m.variances, m.triangles, m.landmark_ids)
    with pytest.raises(ValueError, match="descending"):
        MorphableModel(m.mean, m.basis, m.variances[::-1], m.triangles, m.landmark_ids)
    ids = m.landmark_ids.copy()
    ids[3] = m.n_vertices
    with pytest.raises(ValueError, match="landmark_ids: ids outside"):
        MorphableModel(m.mean, m.basis, m.variances, m.triangles, ids)
    with pytest.raises(ValueError, match="alpha: 500 coefficients"):
        m.instance(np.zeros(500))
