import json

import numpy as np
import pytest

from d3dmm.io.model_io import load_model_npz
from d3dmm.training.config import load_config
from d3dmm.training.model_loop import closed_loop

CONFIG = """
[model]
identities = 20
spacing_mm = 3.0
[data]
identities = 6
samples_per_identity = 2
height = 240
width = 320
pixels_per_mm = 0.9
[cascade]
stages = 2
augmentations = 2
detector_stages = 2
detector_perturbations = 2
min_identities = 2
min_samples = 2
[evaluation]
folds = 3
lambda_samples = 4
slow_subset = 2
"""


@pytest.mark.slow  # two small cross-validations; `make test-all`
def test_closed_loop_learns_a_model_and_cross_validates_with_both(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(CONFIG)
    config = load_config(path)
    out = tmp_path / "loop"
    # bppca: from 10 registered scans maximum likelihood (ppca) is degenerate (its first component's
    # standard deviation reached 2400 against the template's 120; the full mode learns from 400).
    result = closed_loop(config, out, scans=10, components=4, method="bppca", progress=False)
    learnt = load_model_npz(out / "learnt.npz")
    assert learnt.n_components == result["learnt_model"]["components"] == 4
    assert result["learnt_model"]["scans"] == 10 and result["learnt_model"]["method"] == "bppca"
    # The learnt model is the template's mesh with a shape space of its own, of the template's size.
    template = load_model_npz(out / "scans" / "model.npz")
    np.testing.assert_array_equal(learnt.triangles, template.triangles)
    assert not np.allclose(learnt.basis[:, 0], template.basis[:, 0])
    assert np.linalg.norm(learnt.mean - template.mean, axis=1).mean() < 3.0
    assert 0.5 < learnt.std[0] / template.std[0] < 2.0
    for name in ("template", "learnt"):
        summary = json.loads((out / f"cv_{name}" / "summary.json").read_text())
        assert result[name]["targets_face_mm"] == summary["targets"]["face"]
        assert result[name]["ours_over_landmark_face"] == summary["ours"]["ratio_to_landmark"]["face"]
        assert 0 < result[name]["targets_face_mm"] < result[name]["landmark_face_mm"]
    # The learnt run synthesised from the learnt model: the same identities, other faces.
    a = load_model_npz(out / "cv_learnt" / "data" / "model.npz")
    assert a.n_components == 4
    # A rerun resumes: nothing is redone, the same numbers come back.
    stamp = (out / "learnt.npz").stat().st_mtime_ns
    assert closed_loop(config, out, scans=10, components=4, method="bppca", progress=False) == result
    assert (out / "learnt.npz").stat().st_mtime_ns == stamp
