"""A model as real ones come: 50 of the 68 landmarks (no jaw contour but the chin, no inner
mouth corners), no albedo part, a face region reaching where no frontal scan sees."""

import json

import numpy as np
import pytest

from d3dmm.cli.main import main
from d3dmm.core.landmarks import JAW, MIN_LANDMARKS
from d3dmm.core.model import MorphableModel
from d3dmm.io.model_io import model_fingerprint, save_model_npz
from d3dmm.io.models import load_model
from d3dmm.io.pts import read_pts
from test_crossval import CONFIG

# As the public Surrey and Basel mappings leave out: the jaw contour but the chin, and the
# inner mouth corners.
UNDEFINED = [i for i in JAW if i != 8] + [60, 64]



def _real_like(model):
    ids = model.landmark_ids.copy()
    ids[UNDEFINED] = -1
    return MorphableModel(model.mean, model.basis, model.variances, model.triangles, ids, metadata={"source": "test"})


@pytest.fixture(scope="module")
def real_model_path(small_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "real.npz"
    save_model_npz(_real_like(small_model), path)
    return path


def test_the_model_has_50_landmarks_and_no_albedo(real_model_path):
    m = load_model(real_model_path)
    assert len(m.defined_landmarks) == 50 and m.albedo_mean is None


@pytest.mark.slow  # end to end; `make test-all`
def test_whole_pipeline_on_a_50_landmark_model_without_albedo(real_model_path, tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text(CONFIG.replace("[model]\n", f'[model]\npath = "{real_model_path}"\n'))
    cv = tmp_path / "cv"
    assert main(["crossval", "--config", str(config), "--out", str(cv)]) == 0
    results = json.loads((cv / "results.json").read_text())
    assert results["n_samples"] == 18
    s = results["summary"]
    for m in ("ours", "landmark", "mean_shape", "targets"):
        assert np.isfinite(s[m]["face"]) and np.isfinite(s[m]["facial_component"]), m
    assert s["targets"]["face"] < 0.5 * s["landmark"]["face"]
    assert (cv / "samples.png").read_bytes()[:4] == b"\x89PNG"
    # The registration summary: the targets' distance to the truth, everywhere and on the face.
    reg = results["registration"]
    # (Annotated landmarks: their systematic offsets move the registration, 1.5 mm with exact ones.)
    assert 0 < reg["mean_target_error_face_mm"] <= reg["mean_target_error_all_mm"] < 5.0
    capsys.readouterr()
    # Train, fit and evaluate from the same data set and targets.
    fitter = tmp_path / "f.npz"
    assert main(["train", "--config", str(config), "--data", str(cv / "data"), "--targets", str(cv / "targets"),
                 "--out", str(fitter)]) == 0
    samples = sorted((cv / "data" / "samples").glob("*.npz"))[:2]
    assert main(["fit", *map(str, samples), "--fitter", str(fitter), "--out", str(tmp_path / "fits")]) == 0
    pts = read_pts(tmp_path / "fits" / "000000.pts", allow_nan=True)
    assert pts.shape == (68, 2) and np.isnan(pts[UNDEFINED]).all() and np.isfinite(np.delete(pts, UNDEFINED, 0)).all()
    fit = json.loads((tmp_path / "fits" / "000000.json").read_text())
    assert len(fit["alpha_mm"]) == load_model(real_model_path).n_components
    assert main(["evaluate", "--config", str(config), "--fitter", str(fitter), "--data", str(cv / "data"),
                 "--targets", str(cv / "targets"), "--out", str(tmp_path / "eval")]) == 0
    scored = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert scored["n_samples"] == 18 and not scored["failures"]


def test_fewer_landmarks_than_the_minimum_are_refused(small_model):
    ids = np.full(68, -1)
    ids[[36, 45, 30, 48, 54]] = small_model.landmark_ids[[36, 45, 30, 48, 54]]
    with pytest.raises(ValueError, match=f"5 landmarks defined; d3dmm needs at least {MIN_LANDMARKS}"):
        MorphableModel(small_model.mean, small_model.basis, small_model.variances, small_model.triangles, ids)


def _with_back(model):
    """The model plus a sheet behind the face, facing away from the camera (a head's back)."""
    n = model.n_vertices
    back = model.mean + [0.0, 0.0, 80.0]
    mean = np.concatenate([model.mean, back])
    basis = np.zeros((6 * n, model.n_components))
    basis[: 3 * n] = model.basis
    triangles = np.concatenate([model.triangles, model.triangles[:, ::-1] + n])
    return MorphableModel(mean, basis, model.variances, triangles, model.landmark_ids)


def test_the_face_region_is_what_a_frontal_scan_sees(small_model):
    # The built-in mesh is a face only: all of it is the face.
    assert small_model.regions["face"].all()
    m = _with_back(small_model)
    n = small_model.n_vertices
    face = m.regions["face"]
    assert not face[n:].any()  # the back is never the face
    assert face[:n].mean() > 0.99
    # Without the jaw contour the landmarks' hull, widened, still takes in most of the face.
    assert _real_like(small_model).regions["face"].mean() > 0.9


@pytest.mark.slow  # end to end; `make test-all`
def test_register_and_train_take_a_bfm_file_with_a_mapping(small_model, tmp_path, capsys):
    h5py = pytest.importorskip("h5py")
    real = _real_like(small_model)
    signs = np.tile([1.0, -1.0, -1.0], real.n_vertices)
    with h5py.File(tmp_path / "bfm.h5", "w") as f:
        f["shape/model/mean"] = real.mean.reshape(-1) * signs
        f["shape/model/pcaBasis"] = real.basis * signs[:, None]
        f["shape/model/pcaVariance"] = real.variances
        f["shape/representer/cells"] = real.triangles.T
    mapping = tmp_path / "ibug_to_bfm.toml"
    mapping.write_text("[landmark_mappings]\n" + "".join(f'"{i + 1}" = {v}\n' for i, v in enumerate(real.landmark_ids)
                                                          if v >= 0))
    config = tmp_path / "c.toml"
    config.write_text(f'[model]\npath = "{tmp_path / "bfm.h5"}"\nlandmarks = "{mapping}"\n'
                      "[data]\nheight = 240\nwidth = 320\npixels_per_mm = 0.9\n"
                      "[registration]\nstiffness = [2.0, 0.5]\nlandmark_weight = [1.0, 0.0]\n"
                      "[cascade]\nstages = 1\naugmentations = 1\ndetector_stages = 1\ndetector_perturbations = 1\nmin_samples = 6\n")
    ds = tmp_path / "ds"
    assert main(["synth", "--config", str(config), "--out", str(ds), "--identities", "6",
                 "--samples-per-identity", "1"]) == 0
    # [model] from the config, or the same file and mapping on the command line.
    assert main(["register", "--config", str(config), "--data", str(ds), "--out", str(tmp_path / "t")]) == 0
    settings = json.loads((tmp_path / "t" / "settings.json").read_text())
    assert settings["model"] == model_fingerprint(load_model(ds / "model.npz"))
    assert main(["register", "--data", str(ds), "--out", str(tmp_path / "t2"), "--model", str(tmp_path / "bfm.h5"),
                 "--landmarks", str(mapping)]) == 0
    assert main(["train", "--data", str(ds), "--targets", str(tmp_path / "t2"), "--out", str(tmp_path / "f.npz"),
                 "--model", str(tmp_path / "bfm.h5"), "--landmarks", str(mapping), "--config", str(config)]) == 0
    capsys.readouterr()
    assert main(["register", "--data", str(ds), "--out", str(tmp_path / "t3"), "--model", str(tmp_path / "bfm.h5")]) == 2
    assert "needs a landmark mapping file" in capsys.readouterr().err


def test_a_model_file_in_metres_is_refused(small_model, tmp_path):
    m = small_model
    metres = MorphableModel(m.mean / 1000, m.basis, m.variances / 1e6, m.triangles, m.landmark_ids)
    save_model_npz(metres, tmp_path / "metres.npz")
    with pytest.raises(ValueError, match=r"metres.npz: the mean shape is 0.1\d+ units wide .* \(wrong units\?\)"):
        load_model(tmp_path / "metres.npz")
