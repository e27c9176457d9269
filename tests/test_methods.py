"""The fitting-method family: registry, interface, results, the cascade's stage learning,
the summary and its bootstrap."""

import json
import pickle

import numpy as np
import pytest

from d3dmm.training.config import load_config
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.fit.result import OUTPUTS, FitResult
from d3dmm.fit.landmark_fit import mean_shape_fit
from d3dmm.training.cascade import learn_stages
from d3dmm.training.crossval import bootstrap_ratio, crossval, summarise
from d3dmm.training.methods import registry
from d3dmm.training.methods.base import FittingMethod, Start
from d3dmm.training.regressors import FixedLearner, RidgeLearner

from test_crossval import CONFIG


class ToyMethod(FittingMethod):
    """The mean shape, posed by the landmarks: a method added through the registry alone."""

    name = "toy"
    label = "toy method"

    def fit(self, samples):
        self.n_training_ = len(samples.images)
        return self

    def fit_image(self, image, start):
        return self.result(*mean_shape_fit(self.model, start.landmarks), start)


@pytest.mark.slow  # end to end; `make test-all`
def test_a_method_added_through_the_registry_is_scored_reported_and_plotted(tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setitem(registry.REGISTRY, "toy", ToyMethod)
    path = tmp_path / "c.toml"
    path.write_text(CONFIG + 'methods = ["landmark", "toy"]\n')
    out = tmp_path / "cv"
    summary = crossval(load_config(path), out, progress=False)
    results = json.loads((out / "results.json").read_text())
    assert set(results["summary"]) == {"landmark", "toy"} == set(summary)
    assert set(results["summary"]["toy"]) >= {"face", "facial_component", "ratio_to_landmark",
                                              "ratio_to_landmark_ci95"}
    assert all("toy" in r and "ours" not in r for r in results["samples"])
    # The toy is the mean shape: the same numbers as the registered mean-shape method would give.
    assert summary["toy"]["face"] > summary["landmark"]["face"] * 0.9
    assert "| toy | " in (out / "report.md").read_text()
    ced = Image.open(out / "ced_face.png")
    assert ced.text["Description"] == "methods: landmark, toy"
    fold = json.loads((out / "folds" / "fold00.json").read_text())
    assert fold["methods"] == ["landmark", "toy"] and fold["toy_n_training"] == fold["train_samples"]


def test_unknown_and_unavailable_methods_are_clear_errors(tmp_path, monkeypatch, capsys):
    from d3dmm.cli.main import main

    path = tmp_path / "c.toml"
    path.write_text('[evaluation]\nmethods = ["nope"]\n')
    assert main(["crossval", "--config", str(path), "--out", str(tmp_path / "cv")]) == 2
    err = capsys.readouterr().err
    assert "[evaluation] methods: unknown method 'nope' (known: ours, ours+mff, landmark, landmark_contour, mff, eos, mean_shape, targets, ours_joint, landmark_joint, mff_joint)" in err
    assert not (tmp_path / "cv").exists()  # refused before any work
    monkeypatch.setattr(registry.EosMethod, "unavailable", classmethod(lambda cls: "eos-py is not installed: pip x"))
    with pytest.raises(ValueError, match="method 'eos' cannot run here: eos-py is not installed: pip x"):
        registry.resolve(["ours", "eos"])
    classes, skipped = registry.resolve([])
    assert [c.name for c in classes] == ["ours", "ours+mff", "landmark", "landmark_contour", "mff", "mean_shape",
                                         "targets"]
    assert skipped == {"eos": "eos-py is not installed: pip x"}
    with pytest.raises(ValueError, match="'targets' cannot run here: no registration targets"):
        registry.resolve(["targets"], have_targets=False)
    with pytest.raises(ValueError, match="expected a list of strings"):
        path.write_text("[evaluation]\nmethods = [1]\n")
        load_config(path)


def _rows(ratio_by_identity, n_per=3, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for ident, ratio in ratio_by_identity.items():
        for _ in range(n_per):
            base = rng.uniform(2, 4)
            rows.append({"identity": ident, "landmark": {"face": base, "facial_component": base / 2},
                         "ours": {"face": ratio * base, "facial_component": ratio * base / 2, "yaw_deg": 1.0}})
    return rows


def test_summarise_means_and_ratios():
    rows = _rows({"a": 0.5, "b": 0.5, "c": 0.5})
    s = summarise(rows, bootstrap=50, seed=1)
    assert list(s) == ["ours", "landmark"]
    assert s["landmark"]["face"] == pytest.approx(np.mean([r["landmark"]["face"] for r in rows]))
    assert s["ours"]["yaw_deg"] == 1.0 and "yaw_deg" not in s["landmark"]
    assert s["ours"]["ratio_to_landmark"]["face"] == pytest.approx(0.5)
    assert s["ours"]["ratio_to_landmark_ci95"]["facial_component"] == pytest.approx([0.5, 0.5])
    assert s["landmark"]["ratio_to_landmark"]["face"] == 1.0
    # Without the landmark fit there is nothing to take a ratio to.
    assert "ratio_to_landmark" not in summarise(rows, 10, 0, ["ours"])["ours"]


def test_bootstrap_resamples_identities():
    rows = _rows({"a": 0.4, "b": 0.6, "c": 0.8, "d": 1.0}, n_per=2)
    lo, hi = bootstrap_ratio(rows, "ours", "face", 400, seed=3)
    assert lo < 0.7 < hi and 0.4 <= lo and hi <= 1.0
    assert bootstrap_ratio(rows, "ours", "face", 400, seed=3) == [lo, hi]
    # One identity's samples always move together: with one identity the interval is a point.
    one = [r for r in rows if r["identity"] == "b"]
    assert bootstrap_ratio(one, "ours", "face", 100, seed=0) == pytest.approx([0.6, 0.6])


def test_learn_stages_on_a_linear_problem():
    # The features are a linear map of the remaining error of the first two parameters'
    # signal; each goal adds noise that no feature sees, and the third parameter is
    # invisible altogether.
    rng = np.random.default_rng(0)
    n = 400
    signal = rng.normal(size=(n, 3))
    goal = signal + 0.1 * rng.normal(size=(n, 3))
    current = np.zeros((n, 3))
    mix = rng.normal(size=(2, 20))

    def features(cur):
        return ((signal - cur)[:, :2] @ mix).astype(np.float32)

    groups = np.repeat(np.arange(40), 10)
    held = groups >= 32
    learner = RidgeLearner([1e-3, 1e6], per_parameter=True, tolerance=0.01)
    stages, errors, lambdas = learn_stages(features, current, goal, ~held, held, learner, 5, 0.01, True)
    # The first stage explains the visible signal, down to the unseen noise; the next helps
    # no parameter by 1%, so the cascade stops after one.
    assert len(stages) == 1 and len(errors) == 2
    assert errors[1]["held_out_per_parameter"][0] < 0.02 and errors[1]["held_out_per_parameter"][1] < 0.02
    # The invisible parameter is never updated, and took the strong prior as its lambda.
    assert np.all(stages[0].w[:, 2] == 0) and stages[0].b[2] == 0
    assert errors[1]["held_out_per_parameter"][2] == errors[0]["held_out_per_parameter"][2]
    # In the parameter's own units: the invisible one's error is its goal's RMS on held-out rows.
    assert errors[1]["held_out_rms"][2] == pytest.approx(np.sqrt(np.mean(goal[held, 2] ** 2)))
    assert errors[1]["held_out_rms"][0] < 0.15 * errors[0]["held_out_rms"][0]
    assert lambdas[0] == [1e-3, 1e-3, 1e6]
    # One lambda and one stop per stage: the stop is on the mean held-out error.
    common = RidgeLearner([1e-3, 1e6])
    stages, errors, lambdas = learn_stages(features, current, goal, ~held, held, common, 5, 0.01, False)
    assert len(stages) == 1 and lambdas == [1e-3]
    # A fixed updater applies the first regressor at every stage, here forced to run all 3.
    stages, _, lambdas = learn_stages(features, current, goal, ~held, held, FixedLearner([1e-3]), 3, -1.0, False)
    assert len(stages) == 3 and all(s is stages[0] for s in stages) and lambdas == [1e-3] * 3


def test_fit_result_survives_save_load_and_pickle(small_model, tmp_path):
    alpha = small_model.sample_alpha(np.random.default_rng(2))
    pose = WeakPerspectivePose.from_euler(0.9, yaw=12, pitch=-4, roll=3, tx=160, ty=120, depth_offset=5.0)
    lm = np.full((68, 2), np.nan)
    lm[small_model.defined_landmarks] = pose.project(small_model.landmarks(alpha)[small_model.defined_landmarks])
    history_alpha = np.stack([np.zeros_like(alpha), alpha])
    history_pose = np.stack([pose.full_vector, pose.full_vector])
    result = FitResult(alpha, pose, small_model, lm, history_alpha, history_pose, method="test")
    image = np.full((240, 320), 0.5)
    written = result.save(tmp_path / "fit", image, info={"image": "x.png"}, outputs=OUTPUTS)
    assert {p.name for p in written} == {"fit.ply", "fit.npy", "fit_depth.png", "fit_depth.json", "fit_overlay.png",
                                         "fit.pts", "fit.json"}
    back = FitResult.load(tmp_path / "fit", small_model)
    np.testing.assert_allclose(back.alpha, result.alpha)
    np.testing.assert_allclose(back.pose.full_vector, result.pose.full_vector)
    np.testing.assert_allclose(back.landmarks, result.landmarks, equal_nan=True)
    np.testing.assert_allclose(back.initial_landmarks, lm, equal_nan=True)
    np.testing.assert_allclose(back.history_alpha, history_alpha)
    assert back.method == "test" and len(back.history) == 2
    # In memory only, as joblib sends a result to a worker; no file is ever unpickled.
    again = pickle.loads(pickle.dumps(result))
    np.testing.assert_allclose(again.vertices, result.vertices)
    np.testing.assert_allclose(result.landmarks[small_model.defined_landmarks], lm[small_model.defined_landmarks],
                               atol=1e-9)
    (tmp_path / "bad.json").write_text(json.dumps({"pose": [0] * 7}))
    with pytest.raises(ValueError, match="bad.json: missing field 'alpha_mm'"):
        FitResult.load(tmp_path / "bad", small_model)


def test_eos_round_trip(small_model):
    pytest.importorskip("eos")
    from d3dmm.training.config import Config
    from d3dmm.training.methods.eos import EosMethod

    pose = WeakPerspectivePose.from_euler(1.5, yaw=15, pitch=5, roll=-3, tx=320, ty=240)
    lm = np.full((68, 2), np.nan)
    ids = small_model.defined_landmarks
    lm[ids] = pose.project(small_model.landmarks()[ids])  # the mean shape: nothing for the shape to explain
    config = Config()
    config.data.landmarks = "vertices"  # fixed correspondences: the jaw at its vertices, as given here
    method = EosMethod(small_model, config)
    method.lambda_ = 30.0
    fit = method.fit_image(np.zeros((480, 640)), Start(lm))
    assert fit.method == "eos"
    # Our model went to eos and its fit came back in our coefficients and pose.
    assert np.abs(fit.alpha / small_model.std).max() < 0.5
    assert np.abs(np.subtract(fit.pose.euler, pose.euler)).max() < 3.0
    assert np.nanmean(np.linalg.norm(fit.landmarks - lm, axis=1)) < 2.0


def test_evaluate_scores_the_baselines_with_the_lambdas_the_fitter_records(small_model):
    from d3dmm.fit.fitter_meta import FitterMeta
    from d3dmm.fit.landmark_fit import landmark_linear_fit
    from d3dmm.training.config import Config
    from d3dmm.training.methods.landmark import LandmarkMethod
    from d3dmm.training.methods.landmark_contour import LandmarkContourMethod

    class Trained:  # what from_fitter reads of a fitter: the metadata d3dmm train writes
        meta = FitterMeta(lambdas={"landmark": 64.0, "landmark_contour": 1024.0})

    class Untrained:
        meta = FitterMeta()

    config = Config()
    grid = config.evaluation.landmark_lambdas
    assert grid[len(grid) // 2] == 256.0  # the middle of the grid, the fallback
    method = LandmarkMethod(small_model, config).from_fitter(Trained)
    assert method.lambda_ == 64.0 and method.lambda_scores_ is None
    assert LandmarkContourMethod(small_model, config).from_fitter(Trained).lambda_ == 1024.0
    assert LandmarkMethod(small_model, config).from_fitter(Untrained).lambda_ == 256.0
    # Its fits use that lambda.
    pose = WeakPerspectivePose.from_euler(1.5, yaw=15, pitch=5, roll=-3, tx=320, ty=240)
    landmarks = np.full((68, 2), np.nan)
    ids = small_model.defined_landmarks
    alpha = np.zeros(small_model.n_components)
    alpha[:10] = np.random.default_rng(1).normal(size=10) * small_model.std[:10]
    landmarks[ids] = pose.project(small_model.instance(alpha)[small_model.landmark_ids[ids]])
    fit = method.fit_image(np.zeros((480, 640), np.uint8), Start(landmarks))
    np.testing.assert_allclose(fit.alpha, landmark_linear_fit(small_model, landmarks, lam=64.0)[0])
    assert not np.allclose(fit.alpha, landmark_linear_fit(small_model, landmarks, lam=256.0)[0])
