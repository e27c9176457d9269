import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from d3dmm.fit.canonical import landmark_box
from d3dmm.training.config import CascadeConfig, Config
from d3dmm.fit.fitter import Fitter
from d3dmm.fit.fitter_meta import BoxCorrection, CascadeStart, FitterMeta
import d3dmm
from d3dmm.io.sample import load_sample
from d3dmm.training.detector import disturb_box
from d3dmm.training.ridge import ridge_fit
from d3dmm.training.synth import synthesize
from d3dmm.training.train import load_training_set, train_fitter


def _data(root, small_model, identities, seed):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = identities, 2, seed
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    synthesize(c, root, model=small_model, progress=False)
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory, small_model):
    root = _data(tmp_path_factory.mktemp("fit") / "train", small_model, 30, 1)
    samples, targets = load_training_set(root, progress=False)
    config = CascadeConfig(stages=3, augmentations=3, detector_stages=3, detector_perturbations=3)
    fitter, report = train_fitter(small_model, samples, targets, config, progress=False)
    test = _data(tmp_path_factory.mktemp("fit") / "test", small_model, 6, 2)
    return fitter, report, test


def test_ridge_dual_equals_primal():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(20, 50)), rng.normal(size=(20, 3))
    w, b = ridge_fit(x, y, 0.5)
    xc, yc = x - x.mean(0), y - y.mean(0)
    primal = np.linalg.solve(xc.T @ xc + 0.5 * np.eye(50), xc.T @ yc)
    np.testing.assert_allclose(w, primal, atol=1e-10)
    x2 = rng.normal(size=(200, 10))
    w2, _ = ridge_fit(x2, x2 @ np.arange(10.0)[:, None], 1e-9)
    np.testing.assert_allclose(w2[:, 0], np.arange(10.0), atol=1e-6)


def test_every_stage_lowers_held_out_error_of_what_it_updates(trained):
    fitter, report, _ = trained
    errors = [np.array(e["held_out_per_parameter"]) for e in report["cascade_stage_errors"]]
    assert len(errors) >= 2, "the cascade kept no stage"
    for stage, before, after in zip(fitter.cascade.stages, errors, errors[1:]):
        updated = np.any(stage.w != 0, axis=0) | (stage.b != 0)
        assert updated.any()
        assert np.all(after[updated] < 0.99 * before[updated])
        np.testing.assert_allclose(after[~updated], before[~updated], rtol=1e-12)
    assert report["cascade_stage_errors"][1]["held_out"] <= 0.99 * report["cascade_stage_errors"][0]["held_out"]
    det = [e["held_out_px"] for e in report["detector_stage_errors"]]
    assert det[-1] < 0.7 * det[0]


def test_fit_improves_on_the_detector(trained):
    fitter, _, test = trained
    rng = np.random.default_rng(3)
    initial, final = [], []
    manifest = json.loads((test / "manifest.json").read_text())
    for entry in manifest["samples"]:
        s = load_sample(test / entry["file"])
        r = fitter.fit(s.image, box=disturb_box(landmark_box(s.landmarks), rng))
        initial.append(np.nanmean(np.linalg.norm(r.initial_landmarks - s.landmarks, axis=1)))
        final.append(np.nanmean(np.linalg.norm(r.landmarks - s.landmarks, axis=1)))
    assert np.mean(final) < np.mean(initial)


def test_save_load_round_trip(trained, tmp_path):
    fitter, report, test = trained
    fitter.save(tmp_path / "f.npz")
    again = d3dmm.Fitter.load(tmp_path / "f.npz")
    s = load_sample(test / "samples" / "000000.npz")
    box = landmark_box(s.landmarks)
    a, b = fitter.fit(s.image, box=box), again.fit(s.image, box=box)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-4)
    np.testing.assert_allclose(a.pose.full_vector, b.pose.full_vector, atol=1e-6)
    # The cascade's held-out error per parameter travels with it (ours+mff's prior reads it).
    kept = again.meta.held_out_rms()
    assert kept == fitter.meta.held_out_rms() == tuple(report["cascade_stage_errors"][-1]["held_out_rms"])
    assert len(kept) == again.cascade.n_shape + 6 and all(v > 0 for v in kept)
    with np.load(tmp_path / "f.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"]))
    meta["format_version"] = 99
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="fitter format version 99"):
        Fitter.load(tmp_path / "bad.npz")
    meta["format_version"], meta["cascade"]["features"]["kind"] = 3, "sift"
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "kind.npz", **arrays)
    with pytest.raises(ValueError, match=r"kind\.npz: meta field 'cascade.features': unknown feature kind 'sift' "
                                         r"\(known: hog, patches\)"):
        Fitter.load(tmp_path / "kind.npz")
    meta["cascade"]["features"]["kind"] = "hog"
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["cascade/stage0/w"] = arrays["cascade/stage0/w"][:-1]
    np.savez(tmp_path / "shape.npz", **arrays)
    with pytest.raises(ValueError, match=r"shape\.npz: field 'cascade/stage0/w' has shape \(\d+, \d+\), expected"):
        Fitter.load(tmp_path / "shape.npz")


def test_result_outputs(trained):
    fitter, _, test = trained
    s = load_sample(test / "samples" / "000001.npz")
    r = fitter.fit(s.image, box=landmark_box(s.landmarks))
    depth = r.depth_image(s.image.shape[:2])
    assert np.isfinite(depth).sum() > 1000
    assert r.mesh().vertices.shape == (fitter.model.n_vertices, 3)
    h, w = s.image.shape[:2]
    picture = r.overlay(s.image)
    assert picture.shape == (h, w + h, 3) and r.overlay(s.image, frontal=False).shape == (h, w, 3)
    # The mesh is blended over the face: the pixels under it changed, the corners did not.
    face = r.depth_image((h, w))
    changed = np.any(picture[:, :w] != s.image, axis=2)
    assert changed[np.isfinite(face)].mean() > 0.9 and not changed[:5, :5].any()
    assert len(r.history) == len(fitter.cascade.stages) + 1
    # Grey and float images are converted, not refused.
    grey = s.image.mean(axis=2) / 255.0
    assert np.isfinite(fitter.fit(grey, box=landmark_box(s.landmarks)).alpha).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"image": np.zeros((0, 0), np.uint8)}, r"too small \(0x0 px\)"),
        ({"image": np.zeros((20, 20, 2), np.uint8)}, "image: expected"),
        ({"image": np.zeros((4, 4), np.uint8)}, "too small"),
        ({"box": (1000, 1000, 1200, 1200)}, "lies outside"),
        ({"box": (10, 10, 5, 50)}, "x1 > x0"),
        ({"landmarks": np.zeros((5, 2))}, r"expected shape \(68, 2\)"),
        ({"landmarks": np.full((68, 2), np.nan)}, "0 usable"),
        ({"image": np.full((50, 50), 2.0)}, r"values in \[0, 1\]"),
        ({"image": np.zeros((240, 320, 4), np.uint8)},
         r"image: expected \(H, W\) grey or \(H, W, 3\) RGB \(drop the alpha channel\), got shape \(240, 320, 4\)"),
        ({"image": np.zeros((240, 320, 3), np.uint8)}, r"box: the image is blank inside .* \(one grey level\): no face to fit"),
        ({"box": (100, 100, 100.5, 100.5)}, r"box: \(100.0, 100.0, 100.5, 100.5\) is not face-sized: expected sides of "
                                             r"16 px to 2 times the 320x240 image's larger side"),
        ({"box": (0, 0, 1e9, 1e9)}, "is not face-sized"),
    ],
)
def test_bad_fit_input(trained, kwargs, message):
    fitter, _, test = trained
    s = load_sample(test / "samples" / "000000.npz")
    args = {"image": s.image, "box": landmark_box(s.landmarks)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        fitter.fit(args.pop("image"), **args)


def test_fit_stage_matches_ridge_on_all_training_rows():
    from d3dmm.training.ridge import fit_stage

    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(60, 200)), rng.normal(size=(60, 2))
    train = np.arange(60) < 45
    w, b, lam, errors = fit_stage(x, y, train, ~train, [0.1, 10.0], np.ones(2))
    w_ref, b_ref = ridge_fit(x[train], y[train], lam)
    np.testing.assert_allclose(w, w_ref, atol=1e-4)  # float32 Gram matrix
    np.testing.assert_allclose(b, b_ref, atol=1e-4)
    assert len(errors) == 2 and lam == [0.1, 10.0][int(np.argmin(errors))]


@pytest.mark.parametrize("n, d", [(160, 200), (300, 20)])  # the dual and the primal case
def test_fit_stage_chooses_lambda_per_target(n, d):
    # Column 0 is a clean linear signal (small lambda wins); column 1 is pure noise,
    # which only a large lambda keeps from being fitted.
    from d3dmm.training.ridge import fit_stage

    rng = np.random.default_rng(5)
    x = rng.normal(size=(n, d))
    y = np.column_stack([x[:, :5] @ rng.normal(size=5), rng.normal(size=n)])
    train = np.arange(n) < int(0.75 * n)
    lambdas = [0.1, 1e4]
    w, b, lam, _ = fit_stage(x, y, train, ~train, lambdas, np.ones(2), per_target=True)
    np.testing.assert_array_equal(lam, [0.1, 1e4])
    for col in range(2):
        w_ref, b_ref = ridge_fit(x[train], y[train][:, [col]], lam[col])
        np.testing.assert_allclose(w[:, col], w_ref[:, 0], atol=1e-4)
        np.testing.assert_allclose(b[col], b_ref[0], atol=1e-4)


def test_default_fitter_is_built_once_and_cached(tmp_path, monkeypatch):
    import d3dmm.training.default_fitter as df

    monkeypatch.setenv("D3DMM_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(df, "IDENTITIES", 6)
    first = df.default_fitter(progress=False)
    path = df.default_fitter_path()
    assert path.is_file() and path.parent == tmp_path / "fitters"
    stamp = path.stat().st_mtime_ns
    again = df.default_fitter(progress=False)
    assert path.stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(first.cascade.stages[0].w, again.cascade.stages[0].w)
    assert again.meta.default_fitter.targets == "synthetic ground truth"
    # The annotation world (issue 22): the contour-aware start with the recipe's noise.
    assert again.meta.start == CascadeStart("landmark_contour_fit", df.CASCADE.start_sigma_mm) and again.meta.lambdas == {}
    assert again.cascade.n_shape == df.CASCADE.shape_components == 40


def test_patch_cells_are_mean_grey_levels():
    from d3dmm.fit.hog import PatchImage

    gray = np.random.default_rng(4).random((60, 70)).astype(np.float32)
    cells = PatchImage(gray).cells(np.array([[30.2, 25.2]]), 6, 4)[0, ..., 0]
    # The 4 x 4 cells of 6 px round (30.2, 25.2): columns 19-42, rows 14-37.
    expected = gray[14:38, 19:43].reshape(4, 6, 4, 6).mean(axis=(1, 3))
    np.testing.assert_allclose(cells, expected, atol=1e-5)
    d = PatchImage(gray).descriptors(np.array([[30.0, 25.0]]))
    assert d.shape == (1, 16) and abs(d.mean()) < 1e-6 and abs(np.linalg.norm(d) - 1) < 1e-6


def test_patches_and_the_fixed_updater_train_save_and_load(trained, small_model, tmp_path):
    _, _, test = trained
    samples, targets = load_training_set(_data(tmp_path / "train", small_model, 16, 5), progress=False)
    config = CascadeConfig(stages=3, augmentations=3, detector_stages=2, detector_perturbations=2,
                           features="patches", updater="fixed", min_improvement=-1e6)  # never stop: 3 stages
    fixed, report = train_fitter(small_model, samples, targets, config, progress=False)
    c = fixed.cascade
    assert c.features.kind == "patches" and len(c.stages) == 3
    # One regressor, applied at every stage.
    assert all(np.array_equal(stage.w, c.stages[0].w) for stage in c.stages)
    n = len(c.landmarks)
    assert c.stages[0].w.shape[0] == n * 16 + 2 * n  # 4 x 4 mean grey levels and the landmark residual
    fixed.save(tmp_path / "f.npz")
    again = Fitter.load(tmp_path / "f.npz")
    assert again.cascade.features == c.features
    s = load_sample(sorted((test / "samples").glob("*.npz"))[0])
    a, b = fixed.fit(s.image, landmarks=s.landmarks), again.fit(s.image, landmarks=s.landmarks)
    np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-6)
    errors = [e["held_out"] for e in report["cascade_stage_errors"]]
    assert errors[1] < errors[0]  # the first application helps held-out faces


def test_a_column_keeps_the_common_lambda_unless_its_own_is_clearly_better():
    from d3dmm.training.ridge import choose_lambdas

    # Held-out errors of 3 lambdas (rows) for 3 columns; the common lambda (lowest mean) is 10.
    errors = np.array([[1.050, 0.995, 0.90],
                       [0.950, 1.000, 0.95],
                       [0.990, 1.100, 1.10]])
    lambdas = [1.0, 10.0, 100.0]
    np.testing.assert_array_equal(choose_lambdas(errors, lambdas), [10.0, 10.0, 10.0])
    np.testing.assert_array_equal(choose_lambdas(errors, lambdas, per_target=True), [10.0, 1.0, 1.0])
    # Column 1's own lambda is 0.5% better, column 2's 5%: only column 2 repays a factorisation.
    np.testing.assert_array_equal(choose_lambdas(errors, lambdas, per_target=True, tolerance=0.01), [10.0, 10.0, 1.0])


def test_canonical_parameters_map_back_to_the_image():
    from d3dmm.fit.cascade import Cascade, to_canonical_pose
    from d3dmm.core.pose import WeakPerspectivePose

    cascade = Cascade(3, np.arange(68))
    pose = WeakPerspectivePose.from_euler(1.7, yaw=20, pitch=-5, roll=8, tx=300, ty=210)
    frame = cascade.frame(pose)
    canonical = np.concatenate([[0.5, -1.0, 2.0], to_canonical_pose(pose, frame).vector])
    alpha_std, poses = cascade.to_image(np.stack([canonical, canonical]), frame)
    np.testing.assert_allclose(alpha_std, [[0.5, -1.0, 2.0]] * 2)
    np.testing.assert_allclose(poses, [pose.full_vector] * 2, atol=1e-12)


class _TwoFaces:
    """A face detector that reports two boxes round the true face, the second one worse."""

    name = "two"

    def __init__(self, box):
        self.box = box

    def detect(self, image):
        from d3dmm.fit.face_detector import Face

        x0, y0, x1, y1 = self.box
        return [Face((x0 + 2, y0 + 2, x1 + 2, y1 + 2), 0.5), Face(self.box, 0.9)][::-1]


def test_every_face_found_is_fitted_in_score_order(trained, tmp_path, capsys):
    import cv2

    from d3dmm.cli.main import EXIT_NO_FACE, main
    from d3dmm.fit.fitter import NoFaceError
    from d3dmm.io.pts import read_pts

    fitter, _, test = trained
    fitter = Fitter(fitter.model, fitter.detector, fitter.cascade, fitter.meta)  # not the shared one's detector
    s = load_sample(test / "samples" / "000000.npz")
    fitter.face_detector = _TwoFaces(landmark_box(s.landmarks))
    faces = fitter.fit_faces(s.image)
    assert [f.score for f, _ in faces] == [0.9, 0.5]
    np.testing.assert_allclose(fitter.fit(s.image).alpha, faces[0][1].alpha)
    assert len(fitter.fit_faces(s.image, max_faces=1)) == 1

    class NoFaces:
        name = "none"

        def detect(self, image):
            return []

    fitter.face_detector = NoFaces()
    with pytest.raises(NoFaceError, match="no face found"):
        fitter.fit(s.image)
    # The command line: a photo with no face exits with its own code, the others are fitted.
    fitter.save(tmp_path / "f.npz")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((200, 240, 3), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "render.png"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    code = main(["fit", str(tmp_path / "blank.png"), str(test / "samples" / "000001.npz"), "--fitter",
                 str(tmp_path / "f.npz"), "--face-detector", "haar", "--out", str(tmp_path / "out")])
    assert code == EXIT_NO_FACE == 3
    assert "blank.png: no face found (face detector haar)" in capsys.readouterr().err
    assert (tmp_path / "out" / "000001.json").is_file() and not (tmp_path / "out" / "blank.json").exists()
    record = json.loads((tmp_path / "out" / "000001.json").read_text())
    assert record["landmarker"] == "ours" and read_pts(tmp_path / "out" / "000001_detected.pts").shape == (68, 2)
    with pytest.raises(SystemExit) as info:
        main(["fit", str(tmp_path / "render.png"), "--fitter", str(tmp_path / "f.npz"), "--face", "-1",
              "--out", str(tmp_path / "out")])
    assert info.value.code == 2 and "argument --face: expected at least 0, got -1" in capsys.readouterr().err


def test_dlib_detector_and_landmarker_on_a_photo():
    pytest.importorskip("dlib")
    pytest.importorskip("face_recognition_models")
    from skimage import data

    from d3dmm.fit.face_detector import DlibFaceDetector
    from d3dmm.fit.landmarker import DlibLandmarker

    photo = data.astronaut()  # a portrait shipped with scikit-image
    faces = DlibFaceDetector().detect(photo)
    assert faces and faces[0].score > 1.0
    x0, y0, x1, y1 = faces[0].box
    assert 150 < (x0 + x1) / 2 < 300 and 60 < (y0 + y1) / 2 < 200  # her face, not the flag or the suit
    points = DlibLandmarker().detect(photo, faces[0].box)
    assert points.shape == (68, 2)
    eyes = points[36:48].mean(axis=0)
    assert x0 < eyes[0] < x1 and y0 < eyes[1] < (y0 + y1) / 2 + 10
    assert DlibFaceDetector().detect(data.chelsea()) == []  # a cat


def test_box_corrections_are_learned_on_renders_and_applied(trained, monkeypatch):
    import d3dmm.fit.face_detector as fd
    import d3dmm.training.box_correction as bc
    from d3dmm.fit.face_detector import Face, corrected_box
    from d3dmm.training.train import TrainingImage

    class HighBoxes:
        """A face detector whose box is 1.25 times the landmark box, its centre 20% higher."""

        name = "high"

        def __init__(self):
            self.truth = {}

        def detect(self, image):
            x0, y0, x1, y1 = self.truth[id(image)]
            w, h = x1 - x0, y1 - y0
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2 - 0.2 * 1.25 * h
            return [Face((cx - 0.625 * w, cy - 0.625 * h, cx + 0.625 * w, cy + 0.625 * h), 1.0)]

    detector = HighBoxes()
    monkeypatch.setattr(fd, "FACE_DETECTORS", {"high": lambda: detector})
    monkeypatch.setattr(bc, "FACE_DETECTORS", fd.FACE_DETECTORS)
    fitter, _, test = trained
    samples = [TrainingImage(s.image, s.landmarks, s.identity)
               for s in (load_sample(p) for p in sorted((test / "samples").glob("*.npz")))]
    for s in samples:
        detector.truth[id(s.image)] = landmark_box(s.landmarks)
    learned = bc.learn_box_corrections(samples)["high"]
    assert learned["matched"] == len(samples)
    np.testing.assert_allclose(learned["shift"], [0.0, 0.2], atol=1e-9)
    np.testing.assert_allclose(learned["scale"], [0.8, 0.8], atol=1e-9)
    s = samples[0]
    np.testing.assert_allclose(corrected_box(detector.detect(s.image)[0].box, learned), landmark_box(s.landmarks),
                               atol=1e-6)
    # The fitter applies it for its own landmark detector.
    own = Fitter(fitter.model, fitter.detector, fitter.cascade,
                 FitterMeta(box_corrections={"high": BoxCorrection.from_dict(learned)}), face_detector=detector)
    np.testing.assert_allclose(own.fit_faces(s.image)[0][1].alpha, own.fit(s.image, box=landmark_box(s.landmarks)).alpha)


def test_cascade_starts_from_the_landmark_fit_it_was_trained_with(trained, tmp_path):
    from d3dmm.core.contour import contour_candidates
    from d3dmm.fit.landmark_fit import POSE_ITERATIONS, START_ITERATIONS, cascade_start, landmark_linear_fit, mean_shape_fit

    fitter, _, test = trained
    assert fitter.start == CascadeStart("landmark_contour_fit", 6.0)
    s = load_sample(test / "samples" / "000000.npz")
    r = fitter.fit(s.image, landmarks=s.landmarks)
    k = fitter.cascade.n_shape
    _, pose0 = mean_shape_fit(fitter.model, s.landmarks, POSE_ITERATIONS)
    lam = (6.0 * np.exp(pose0.log_scale)) ** 2
    alpha, pose = landmark_linear_fit(fitter.model, s.landmarks, lam=lam, n_components=k, pose=pose0,
                                      contour=contour_candidates(fitter.model), iterations=START_ITERATIONS)
    # The history's first entry is the start (alpha in mm, the cascade's k components).
    np.testing.assert_allclose(r.history_alpha[0, :k], alpha[:k], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(r.history_pose[0][:6], pose.vector, rtol=1e-5, atol=1e-4)
    assert np.abs(alpha[:k]).max() > 0.1
    # A fitter without a start of its own starts from the mean shape.
    bare = Fitter(fitter.model, fitter.detector, fitter.cascade, replace(fitter.meta, start=CascadeStart()))
    bare.save(tmp_path / "bare.npz")
    bare = Fitter.load(tmp_path / "bare.npz")
    assert bare.start.kind == "mean_shape"
    np.testing.assert_array_equal(bare.fit(s.image, landmarks=s.landmarks).history_alpha[0], 0.0)
    with pytest.raises(ValueError, match="cascade start: expected one of landmark_fit, landmark_contour_fit, mean_shape, got 'middle'"):
        cascade_start(fitter.model, s.landmarks, k, "middle")


def test_the_start_is_checked_in_the_config():
    with pytest.raises(ValueError, match=r"\[cascade\] start: expected one of landmark_fit, landmark_contour_fit, mean_shape, got 'box'"):
        CascadeConfig(start="box").validate("[cascade]")
    with pytest.raises(ValueError, match=r"\[cascade\] start_sigma_mm: expected a value > 0, got nan"):
        CascadeConfig(start_sigma_mm=float("nan")).validate("[cascade]")


def test_a_batch_names_its_outputs_uniquely_and_keeps_earlier_runs(trained, tmp_path, capsys):
    from d3dmm.cli.main import EXIT_FAILED, main
    from d3dmm.io.fileio import output_stems

    fitter, _, test = trained
    fitter.save(tmp_path / "f.npz")
    for folder, sample in (("x", "000000.npz"), ("y", "000001.npz")):
        (tmp_path / folder).mkdir()
        shutil.copy(test / "samples" / sample, tmp_path / folder / "000000.npz")
    x, y = str(tmp_path / "x" / "000000.npz"), str(tmp_path / "y" / "000000.npz")
    out = tmp_path / "out"
    assert main(["fit", x, y, x, "--fitter", str(tmp_path / "f.npz"), "--out", str(out)]) == 0
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.json") if "depth" not in p.name) == \
        ["x/000000.json", "y/000000.json"]
    assert json.loads((out / "y" / "000000.json").read_text())["image_path"] == y
    # A rerun of the same job replaces its outputs; another input under an earlier output's name is refused.
    assert main(["fit", x, "--fitter", str(tmp_path / "f.npz"), "--out", str(tmp_path / "one")]) == 0
    assert main(["fit", x, "--fitter", str(tmp_path / "f.npz"), "--out", str(tmp_path / "one")]) == 0
    capsys.readouterr()
    assert main(["fit", y, "--fitter", str(tmp_path / "f.npz"), "--out", str(tmp_path / "one")]) == EXIT_FAILED
    assert (f"{tmp_path / 'one' / '000000.json'}: the output of {x} from an earlier run; use another --out"
            in capsys.readouterr().err)
    assert json.loads((tmp_path / "one" / "000000.json").read_text())["image_path"] == x
    assert [p.as_posix() for p in output_stems(["p/a.jpg", "p/a.png", "q/b.jpg"])] == ["p/a_jpg", "p/a_png", "b"]


def _meta_of(path):
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return arrays, json.loads(str(arrays["meta"]))


def test_the_typed_metadata_round_trips_and_version_2_files_still_load(trained, tmp_path):
    from d3dmm.fit.fitter_meta import DefaultFitterRecipe

    fitter, report, test = trained
    meta = replace(fitter.meta, box_corrections={"haar": BoxCorrection((0.0, 0.2), (0.8, 0.8), (0.01,) * 4, 40, 50)},
                   lambdas={"landmark": 64.0, "landmark_contour": 1024.0},
                   default_fitter=DefaultFitterRecipe(6, 2, 0, "synthetic ground truth"))
    Fitter(fitter.model, fitter.detector, fitter.cascade, meta).save(tmp_path / "f.npz")
    again = Fitter.load(tmp_path / "f.npz")
    assert again.meta == meta
    assert again.meta.training.cascade_stage_errors[-1].held_out_rms == \
        tuple(report["cascade_stage_errors"][-1]["held_out_rms"])
    assert again.meta.config["start"] == "landmark_contour_fit" and again.start == CascadeStart("landmark_contour_fit", 6.0)
    # A version 2 file (the same meta without lambdas; start and the rest optional) loads with the defaults.
    arrays, raw = _meta_of(tmp_path / "f.npz")
    raw["format_version"] = 2
    for key in ("lambdas", "start", "default_fitter"):
        del raw[key]
    arrays["meta"] = np.array(json.dumps(raw))
    np.savez(tmp_path / "v2.npz", **arrays)
    old = Fitter.load(tmp_path / "v2.npz")
    assert old.meta == replace(meta, lambdas={}, start=CascadeStart(), default_fitter=None)
    assert old.start.kind == "mean_shape"
    s = load_sample(test / "samples" / "000000.npz")
    np.testing.assert_array_equal(old.fit(s.image, landmarks=s.landmarks).history_alpha[0], 0.0)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["start"].update(kind="middle"),
     "meta field 'start.kind': expected one of landmark_fit, landmark_contour_fit, mean_shape, got 'middle'"),
    (lambda m: m["start"].update(sigma_mm=0),
     "meta field 'start.sigma_mm': expected a value > 0 for the start 'landmark_contour_fit', got 0.0"),
    (lambda m: m["lambdas"].update(landmark=-1),
     "meta field 'lambdas.landmark': expected a number > 0, got -1.0"),
    (lambda m: m["training"]["cascade_stage_errors"][1].update(held_out_rms="small"),
     "meta field 'training.cascade_stage_errors[1].held_out_rms': expected a list, got 'small'"),
    (lambda m: m["box_corrections"]["haar"].update(scale=[1.0]),
     "meta field 'box_corrections.haar.scale': expected 2 numbers, got 1"),
    (lambda m: m.pop("lambdas"), "meta field 'lambdas': missing"),
    (lambda m: m.update(landmark_lambda=64.0), "meta field 'landmark_lambda': unknown field"),
    (lambda m: m["detector"].update(size="96"), "meta field 'detector.size': expected an integer >= 8, got '96'"),
])
def test_a_fitter_file_whose_metadata_does_not_parse_is_refused_naming_the_field(trained, tmp_path, edit, message):
    fitter, _, _ = trained
    meta = replace(fitter.meta, box_corrections={"haar": BoxCorrection((0.0, 0.2), (0.8, 0.8), (0.01,) * 4, 40, 50)},
                   lambdas={"landmark": 64.0})
    Fitter(fitter.model, fitter.detector, fitter.cascade, meta).save(tmp_path / "f.npz")
    arrays, raw = _meta_of(tmp_path / "f.npz")
    edit(raw)
    arrays["meta"] = np.array(json.dumps(raw))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError) as info:
        Fitter.load(tmp_path / "bad.npz")
    assert str(info.value) == f"{tmp_path / 'bad.npz'}: {message}"


def test_fit_from_landmarks_and_from_box_are_fit_with_either(trained):
    fitter, _, test = trained
    s = load_sample(test / "samples" / "000001.npz")
    box = landmark_box(s.landmarks)
    a, b = fitter.fit_from_landmarks(s.image, s.landmarks), fitter.fit(s.image, landmarks=s.landmarks)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_array_equal(a.pose.full_vector, b.pose.full_vector)
    c, d = fitter.fit_from_box(s.image, box), fitter.fit(s.image, box=box)
    np.testing.assert_array_equal(c.alpha, d.alpha)
    np.testing.assert_array_equal(c.initial_landmarks, d.initial_landmarks)
    assert not np.array_equal(a.alpha, c.alpha)  # two starts: the true landmarks, the detector's
