"""The joint methods in the evaluation (issue 25): ``[data] views``, ``[evaluation] joint_views``,
``ours_joint``, ``landmark_joint`` and ``mff_joint`` scored on K-view sets of one identity."""

import dataclasses
import json

import numpy as np
import pytest

from d3dmm.training.config import Config, DataConfig, config_from_dict, data_settings, load_config, run_settings
from d3dmm.training.crossval import JointSets, crossval, fit_scores, score_joint_set
from d3dmm.evaluation.protocol import SampleScorer
from d3dmm.training.methods import registry
from d3dmm.training.methods.base import Start
from d3dmm.training.methods.joint import LandmarkJointMethod
from d3dmm.training.methods.landmark_contour import LandmarkContourMethod
from d3dmm.training.methods.mff import MffJointMethod, MffMethod

from test_crossval import CONFIG

PLAN = [[0.0, 0.0], [-30.0, 10.0], [30.0, -5.0]]


@pytest.fixture(scope="module")
def views(small_model):
    """Identity 1's three samples of a data set with a three-view plan."""
    from d3dmm.training.faces import IdentitySource
    from d3dmm.training.synth import make_sample

    data = DataConfig(samples_per_identity=3, height=120, width=160, pixels_per_mm=0.45, views=PLAN)
    identities = IdentitySource(small_model, data.seed, data.detail_mm, data.albedo_detail)
    return [make_sample(small_model, identities, data, 3 + j) for j in range(3)]


def test_the_view_plan_and_joint_views_keys_are_read_and_checked():
    config = config_from_dict({"data": {"samples_per_identity": 6, "views": [[0, 0], [-30, 10]]},
                               "evaluation": {"joint_views": 2}}, "c")
    assert config.data.views == [[0.0, 0.0], [-30.0, 10.0]] and config.evaluation.joint_views == 2
    for data, message in (({"views": [[0, 0, 1]]}, r"c: \[data\] views: expected a list of pairs of finite numbers"),
                          ({"views": [0, 0]}, r"c: \[data\] views: expected a list of pairs"),
                          ({"views": [[0, 100]]}, r"c: \[data\] views: view 0 \[yaw, pitch\] = \[0, 100\]: expected "
                                                  r"both within \[-90, 90\] degrees"),
                          ({"views": [[0, 0], [10, 0]], "samples_per_identity": 3},
                           r"c: \[data\] views: 2 views, but samples_per_identity = 3: expected a multiple of the "
                           r"number of views")):
        with pytest.raises(ValueError, match=message):
            config_from_dict({"data": data}, "c")
    with pytest.raises(ValueError, match=r"c: \[evaluation\] joint_views: expected a positive value, got 0"):
        config_from_dict({"evaluation": {"joint_views": 0}}, "c")
    # The defaults record what runs recorded before the keys: a data set or run directory of
    # before is still this config's.
    default = Config()
    assert "views" not in data_settings(default.data) and "joint_views" not in run_settings(default)["evaluation"]
    assert "views" not in run_settings(default)["data"]
    assert data_settings(default.data) == {k: v for k, v in dataclasses.asdict(default.data).items() if k != "views"}
    assert run_settings(config)["data"]["views"] == [[0.0, 0.0], [-30.0, 10.0]]
    assert run_settings(config)["evaluation"]["joint_views"] == 2


def test_a_view_plan_poses_each_identitys_samples_in_turn(views):
    # Sample j of an identity takes view j % V, roll 0; the rest of the sample is drawn as without a plan.
    np.testing.assert_allclose([v.meta["yaw_pitch_roll_deg"] for v in views], [[*p, 0.0] for p in PLAN], atol=1e-9)
    assert {v.identity for v in views} == {"id00001"}


def test_joint_methods_are_scored_only_with_joint_views_of_two_or_more(tmp_path, capsys):
    from d3dmm.cli.main import main

    joint = ["ours_joint", "landmark_joint", "mff_joint"]
    default = [c.name for c in registry.resolve([])[0]]
    assert not set(joint) & set(default) and registry.resolve([])[1] == registry.resolve([], joint_views=1)[1]
    assert [c.name for c in registry.resolve([], joint_views=3)[0]] == default + joint
    with pytest.raises(ValueError, match=r"\[evaluation\] methods: method 'landmark_joint' cannot run here: it fits "
                                         r"several views of one face together: set \[evaluation\] joint_views to 2 "
                                         r"or more \(it is 1\)"):
        registry.resolve(["landmark", "landmark_joint"])
    path = tmp_path / "c.toml"
    path.write_text(CONFIG + "joint_views = 3\n")  # CONFIG: 2 samples per identity
    assert main(["crossval", "--config", str(path), "--out", str(tmp_path / "cv")]) == 2
    assert ("[evaluation] joint_views = 3: expected at most [data] samples_per_identity (2); the joint methods fit "
            "sets of that many samples of one test identity") in capsys.readouterr().err
    assert not (tmp_path / "cv").exists()  # refused before any work


def test_test_samples_gather_into_sets_of_k_of_one_identity():
    class S:
        def __init__(self, identity, i):
            self.identity, self.i = identity, i

    sets = JointSets(2)
    got = [sets.add(S(ident, i), None, {}) for i, ident in enumerate("aabaaba")]
    assert [None if g is None else [v[0].i for v in g] for g in got] == [None, [0, 1], None, None, [3, 4], [2, 5], None]
    assert [v[0].i for v in sets.waiting["a"]] == [6]  # short of a set: scored by the single-image methods only
    assert all(JointSets(1).add(S("a", i), None, {}) is None for i in range(3))


def test_one_view_of_a_joint_method_is_its_single_image_method(views, small_model):
    s = views[1]
    config = Config()
    joint, single = LandmarkJointMethod(small_model, config), LandmarkContourMethod(small_model, config)
    joint.lambda_ = single.lambda_ = 256.0
    a, b = joint.fit_image(s.image, Start(s.landmarks)), single.fit_image(s.image, Start(s.landmarks))
    np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-9 * small_model.std[0])
    np.testing.assert_allclose(a.pose.vector, b.pose.vector, atol=1e-9)
    config.mff.levels, config.mff.iterations = [2.0, 1.0], [2.0, 2.0]  # fewer steps: the same fit, faster
    a = MffJointMethod(small_model, config).fit_image(s.image, Start(s.landmarks))
    b = MffMethod(small_model, config).fit_image(s.image, Start(s.landmarks))
    # The same fit from starts equal to rounding (the joint landmark fit stops at a tolerance).
    np.testing.assert_allclose(a.alpha, b.alpha, rtol=0, atol=1e-5 * small_model.std[0])
    np.testing.assert_allclose(a.pose.vector, b.pose.vector, rtol=0, atol=1e-6)


def test_a_set_is_fitted_together_and_each_view_scored_with_the_shared_shape(views, small_model):
    method = LandmarkJointMethod(small_model, Config())
    method.lambda_ = 256.0
    rows = [{"identity": v.identity} for v in views]
    score_joint_set(small_model, [method], [(v, v.landmarks, row, True) for v, row in zip(views, rows)])
    fits = method.fit_images([v.image for v in views], [Start(v.landmarks) for v in views])
    assert all(np.array_equal(f.alpha, fits[0].alpha) for f in fits)
    for v, row, fit in zip(views, rows, fits):
        expected = fit_scores(small_model, SampleScorer(small_model, v), fit, 0.0, split_error=True)
        assert {k: x for k, x in row["landmark_joint"].items() if k != "seconds"} == \
            {k: x for k, x in expected.items() if k != "seconds"}



def test_views_whose_errors_are_alike_weigh_as_one(views, small_model):
    from d3dmm.fit.joint import landmark_joint_fit

    lm = views[0].landmarks.astype(float)
    one, (pose,) = landmark_joint_fit(small_model, [lm], lam=256.0, iterations=30)
    # Three copies of one view's landmarks, errors fully correlated: the one view's fit.
    same, poses = landmark_joint_fit(small_model, [lm] * 3, lam=256.0, iterations=30, correlation=1.0)
    np.testing.assert_allclose(same, one, rtol=0, atol=1e-6 * small_model.std[0])
    np.testing.assert_allclose(poses[2].vector, pose.vector, rtol=0, atol=1e-8)
    # Independent errors: three times the landmarks' weight against the prior, a shape further from the mean.
    independent, _ = landmark_joint_fit(small_model, [lm] * 3, lam=256.0, iterations=30)
    assert np.linalg.norm(independent / small_model.std) > np.linalg.norm(one / small_model.std)
    with pytest.raises(ValueError, match=r"joint fit: correlation: expected a value in \[0, 1\], got 1.5"):
        landmark_joint_fit(small_model, [lm], correlation=1.5)


@pytest.mark.slow  # end to end; `make test-all`
def test_crossval_scores_the_joint_methods_on_sets_of_test_identities(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(CONFIG + 'methods = ["ours", "landmark_contour", "ours_joint", "landmark_joint"]\n'
                    "joint_views = 2\n")
    out = tmp_path / "cv"
    summary = crossval(load_config(path), out, progress=False)
    results = json.loads((out / "results.json").read_text())
    rows = results["samples"]
    # 2 samples per identity: every sample is in a set, and the two of a set share one shape.
    assert all("ours_joint" in r and "landmark_joint" in r for r in rows) and len(rows) == 18
    assert summary["ours_joint"]["samples"] == summary["landmark_joint"]["samples"] == 18
    for m in ("ours_joint", "landmark_joint"):
        assert 0 < summary[m]["face_true_pose"] < 20 and m in summary["ours"]["ratio_to"]
    fold = json.loads((out / "folds" / "fold00.json").read_text())
    assert fold["methods"] == ["ours", "landmark_contour", "ours_joint", "landmark_joint"]
    assert "ours_joint, landmark_joint: each fits sets of `[evaluation] joint_views` test samples" in \
        (out / "report.md").read_text()
    # One trained fitter scored with the same protocol: the joint methods from what it knows.
    from d3dmm.io.model_io import load_model_npz
    from d3dmm.training.crossval import evaluate
    from d3dmm.training.train import load_training_set, train_fitter

    config = load_config(path)
    samples, targets = load_training_set(out / "data", out / "targets", progress=False)
    fitter, _ = train_fitter(load_model_npz(out / "data" / "model.npz"), samples, targets, config.cascade,
                             progress=False)
    scored = evaluate(fitter, out / "data", tmp_path / "eval", config, progress=False)
    assert scored["ours_joint"]["samples"] == scored["landmark_joint"]["samples"] == scored["ours"]["samples"] == 18
