"""PCA with missing values (d3dmm.optim.ppca): EM against the SVD, holes, ARD, bad input."""

import numpy as np
import pytest
from scipy.linalg import subspace_angles

from d3dmm.optim.ppca import PPCA


def _low_rank(rng, n=80, groups=40, rank=6, noise=0.05, spread=(30.0, 3.0)):
    """Data of a known ``rank`` subspace plus isotropic noise: (X, true basis (d, rank))."""
    d = 3 * groups
    basis = np.linalg.qr(rng.standard_normal((d, rank)))[0]
    scores = rng.standard_normal((n, rank)) * np.geomspace(*spread, rank)
    return 10.0 + scores @ basis.T + noise * rng.standard_normal((n, d)), basis


def _holes(rng, n, groups, fraction):
    mask = rng.random((n, groups)) > fraction
    mask[np.arange(n), rng.integers(0, groups, n)] = True  # every sample observes something
    return mask


@pytest.mark.parametrize("method", ["pca", "ppca"])
def test_em_from_a_random_start_reproduces_pca_on_complete_data(rng, method):
    X, _ = _low_rank(rng, rank=4, noise=0.5)
    K = 4
    fit = PPCA(K, method=method, init="random", tol=1e-11, max_iter=5000, group=3).fit(X)
    _, s, vt = np.linalg.svd(X - X.mean(axis=0), full_matrices=False)
    variances = s**2 / len(X)
    assert fit.converged_ and fit.n_iter_ > 5  # the EM did the work from a random start
    assert subspace_angles(fit.components_.T, vt[:K].T).max() < 1e-6
    np.testing.assert_allclose(fit.explained_variance_, variances[:K], rtol=1e-6)
    np.testing.assert_allclose(fit.mean_, X.mean(axis=0), atol=1e-8)
    if method == "ppca":  # Tipping and Bishop: the noise is the mean discarded eigenvalue
        assert fit.noise_variance_ == pytest.approx(variances[K:].sum() / (X.shape[1] - K), rel=1e-6)


def test_ppca_with_holes_recovers_the_subspace_and_reconstructs_unseen_samples(rng):
    X, basis = _low_rank(rng, n=120)
    mask = _holes(rng, 120, 40, 0.3)
    train, test = slice(0, 100), slice(100, 120)
    fit = PPCA(6, method="ppca", tol=1e-7, max_iter=3000, group=3).fit(X[train], mask[train])
    assert subspace_angles(fit.components_.T, basis).max() < 0.03
    assert fit.noise_variance_ == pytest.approx(0.05**2, rel=0.15)
    full = fit.reconstruct(X[test], mask[test])
    err = np.sqrt(np.mean((full - X[test]) ** 2))
    assert err < 0.08  # within twice the noise, the missing entries included
    # Mean filling, the baseline it beats: PCA of the holes filled by the observed means.
    observed = np.repeat(mask[train], 3, axis=1)
    filled = np.where(observed, X[train], np.nanmean(np.where(observed, X[train], np.nan), axis=0))
    baseline = PPCA(6, method="pca", tol=1e-7, max_iter=3000, group=3).fit(filled)
    assert subspace_angles(baseline.components_.T, basis).max() > 0.3
    base_err = np.sqrt(np.mean((baseline.reconstruct(X[test], mask[test]) - X[test]) ** 2))
    assert base_err > 3 * err


def test_bppca_prunes_the_components_the_data_do_not_support(rng):
    X, basis = _low_rank(rng, n=100, rank=3, spread=(20.0, 5.0))
    mask = _holes(rng, 100, 40, 0.2)
    fit = PPCA(8, method="bppca", tol=1e-7, max_iter=3000, group=3).fit(X, mask)
    assert fit.n_components_ == 3
    assert subspace_angles(fit.components_.T, basis).max() < 0.01
    kept = np.sort(fit.ard_variances_)[::-1]
    assert kept[3] < 1e-6 * kept[2]


def test_the_blocks_of_the_e_step_do_not_change_the_fit(rng):
    X, _ = _low_rank(rng)
    mask = _holes(rng, 80, 40, 0.3)
    a = PPCA(5, method="bppca", max_iter=40, tol=1e-12, group=3, block_size=7).fit(X, mask)
    b = PPCA(5, method="bppca", max_iter=40, tol=1e-12, group=3, block_size=1000).fit(X, mask)
    np.testing.assert_allclose(a.explained_variance_, b.explained_variance_, rtol=1e-10)
    assert subspace_angles(a.components_.T, b.components_.T).max() < 1e-8


def test_reconstruct_fits_the_latent_on_the_observed_entries_only(rng):
    X, _ = _low_rank(rng)
    fit = PPCA(6, method="ppca", tol=1e-8, group=3).fit(X)
    x = X[0].copy()
    mask = np.ones(40, dtype=bool)
    mask[:15] = False
    x[:45] = 1e6  # what the missing entries hold must not matter
    np.testing.assert_allclose(fit.reconstruct(x, mask), fit.reconstruct(X[0], mask), atol=1e-9)
    assert np.abs(fit.reconstruct(x, mask)[:45] - X[0, :45]).max() < 0.3


@pytest.mark.parametrize("kwargs, mask, message", [
    ({"n_components": 10}, None, "n_components=10 needs at least 11 samples, got 10"),
    ({"method": "svd"}, None, "method: expected one of pca, ppca, bppca, got 'svd'"),
    ({"group": 4}, None, "X: 9 columns is not a multiple of group=4"),
])
def test_bad_settings_are_refused_with_the_reason(kwargs, mask, message):
    X = np.random.default_rng(0).standard_normal((10, 9))
    with pytest.raises(ValueError) as info:
        PPCA(**{"n_components": 2, "group": 3, **kwargs}).fit(X, mask)
    assert str(info.value) == message


def test_bad_data_are_refused_with_the_reason():
    X = np.random.default_rng(0).standard_normal((10, 9))
    mask = np.ones((10, 3), dtype=bool)
    mask[:, 1] = False
    with pytest.raises(ValueError) as info:
        PPCA(2, group=3).fit(X, mask)
    assert str(info.value) == ("X: column group(s) [1] (1 in all) are never observed; their mean and components "
                               "are undetermined")
    partly = X.copy()
    partly[2, 4] = np.nan
    with pytest.raises(ValueError) as info:
        PPCA(2, group=3).fit(partly)
    assert str(info.value) == "X: a group of 3 columns is partly NaN; a group is observed or missing as a whole"
    with pytest.raises(ValueError) as info:
        PPCA(2, group=3).fit(partly, np.ones((10, 3), dtype=bool))
    assert str(info.value) == "X: non-finite value at an observed entry (sample 2, column 4)"
    empty = np.ones((10, 3), dtype=bool)
    empty[5] = False
    with pytest.raises(ValueError) as info:
        PPCA(2, group=3).fit(X, empty)
    assert str(info.value) == "X: sample(s) [5] have no observed entry"


def test_the_aam_appearance_model_marginalises_missing_pixels(rng):
    from d3dmm.training.aam.appearance import fit_appearance

    X, basis = _low_rank(rng, n=60, groups=40, rank=4, noise=0.02)
    mask = np.repeat(_holes(rng, 60, 40, 0.3), 3, axis=1)
    angles = {}
    for method in ("pca", "ppca", "bppca"):
        mean, modes, variances = fit_appearance(X, mask, method=method, components=4)
        assert modes.shape == (120, 4) and np.all(np.diff(variances) <= 0)
        np.testing.assert_allclose(modes.T @ modes, np.eye(4), atol=1e-10)
        angles[method] = subspace_angles(modes, basis).max()
    assert angles["ppca"] < 0.02 and angles["bppca"] < 0.02 and angles["pca"] > 0.2
