"""The analysis-by-synthesis baseline (mff, ours+mff) and the slow methods' subset."""

import numpy as np
import pytest

from d3dmm.training.config import Config, MffConfig, config_from_dict
from d3dmm.core.model import MorphableModel
from d3dmm.evaluation.protocol import SampleScorer
from d3dmm.io.sample import load_sample
from d3dmm.training.crossval import report_markdown, slow_subset, summarise
from d3dmm.training.methods.base import Start, TrainingSet, posed
from d3dmm.training.methods.mff import CascadeMffMethod, MffMethod
from d3dmm.training.mff import MultiFeatureFitter, sh_basis
from d3dmm.training.synth import synthesize


@pytest.fixture(scope="module")
def samples(small_model, tmp_path_factory):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = 6, 1, 11
    root = tmp_path_factory.mktemp("mff")
    synthesize(c, root, model=small_model, progress=False)
    return [load_sample(p) for p in sorted((root / "samples").glob("*.npz"))]


def test_mff_refines_its_landmark_fit_start(samples, small_model):
    method = MffMethod(small_model, Config())
    before, after = [], []
    for s in samples:
        scorer = SampleScorer(small_model, s)
        start = Start(s.landmarks)
        alpha, pose = method.start(s.image, start)
        before.append(scorer.score(posed(small_model, s, alpha, pose)).face)
        fit = method.fit_image(s.image, start)
        assert fit.method == "mff"
        after.append(scorer.score(posed(small_model, s, fit.alpha, fit.pose)).face)
    # From the pixels, edges and landmarks together it gets closer to the scan than the landmarks alone.
    assert np.mean(after) < 0.9 * np.mean(before)


def test_the_spherical_harmonics_shading_fits_a_lambertian_light_exactly():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] < -0.3]  # facing the camera, and the light: no clamp
    light = np.array([0.3, -0.2, -0.9]) / np.linalg.norm([0.3, -0.2, -0.9])
    shading = 0.3 + 0.7 * (n @ light)
    coef, *_ = np.linalg.lstsq(sh_basis(n), shading, rcond=None)
    np.testing.assert_allclose(sh_basis(n) @ coef, shading, atol=1e-10)


def test_a_model_without_albedo_is_fitted_with_a_constant_one(samples, small_model):
    bare = MorphableModel(small_model.mean, small_model.basis, small_model.variances, small_model.triangles,
                          small_model.landmark_ids, metadata={"source": "test"})
    fitter = MultiFeatureFitter(bare, MffConfig())
    assert fitter.albedo_note == "one constant albedo (the model has no albedo part), with a per-channel colour gain"
    assert "first 10 components" in MultiFeatureFitter(small_model, MffConfig()).albedo_note
    s = samples[0]
    method = MffMethod(bare, Config())
    alpha, pose, info = fitter.fit(s.image, *method.start(s.image, Start(s.landmarks)), s.landmarks)
    assert np.isfinite(alpha).all() and info["iterations"] == 13 and info["albedo"] == []
    assert 0 < info["pixel_rms"] < 0.2 and info["seconds"] > 0


def test_a_start_trusted_by_its_error_holds_its_shape(samples, small_model):
    fitter = MultiFeatureFitter(small_model, MffConfig())
    method = MffMethod(small_model, Config())
    s = samples[1]
    alpha0, pose0 = method.start(s.image, Start(s.landmarks))
    free, _, _ = fitter.fit(s.image, alpha0, pose0, s.landmarks)
    held, _, _ = fitter.fit(s.image, alpha0, pose0, s.landmarks, prior_sigma=np.full(5, 1e-4))
    std = small_model.std
    # The first five coefficients stay within 0.005 standard deviations of the start; free,
    # they move by more than 0.05; the rest move either way.
    assert np.abs((held - alpha0)[:5] / std[:5]).max() < 5e-3
    assert np.abs((free - alpha0)[:5] / std[:5]).max() > 0.05
    assert np.abs((held - alpha0)[5:40] / std[5:40]).max() > 0.05


def test_ours_mff_trusts_the_cascade_as_far_as_its_held_out_error(small_model):
    from d3dmm.fit.fitter_meta import CascadeStageErrors, FitterMeta, TrainingReport

    class Fitter:
        class cascade:
            n_shape = 3
        meta = FitterMeta(training=TrainingReport(
            cascade_stage_errors=tuple(CascadeStageErrors(1.0, 1.0, (1.0,) * 4, rms)
                                       for rms in ((2.0, 2.0, 2.0, 9.0), (0.5, 1.5, 0.25, 7.0))),
            cascade_lambdas=(1.0,)))

    class Trained:
        name = "ours"
        fitter_ = Fitter

    method = CascadeMffMethod(small_model, Config())
    method.cascade_ = Trained
    np.testing.assert_array_equal(method.prior_sigma(), [0.5, 1.0, 0.25])  # the shape's, at most 1
    off = Config()
    off.mff.cascade_prior = False
    method = CascadeMffMethod(small_model, off)
    method.cascade_ = Trained
    assert method.prior_sigma() is None
    assert MffMethod(small_model, Config()).prior_sigma() is None


def test_ours_mff_refines_the_folds_own_cascade(small_model):
    class Trained:  # what CascadeMethod.fit leaves in the training set
        name = "ours"

    training = TrainingSet(small_model, [], [], Config(), shared={"ours": Trained})
    assert CascadeMffMethod(small_model, Config()).fit(training).cascade_ is Trained


def test_the_slow_subset_is_fixed_and_ratios_use_the_samples_both_scored(tmp_path):
    keep = slow_subset(50, 20, seed=3)
    assert keep.sum() == 20 and np.array_equal(keep, slow_subset(50, 20, seed=3))
    assert slow_subset(50, 0, 3).all() and slow_subset(50, 80, 3).all()
    rng = np.random.default_rng(2)
    rows = []
    for i in np.argsort(keep, kind="stable"):  # the subset's samples last: the first row has no mff
        row = {"identity": f"id{i % 10}"}
        for m in ("ours", "landmark", "mff"):
            if m != "mff" or keep[i]:
                row[m] = {"face": float(rng.uniform(2, 6)), "facial_component": float(rng.uniform(2, 6)),
                          "seconds": 0.1}
        rows.append(row)
    s = summarise(rows, bootstrap=50, seed=0)
    assert list(s) == ["ours", "landmark", "mff"]  # found though the first row has no mff
    assert s["mff"]["samples"] == 20 and s["ours"]["samples"] == 50
    sub = [r for r in rows if "mff" in r]
    assert s["mff"]["ratio_to_landmark"]["face"] == pytest.approx(
        np.mean([r["mff"]["face"] for r in sub]) / np.mean([r["landmark"]["face"] for r in sub]))
    assert s["ours"]["ratio_to"]["mff"]["face"] == pytest.approx(
        np.mean([r["ours"]["face"] for r in sub]) / np.mean([r["mff"]["face"] for r in sub]))
    low, high = s["ours"]["ratio_to_ci95"]["mff"]["face"]
    assert low < s["ours"]["ratio_to"]["mff"]["face"] < high
    report = report_markdown(s, "t")
    assert "mff: scored on a fixed random subset of 20 of the 50 test samples" in report
    assert "| mff | " in report.split("ours against each method")[1]
    # The CED plots draw each method over the samples it scored.
    from d3dmm.training.plots import ced_plots

    paths = ced_plots(rows, tmp_path, ["ours", "landmark", "mff"])
    assert [p.name for p in paths] == ["ced_face.png", "ced_facial_component.png"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_bad_mff_settings_are_named():
    with pytest.raises(ValueError, match=r"c: \[mff\] levels and iterations: expected lists of the same non-zero "
                                         r"length, got 3 and 2"):
        config_from_dict({"mff": {"iterations": [2, 2]}}, "c")
    with pytest.raises(ValueError, match=r"c: \[mff\] levels: expected whole numbers in 1..64, got \[1.5, 1.0\]"):
        config_from_dict({"mff": {"levels": [1.5, 1], "iterations": [2, 2]}}, "c")
    with pytest.raises(ValueError, match=r"c: \[evaluation\] slow_subset: expected 0 \(every sample\) or a positive "
                                         r"count, got -1"):
        config_from_dict({"evaluation": {"slow_subset": -1}}, "c")
