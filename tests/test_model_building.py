"""Learning a model from registered scans (training.model_building, `d3dmm model --targets`)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from d3dmm.cli.main import main
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.model_io import save_model_npz
from d3dmm.io.models import load_model
from d3dmm.io.targets import Target, save_target
from d3dmm.training.model_building import build_model, learnable, min_observing_scans
from d3dmm.training.model_measures import compactness, patch_mask, vertex_distance

RANK = 4


def _scans(model, rng, n):
    """True shapes of rank RANK (model frame) and their registered, rigidly moved, holed versions."""
    alpha = rng.standard_normal((n, RANK)) * model.std[:RANK]
    truth = np.array([model.instance(a) for a in alpha])
    moved, observed = [], []
    for shape in truth:
        r = Rotation.from_euler("xyz", rng.uniform(-8, 8, 3), degrees=True).as_matrix()
        moved.append(shape @ r.T + np.array([5.0, -3.0, 1000.0]) + rng.normal(0, 2, 3))
        observed.append(patch_mask(model.mean, 0.25, rng))
    return truth, np.array(moved), np.array(observed)


def _write(folder, model, moved, observed):
    """A registration output: OUT/model.npz and OUT/targets/*.npz."""
    save_model_npz(model, folder / "model.npz")
    pose = WeakPerspectivePose.from_euler(1.0, 0.0, 0.0, 0.0)
    for i, (v, o) in enumerate(zip(moved, observed)):
        save_target(Target(v, o, np.zeros(3), pose, {}), folder / "targets" / f"{i:06d}.npz")


@pytest.fixture(scope="module")
def scans(small_model):
    return _scans(small_model, np.random.default_rng(5), 30)


def test_a_model_from_holed_registrations_spans_unseen_faces(tmp_path, small_model, scans):
    truth, moved, observed = scans
    _write(tmp_path, small_model, moved[:24], observed[:24])
    messages = []
    model, report = build_model(tmp_path, method="ppca", n_components=RANK, say=messages.append, progress=False)
    assert report["scans"] == 24 and report["skipped"] == 0 and report["components"] == RANK
    assert report["observed_fraction"] == pytest.approx(0.75, abs=0.01)
    # Unseen faces (complete) lie in its span: rigidly aligned to its mean, the rest is the alignment's.
    from d3dmm.core.similarity import aligned

    errors = []
    for shape in truth[24:]:
        shape = aligned(shape, model.mean)
        fit = model.instance(model.project_shape(shape))
        errors.append(vertex_distance(fit.reshape(-1), shape.reshape(-1)))
    mean_only = np.mean([vertex_distance(model.mean.reshape(-1), aligned(s, model.mean).reshape(-1))
                         for s in truth[24:]])
    assert np.mean(errors) < 0.05 and mean_only > 2.0
    # It keeps the template's mesh, landmarks and regions, and loads through the one loader.
    save_model_npz(model, tmp_path / "learnt.npz")
    loaded = load_model(tmp_path / "learnt.npz")
    np.testing.assert_array_equal(loaded.triangles, small_model.triangles)
    np.testing.assert_array_equal(loaded.landmark_ids, small_model.landmark_ids)
    assert sorted(loaded.regions) == sorted(small_model.regions)
    assert loaded.metadata["method"] == "ppca" and loaded.n_components == RANK


def test_vertices_seen_in_fewer_scans_than_a_row_has_parameters_keep_their_registered_positions(tmp_path, small_model,
                                                                                              scans):
    truth, moved, observed = scans
    region = ~patch_mask(small_model.mean, 0.15, np.random.default_rng(1), n_patches=(1, 1))
    observed = observed.copy()
    observed[4:, region] = False  # seen by at most 4 scans: fewer than K + 1 = 5
    _write(tmp_path, small_model, moved[:24], observed[:24])
    messages = []
    model, report = build_model(tmp_path, method="ppca", n_components=RANK, say=messages.append, progress=False)
    kept = int(np.count_nonzero(learnable(observed[:24], RANK)[1]))
    assert kept >= region.sum() and report["vertices_kept_registered"] == kept
    assert messages == [f"{tmp_path}: {kept} vertices observed in fewer than 5 scans (at least 3, and K + 1 = 5 to "
                        "determine their rows) keep their registered positions"]
    # Their rows fitted from 4 scans missed unseen faces by 0.47 mm; from the registered positions, nothing.
    from d3dmm.core.similarity import aligned

    errors = [vertex_distance(model.instance(model.project_shape(aligned(s, model.mean))).reshape(-1),
                              aligned(s, model.mean).reshape(-1)) for s in truth[24:]]
    assert np.mean(errors) < 0.01
    assert min_observing_scans(2) == 3 and min_observing_scans(40) == 41


@pytest.mark.slow  # about 4 s: a render
def test_the_learnt_model_synthesises_a_sample(tmp_path, small_model, scans):
    from d3dmm.training.config import DataConfig
    from d3dmm.training.faces import IdentitySource
    from d3dmm.training.synth import make_sample

    _, moved, observed = scans
    _write(tmp_path, small_model, moved[:12], observed[:12])
    model, _ = build_model(tmp_path, method="ppca", n_components=RANK, say=lambda m: None, progress=False)
    save_model_npz(model, tmp_path / "learnt.npz")
    model = load_model(tmp_path / "learnt.npz")
    data = DataConfig(height=160, width=200, pixels_per_mm=1.0, defects="none")
    sample = make_sample(model, IdentitySource(model, 0, 0.3), data, 0)
    assert sample.vertices.shape == (model.n_vertices, 3)
    assert np.isfinite(sample.depth).mean() > 0.1  # the face is in the picture


def test_cli_learns_the_model_and_says_what_it_skipped(tmp_path, small_model, scans, capsys):
    _, moved, observed = scans
    observed = observed[:20].copy()
    observed[3] = False  # registration observed nothing of this scan
    _write(tmp_path / "reg", small_model, moved[:20], observed)
    out = tmp_path / "m.npz"
    code = main(["model", "--targets", str(tmp_path / "reg"), "--out", str(out), "--components", str(RANK),
                 "--method", "pca"])
    captured = capsys.readouterr()
    assert code == 0
    assert f"{tmp_path / 'reg' / 'targets' / '000003.npz'}: skipped: 0 observed vertices (at least 3 needed)" \
        in captured.err
    info = json.loads(captured.out)
    assert info["n_components"] == RANK and info["metadata"]["scans"] == 19 and info["metadata"]["skipped"] == 1
    learnt = load_model(out)
    assert compactness_of(learnt) > 0.99


def compactness_of(model):
    class View:  # the measure reads the PPCA attributes
        mean_ = model.mean.reshape(-1)
        explained_variance_ = model.variances
        noise_variance_ = model.metadata["noise_variance_mm2"]

    return compactness(View, RANK)


def test_bad_target_sets_are_refused_naming_the_file(tmp_path, small_model, scans):
    _, moved, observed = scans
    _write(tmp_path, small_model, moved[:8], observed[:8])
    with pytest.raises(ValueError) as info:
        build_model(tmp_path, n_components=10, say=lambda m: None, progress=False)
    assert str(info.value) == f"{tmp_path}: 8 usable scans; 10 components need at least 11 (lower --components)"
    bad = tmp_path / "targets" / "000002.npz"
    pose = WeakPerspectivePose.from_euler(1.0, 0.0, 0.0, 0.0)
    save_target(Target(moved[2][:-5], observed[2][:-5], np.zeros(3), pose, {}), bad)
    with pytest.raises(ValueError) as info:
        build_model(tmp_path, n_components=2, say=lambda m: None, progress=False)
    n = small_model.n_vertices
    assert str(info.value) == (f"{bad}: {n - 5} vertices; the template has {n} (targets registered with another "
                               "template?)")
    vertices = moved[2].copy()
    vertices[7] = np.nan
    save_target(Target(vertices, observed[2], np.zeros(3), pose, {}), bad)
    with pytest.raises(ValueError) as info:
        build_model(tmp_path, n_components=2, say=lambda m: None, progress=False)
    assert str(info.value) == f"{bad}: field 'vertices' has non-finite values"


def test_cli_options_of_learning_are_refused_without_targets(tmp_path, capsys):
    assert main(["model", "--data", str(tmp_path)]) == 2
    assert "d3dmm model: error: --data: only with --targets (the data set the targets were registered from)" \
        in capsys.readouterr().err
    assert main(["model", "--targets", str(tmp_path)]) == 2
    assert "d3dmm model: error: --targets: give --out MODEL.npz for the model learnt from the targets" \
        in capsys.readouterr().err
