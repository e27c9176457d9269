"""Registration's landmarks: the convention they follow, outline terms, curvature landmarks."""

import json

import numpy as np
import pytest

from d3dmm.io.sample import load_sample, save_sample
from d3dmm.registration.batch import register_dataset
from d3dmm.registration.config import RegistrationConfig
from d3dmm.registration.curvature import NoFaceError, find_landmarks
from d3dmm.registration.fit import fit_model
from d3dmm.registration.register import register
from d3dmm.training.config import Config
from d3dmm.training.synth import synthesize


@pytest.fixture(scope="module")
def annotated_set(tmp_path_factory, default_model):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = 4, 1, 3
    out = tmp_path_factory.mktemp("annotated")
    synthesize(c, out, model=default_model, progress=False)
    return out


def test_register_refuses_to_guess_the_convention(annotated_set, default_model):
    s = load_sample(sorted((annotated_set / "samples").glob("*.npz"))[0])
    assert s.landmark_convention == "annotated"
    with pytest.raises(ValueError, match=r"^convention: expected one of 'vertices', 'annotated' .*got None$"):
        register(default_model, s.points, s.landmarks, s.pixels_per_mm)


def test_an_older_sample_is_read_as_vertices_and_said_once(annotated_set, default_model, tmp_path, capsys):
    import shutil

    data = tmp_path / "old"
    shutil.copytree(annotated_set, data)
    manifest = json.loads((data / "manifest.json").read_text())
    del manifest["data"]["landmarks"]
    (data / "manifest.json").write_text(json.dumps(manifest))
    for path in sorted((data / "samples").glob("*.npz"))[:2]:
        s = load_sample(path)
        s.landmark_convention = None  # a file from before the field
        s.landmarks = s.landmarks_vertices
        save_sample(s, path)
    config = RegistrationConfig(stiffness=[2.0, 0.5], landmark_weight=[1.0, 0.0])
    summary = register_dataset(data, tmp_path / "targets", config=config, progress=False)
    err = capsys.readouterr().err
    assert err.count("samples that do not state theirs are read as 'vertices'") == 1
    assert summary["failed"] == 0 and summary["landmark_convention"] == "vertices"
    conventions = sorted(json.loads(np.load(p)["meta"].item())["landmark_convention"]
                         for p in (tmp_path / "targets" / "targets").glob("*.npz"))
    assert conventions == ["annotated", "annotated", "vertices", "vertices"]
    assert summary["worst_target_error_all_mm"] >= summary["mean_target_error_all_mm"] > 0
    assert summary["mean_target_error_all_p95_mm"] > summary["mean_target_error_all_mm"]


def test_an_outline_term_ignores_the_depth_and_the_along_outline_offset(default_model):
    m = default_model
    rng = np.random.default_rng(0)
    truth = m.instance(rng.normal(0, 1, 20) * m.std[:20])
    ids = np.arange(0, m.n_vertices, 7)
    normal = np.array([0.6, 0.8, 0.0])
    along = np.array([-0.8, 0.6, 0.0])
    targets = truth[ids].copy()
    # The outline points' targets slid along the outline and given a wrong depth.
    targets[:40] += 5.0 * along + np.array([0.0, 0.0, 30.0])
    normals = np.zeros_like(targets)
    normals[:40] = normal
    tangent = np.ones(len(ids))
    tangent[:40] = 0.0
    fit = fit_model(m, ids, targets, lam=1e-6, n_components=20, iterations=6, normals=normals,
                    tangent_weight=tangent, allow_scale=False)
    assert np.abs(fit.vertices(m) - truth).max() < 1e-3
    # Isotropic, the same targets pull the fit off.
    off = fit_model(m, ids, targets, lam=1e-6, n_components=20, iterations=6, allow_scale=False)
    assert np.abs(off.vertices(m) - truth).max() > 1.0


def test_curvature_landmarks_lie_near_the_true_vertices(annotated_set, default_model):
    tip, inner = [], []
    for path in sorted((annotated_set / "samples").glob("*.npz")):
        s = load_sample(path)
        found = find_landmarks(s.points, default_model)
        assert sorted(found.points) == [27, 30, 33, 39, 42]
        truth = s.vertices[default_model.landmark_ids]
        tip.append(np.linalg.norm(found.points[30] - truth[30]))
        inner += [np.linalg.norm(found.points[i] - truth[i]) for i in (39, 42)]
    assert np.median(tip) < 2.0
    assert np.median(inner) < 4.0


@pytest.mark.parametrize("shape", ["plane", "sphere", "blob"])
def test_a_scan_without_a_face_has_no_curvature_landmarks(default_model, shape):
    h, w, ppm = 240, 320, 1.8
    yy, xx = np.mgrid[:h, :w]
    x, y = xx / ppm, yy / ppm
    r2 = (x - w / 2 / ppm) ** 2 + (y - h / 2 / ppm) ** 2
    if shape == "plane":
        z = 600.0 + 0.2 * x
    elif shape == "sphere":
        z = 600.0 - np.sqrt(np.maximum(80.0**2 - r2, 0.0))
        z[r2 > 80.0**2] = np.nan
    else:  # a hand-sized blob: 40 mm across
        z = 600.0 - np.sqrt(np.maximum(20.0**2 - r2, 0.0))
        z[r2 > 20.0**2] = np.nan
    points = np.dstack([x, y, z])
    points[~np.isfinite(z)] = np.nan
    with pytest.raises(NoFaceError, match="^no face found on the scan: "):
        find_landmarks(points, default_model)


def test_a_faceless_scan_fails_alone_in_a_batch_naming_its_file(annotated_set, tmp_path):
    import shutil

    data = tmp_path / "d"
    shutil.copytree(annotated_set, data)
    bad = sorted((data / "samples").glob("*.npz"))[1]
    s = load_sample(bad)
    valid = np.isfinite(s.points[..., 2])
    s.points[..., 2] = np.where(valid, 600.0, np.nan)  # flattened: a plane where the face was
    save_sample(s, bad)
    config = RegistrationConfig(landmark_source="curvature", stiffness=[2.0, 0.5], landmark_weight=[1.0, 0.0])
    summary = register_dataset(data, tmp_path / "t", config=config, progress=False)
    assert summary["registered"] == 3 and summary["failed"] == 1
    assert summary["failures"][0]["error"].startswith(f"NoFaceError: {bad}: no face found on the scan: ")


def test_image_landmarks_that_disagree_with_the_scan_are_dropped(annotated_set, default_model):
    s = load_sample(sorted((annotated_set / "samples").glob("*.npz"))[0])
    lm = s.landmarks.copy()
    lm[[48, 54], 1] -= 35.0 * s.pixels_per_mm  # the mouth corners 35 mm up, on the cheeks
    config = RegistrationConfig(landmark_source="both", stiffness=[2.0, 0.5], landmark_weight=[1.0, 0.0])
    r = register(default_model, s.points, lm, s.pixels_per_mm, config, convention="annotated")
    assert r.landmarks_dropped == [48, 54]
    # Held to agree within 1 micrometre, no image landmark does.
    strict = RegistrationConfig(landmark_source="both", landmark_agreement_mm=1e-3)
    with pytest.raises(ValueError, match=r"^image and curvature landmarks disagree: every image landmark lies "
                                         r"farther than 0.001 mm from the template placed by the curvature landmarks "
                                         r"\(27, 30, 33, 39, 42\)$"):
        register(default_model, s.points, s.landmarks, s.pixels_per_mm, strict, convention="annotated")


def test_settings_that_reject_every_match_fail_the_scan_saying_so(annotated_set, default_model):
    s = load_sample(sorted((annotated_set / "samples").glob("*.npz"))[0])
    config = RegistrationConfig(border_px=100000, stiffness=[2.0], landmark_weight=[1.0])
    with pytest.raises(ValueError, match=r"^scan: 0 of the template's 5998 vertices have a scan match \(need 3\): "
                                         r"\[registration\] border_px = 100000, max_distance_mm = 10 or "
                                         r"max_normal_angle_deg = 45 rejects the rest$"):
        register(default_model, s.points, s.landmarks, s.pixels_per_mm, config, convention="annotated")


def test_the_initial_fits_follow_their_schedules():
    c = RegistrationConfig()
    steps = [c.initial_step(i) for i in range(c.initial_fits)]
    # Each schedule's entries share the six fits evenly, in order; components at most prior_components.
    assert [k for k, _, _ in steps] == [10, 10, 20, 40, 80, 120]
    assert [lam for _, lam, _ in steps] == [10.0, 10.0, 10.0, 10.0, 3.0, 3.0]
    assert [fade for _, _, fade in steps] == [1.0, 1.0, 0.7, 0.5, 0.5, 0.3]
    assert c.start_fade() == 0.3
    assert RegistrationConfig(prior_components=30).initial_step(5)[0] == 30
    assert RegistrationConfig(anneal_fit_landmarks=False).start_fade() == 1.0
    assert RegistrationConfig(initial_fits=0).start_fade() == 1.0
    for key, value, message in (("initial_components", [], "expected a non-empty list"),
                                ("initial_components", [10, 0], "expected positive integers"),
                                ("initial_lambda_mm2", [-1.0], "expected values >= 0"),
                                ("initial_landmark_fade", [1.5], r"expected values in \[0, 1\]")):
        with pytest.raises(ValueError, match=rf"^\[registration\] {key}: {message}"):
            RegistrationConfig(**{key: value}).validate("[registration]")


@pytest.mark.slow
def test_coarse_to_fine_initial_fits_place_annotated_scans_nearer_the_truth(annotated_set, default_model):
    # The annotations' errors decide less of where the template sits along the surface when the
    # initial fits start with a few components and let the annotations fade; the old start (two
    # fits with every component, the annotations at full weight) for comparison.
    old = RegistrationConfig(initial_fits=2, initial_components=[120], initial_lambda_mm2=[3.0],
                             initial_landmark_fade=[1.0])
    errors = {"default": [], "old": []}
    for path in sorted((annotated_set / "samples").glob("*.npz")):
        s = load_sample(path)
        for name, config in (("default", RegistrationConfig()), ("old", old)):
            r = register(default_model, s.points, s.landmarks, s.pixels_per_mm, config, convention="annotated")
            errors[name].append(np.linalg.norm(r.vertices - s.vertices, axis=1).mean())
    assert np.mean(errors["default"]) < 0.9 * np.mean(errors["old"])
