"""Real photographs as a user meets them (issue 22): small faces, no faces, the files written,
the pictures, the output plan of a batch, and Python agreeing with the command line."""

import json

import numpy as np
import pytest

from d3dmm.cli.fit_outputs import check_earlier, plan_names, write_photo
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.evaluation.photo_metrics import box_iou, match_boxes, mesh_spill, nme
from d3dmm.fit.result import FitResult, check_outputs

dlib = pytest.importorskip("dlib")
face_models = pytest.importorskip("face_recognition_models")


def _fit(model, tx=160, ty=120, ppm=0.9, yaw=0.0):
    """An exact fit of the mean shape at a pose, its landmarks its input."""
    pose = WeakPerspectivePose.from_euler(ppm, yaw=yaw, pitch=0, roll=0, tx=tx, ty=ty, depth_offset=0.0)
    exact = FitResult(np.zeros(model.n_components), pose, model, np.full((68, 2), np.nan))
    return FitResult(np.zeros(model.n_components), pose, model, exact.landmarks)


# -- detection ----------------------------------------------------------------------------
def test_the_detection_scales_follow_the_image_size():
    from d3dmm.fit.face_detector import DlibFaceDetector

    d = DlibFaceDetector()
    # Up to VGA: as it is, then upsampled 80 / 30 times, within 2.2 million pixels: faces from 30 px.
    assert d.scales(480, 640) == [1.0, pytest.approx(80 / 30)]
    assert d.scales(240, 320) == [1.0, pytest.approx(80 / 30)]
    # Full HD: shrunk to 1024 px, then near its own size (2.2 million pixels): faces from 78 px.
    assert d.scales(1080, 1920) == [pytest.approx(1024 / 1920), pytest.approx(np.sqrt(2.2e6 / (1080 * 1920)))]
    assert DlibFaceDetector(min_face=40).scales(480, 640) == [1.0, 2.0]
    assert DlibFaceDetector(min_face=200).scales(480, 640) == [1.0]  # the first search finds those


def test_min_face_out_of_range_is_a_clear_error():
    from d3dmm.fit.face_detector import DlibFaceDetector

    with pytest.raises(ValueError, match=r"^--min-face: expected at least 8 px, got 5$"):
        DlibFaceDetector(min_face=5)
    with pytest.raises(ValueError, match=r"^--min-face 200: expected at most the image's shorter side \(320x100 image\)$"):
        DlibFaceDetector(min_face=200).detect(np.zeros((100, 320), np.uint8))
    with pytest.raises(ValueError, match=r"^--min-face 8: a 4000x3000 image would be searched at 40000x30000 px, "
                                         r"over 60 million; expected at least 36 px here$"):
        DlibFaceDetector(min_face=8).detect(np.zeros((3000, 4000), np.uint8))


def test_a_30_px_face_is_found_where_the_first_search_alone_misses_it():
    import cv2
    from skimage import data

    from d3dmm.fit.face_detector import DlibFaceDetector

    portrait = data.astronaut()
    big = DlibFaceDetector().detect(portrait)[0].box  # her face, about 97 px
    x0, y0, x1, y1 = (int(v) for v in big)
    m = (x1 - x0) // 2
    face = portrait[max(0, y0 - m):y1 + m, max(0, x0 - m):x1 + m]  # her face and its surroundings
    s = 30 / (x1 - x0)
    scene = cv2.resize(data.coffee(), (640, 480))
    small = cv2.resize(face, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    x, y = 300, 200
    scene[y:y + small.shape[0], x:x + small.shape[1]] = small
    ox, oy = x - max(0, x0 - m) * s, y - max(0, y0 - m) * s
    truth = (big[0] * s + ox, big[1] * s + oy, big[2] * s + ox, big[3] * s + oy)
    found = [f.box for f in DlibFaceDetector().detect(scene)]
    assert len(found) == 1 and box_iou(found[0], truth) > 0.5
    assert DlibFaceDetector(min_face=80).detect(scene) == []  # the first search alone: too small


@pytest.mark.parametrize("name", ["chelsea", "coffee", "rocket", "coins", "grass", "immunohistochemistry"])
def test_face_free_photos_give_no_face(name):
    from skimage import data

    from d3dmm.fit.face_detector import DlibFaceDetector

    assert DlibFaceDetector().detect(getattr(data, name)()) == []


def test_the_cnn_check_drops_a_patch_the_hog_detector_takes_for_a_face():
    from skimage import data

    from d3dmm.fit.face_detector import DlibFaceDetector

    photo = data.astronaut()
    unchecked = DlibFaceDetector(confident=None).detect(photo)
    checked = DlibFaceDetector().detect(photo)
    assert len(unchecked) >= 2 and len(checked) == 1  # her shoulder patch scores 0.07, above -0.2
    x0, y0, x1, y1 = checked[0].box
    assert 150 < (x0 + x1) / 2 < 300 and 60 < (y0 + y1) / 2 < 200 and checked[0].score > 1.0



def test_a_face_keeps_the_first_searchs_box_where_only_the_second_scores_it_above_the_threshold():
    from d3dmm.fit.face_detector import DLIB_SEARCH_MARGIN, DLIB_THRESHOLD, DlibFaceDetector

    class Searches:
        """dlib's HOG detector's answers, per search: the first (the photo shrunk to 1024 px wide)
        scores a face -0.15 and a patch -0.15; the second scores the face 0.02 in a box 10 px off."""

        thresholds = []

        def run(self, image, upsample, threshold):
            self.thresholds.append(threshold)
            s = image.shape[1] / 1920
            found = ([((600, 300, 800, 500), -0.15), ((100, 100, 300, 300), -0.15)] if image.shape[1] == 1024
                     else [((610, 290, 810, 490), 0.02), ((100, 100, 300, 300), -0.15)])
            found = [(b, score) for b, score in found if score >= threshold]
            rects = [dlib.rectangle(*(round(v * s) for v in b[:2]), *(round(v * s) - 1 for v in b[2:])) for b, _ in found]
            return rects, [score for _, score in found], [0] * len(found)

    detector = DlibFaceDetector(confident=None)
    detector._detector = Searches()
    faces = detector.detect(np.zeros((1080, 1920), np.uint8))
    assert Searches.thresholds == [DLIB_THRESHOLD - DLIB_SEARCH_MARGIN] * 2
    assert len(faces) == 1 and faces[0].score == 0.02  # the patch, -0.15 in both, is left out
    assert faces[0].box == pytest.approx((600, 300, 800, 500), abs=1.0)  # the first search's box

# -- measures -------------------------------------------------------------------------------
def test_box_matching_counts_hits_and_false_detections():
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    hit, false = match_boxes([(0, 0, 10, 10), (100, 100, 110, 110), (1, 1, 11, 11)], [(0, 0, 10, 10), (50, 50, 60, 60)])
    assert hit.tolist() == [True, False] and false == 2  # one detection per face: the second near one is false


def test_mesh_spill_measures_the_reach_beyond_the_outline():
    lm = np.zeros((68, 2))
    lm[36], lm[45] = (40, 40), (60, 40)  # outer-eye-corner distance 20 px
    lm[0:9] = np.column_stack([np.full(9, 30.0), np.linspace(40, 80, 9)])  # left jaw at x = 30
    lm[8:17] = np.column_stack([np.full(9, 70.0), np.linspace(80, 40, 9)])  # right jaw at x = 70
    lm[8] = (50, 80)
    lm[30], lm[48], lm[54] = (50, 55), (45, 65), (55, 65)
    mask = np.zeros((100, 100), bool)
    mask[30:85, 26:71] = True  # 4 px out on the left, 0 on the right, 4 below the chin (row 84)
    assert mesh_spill(mask, lm) == pytest.approx(4 / 20)
    mask[:] = False
    mask[30:78, 32:70] = True  # inside everywhere: the least inset, 1 px on the right (column 69)
    assert mesh_spill(mask, lm) == pytest.approx(-1 / 20)
    # The same footprint cropped at (20, 10): the same number.
    assert mesh_spill(mask[10:, 20:], lm, origin=(20, 10)) == pytest.approx(-1 / 20)


def test_fit_result_jaw_on_the_outline(small_model, tmp_path):
    from d3dmm.core.contour import contour_candidates, outline_vertices

    turned = _fit(small_model, yaw=30.0)
    outline = FitResult(turned.alpha, turned.pose, small_model, turned.initial_landmarks, jaw="outline")
    vertex = outline_vertices(contour_candidates(small_model), small_model.mean, turned.pose.rotation)
    ids = list(vertex)
    np.testing.assert_allclose(outline.landmarks[ids], outline.vertices[[vertex[i] for i in ids], :2])
    moved = np.linalg.norm(outline.landmarks[ids] - turned.landmarks[ids], axis=1)
    assert moved.max() > 3.0  # the turned cheek's outline is not where its vertices are
    np.testing.assert_allclose(outline.landmarks[36:], turned.landmarks[36:])  # the rest on their vertices
    outline.save(tmp_path / "f", outputs=["json"])
    assert FitResult.load(tmp_path / "f", small_model).jaw == "outline"
    with pytest.raises(ValueError, match="fit result jaw: expected one of vertices, outline, got 'chin'"):
        FitResult(turned.alpha, turned.pose, small_model, turned.initial_landmarks, jaw="chin")
    assert nme(outline.landmarks, outline.landmarks) == 0.0


# -- files ------------------------------------------------------------------------------------
def test_outputs_are_chosen_by_name(small_model, tmp_path):
    with pytest.raises(ValueError, match=r"^--outputs: unknown 'bogus' \(known: overlay, mesh, pts, json, depth, npy\)$"):
        check_outputs(["overlay", "bogus"])
    r = _fit(small_model)
    image = np.full((240, 320, 3), 128, np.uint8)
    default = {p.name for p in r.save(tmp_path / "a", image)}
    assert default == {"a_overlay.png", "a.ply", "a.pts", "a.json"}
    every = {p.name for p in r.save(tmp_path / "b", image, outputs=("depth", "npy", "json"))}
    assert every == {"b_depth.png", "b_depth.json", "b.npy", "b.json"}
    assert np.load(tmp_path / "b.npy").shape == (240, 320)  # the full frame, in the image's pixels


def test_depth_png_is_near_bright_and_placed_in_the_image(small_model, tmp_path):
    import cv2

    r = _fit(small_model)
    r.save(tmp_path / "f", np.zeros((240, 320), np.uint8), outputs=("depth", "npy"))
    png = cv2.imread(str(tmp_path / "f_depth.png"), cv2.IMREAD_UNCHANGED)
    meta = json.loads((tmp_path / "f_depth.json").read_text())
    depth = np.load(tmp_path / "f.npy")
    x0, y0 = meta["x0"], meta["y0"]
    valid = png > 0
    back = meta["far_mm"] - meta["scale_mm"] * (png[valid].astype(float) - 1)
    full = depth[y0:y0 + png.shape[0], x0:x0 + png.shape[1]]
    np.testing.assert_allclose(back, full[valid], atol=2 * meta["scale_mm"] + 1e-6)
    tip = np.round(r.landmarks[30]).astype(int) - (x0, y0)  # the nose tip: the nearest point, the brightest
    assert png[tip[1], tip[0]] > np.percentile(png[valid], 95)


def test_pictures_show_the_shaded_mesh_cropped_and_numbered(small_model):
    from d3dmm.render.pictures import FACE_PICTURE_PX, face_picture, faces_picture

    image = np.full((480, 640, 3), 90, np.uint8)
    a, b = _fit(small_model, tx=160, ty=240, ppm=1.2), _fit(small_model, tx=480, ty=240, ppm=0.8)
    picture, region = face_picture(image, a)
    x0, y0, x1, y1 = region
    assert picture.shape[0] == min(FACE_PICTURE_PX, y1 - y0) and x1 - x0 < 640  # the face's neighbourhood
    photo = picture[:, : picture.shape[1] - picture.shape[0]]
    grey = photo.std(axis=2) < 20
    # Shaded: the mesh's pixels span a range of greys, not one flat tone.
    lit = photo[grey & (photo[..., 0] != 90)][:, 0]
    assert lit.size > 1000 and np.ptp(lit) > 60
    both = faces_picture(image, [a, b])
    assert both.shape == (480, 640, 3)
    yellow = (both[..., 0] > 200) & (both[..., 1] > 180) & (both[..., 2] < 80)  # the numbers 0 and 1
    assert yellow[:, :320].any() and yellow[:, 320:].any()


@pytest.mark.parametrize("yaw", [0.0, 30.0])
def test_pictures_draw_the_mesh_within_the_face_outline(small_model, yaw):
    from d3dmm.render.pictures import face_region, footprint, render_in

    exact = _fit(small_model, tx=320, ty=240, ppm=1.5, yaw=yaw)
    r = FitResult(exact.alpha, exact.pose, small_model, exact.initial_landmarks, jaw="outline")
    region = face_region(r, (480, 640))
    shown, whole = footprint(r, region), render_in(r, region).mask
    assert shown.sum() > 0.6 * whole.sum()
    assert not (shown & ~whole).any()
    # The exact fit's outline points are where an annotator puts the jaw: the pictured mesh stays
    # within them, to a pixel, where every triangle of the model reaches past (the built-in mesh goes
    # on under the chin).
    pixel = 1.0 / np.linalg.norm(r.landmarks[36] - r.landmarks[45])
    assert mesh_spill(shown, r.landmarks, region[:2]) <= 1.5 * pixel
    assert mesh_spill(whole, r.landmarks, region[:2]) > 5 * pixel


# -- the output plan ----------------------------------------------------------------------
def test_output_names_that_would_clash_are_made_apart_or_refused():
    assert [str(n) for n in plan_names(["a/grid.png", "b/grid_face1.npz", "c/x.jpg", "d/x_depth.png", "e/y_faces.png",
                                        "f/y.png"])] == ["grid", "grid_face1_npz", "x", "x_depth_png", "y_faces", "y"]
    with pytest.raises(ValueError, match=r"^grid_face1\.npz: its outputs \(grid_face1_npz\.\*\) would share names "
                                         r"with those of grid_face1_npz\.jpg \(grid_face1_npz\.\*\); rename one$"):
        plan_names(["grid.png", "grid_face1.npz", "grid_face1_npz.jpg"])


def test_a_rerun_with_fewer_faces_leaves_no_stale_files(small_model, tmp_path):
    image = np.full((240, 640, 3), 100, np.uint8)
    two = [(None, _fit(small_model, tx=160)), (None, _fit(small_model, tx=480))]
    stem = tmp_path / "grid"
    info = {"image_path": str(tmp_path / "grid.png")}
    first = write_photo(stem, image, two, {"overlay", "pts", "json"}, info)
    assert {p.name for p in first} >= {"grid_face0.json", "grid_face1_detected.pts", "grid_faces.png"}
    (tmp_path / "grid_notes.txt").write_text("mine")  # not an output name: kept
    second = write_photo(stem, image, two[:1], {"pts", "json"}, info)
    left = {p.name for p in tmp_path.iterdir()}
    assert left == {p.name for p in second} | {"grid_notes.txt"} == {"grid.pts", "grid_detected.pts", "grid.json",
                                                                   "grid_notes.txt"}
    check_earlier(stem, tmp_path / "grid.png")  # a rerun of the same input is fine
    with pytest.raises(ValueError, match=r"grid\.json: the output of .*grid\.png from an earlier run; use another --out"):
        check_earlier(stem, tmp_path / "other" / "grid.png")


@pytest.fixture(scope="module")
def small_fitter(tmp_path_factory, small_model):
    """A small fitter file in the annotation world (the default fitter's start)."""
    from d3dmm.training.config import CascadeConfig, Config
    from d3dmm.training.synth import synthesize
    from d3dmm.training.train import load_training_set, train_fitter

    tmp_path = tmp_path_factory.mktemp("small")
    c = Config()
    c.data.identities, c.data.samples_per_identity = 6, 2
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    synthesize(c, tmp_path / "ds", model=small_model, progress=False)
    samples, targets = load_training_set(tmp_path / "ds", progress=False)
    config = CascadeConfig(stages=2, augmentations=2, detector_stages=2, detector_perturbations=2, min_identities=3,
                           start="landmark_contour_fit")
    fitter, _ = train_fitter(small_model, samples, targets, config, progress=False)
    fitter.save(tmp_path / "small.npz")
    return tmp_path / "small.npz"


def test_python_default_fitter_is_the_command_lines(monkeypatch, tmp_path, small_fitter):
    """``Fitter.default()`` and ``d3dmm fit`` without --fitter: the same fitter, landmarker and
    detector, so the same fit to 1e-6 px (a small fitter stands in for the default one)."""
    import cv2
    from skimage import data

    import d3dmm.training.default_fitter as default
    from d3dmm.cli.main import main
    from d3dmm.fit.fitter import Fitter
    from d3dmm.fit.landmarker import DlibLandmarker
    from d3dmm.io.pts import read_pts

    monkeypatch.setattr(default, "default_fitter", lambda progress=True: Fitter.load(small_fitter))
    photo = data.astronaut()
    cv2.imwrite(str(tmp_path / "astronaut.png"), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    assert main(["fit", str(tmp_path / "astronaut.png"), "--out", str(tmp_path / "out")]) == 0
    python = Fitter.default()
    assert isinstance(python.landmarker, DlibLandmarker) and python.face_detector.name == "dlib"
    result = python.fit(photo)
    cli = read_pts(tmp_path / "out" / "astronaut.pts")
    np.testing.assert_allclose(cli, result.landmarks, atol=1e-6)
    assert json.loads((tmp_path / "out" / "astronaut.json").read_text())["jaw"] == "outline"
    truth = read_pts(tmp_path / "out" / "astronaut_detected.pts")
    assert abs(nme(cli, truth) - nme(result.landmarks, truth)) < 1e-6


def test_the_default_fitter_returns_the_start_on_another_landmarkers_points(monkeypatch, small_fitter):
    """With dlib's landmarker the default fitter's fit is the contour-aware start (its stages,
    learned on renders from its own detector's starts, are left out); with its own, every stage runs."""
    from skimage import data

    import d3dmm.training.default_fitter as default
    from d3dmm.fit.fitter import DEFAULT_FOREIGN_STAGES, Fitter

    monkeypatch.setattr(default, "default_fitter", lambda progress=True: Fitter.load(small_fitter))
    fitter = Fitter.default()
    assert fitter.foreign_stages == DEFAULT_FOREIGN_STAGES == 0 and fitter.landmarker is not fitter.detector
    photo = data.astronaut()
    result = fitter.fit(photo)
    assert len(result.history_alpha) == 1  # the start alone
    alpha_std, pose = fitter.initial_estimate(result.initial_landmarks)
    np.testing.assert_allclose(result.alpha[: len(alpha_std)], alpha_std * fitter.model.std[: len(alpha_std)],
                               atol=1e-9)
    np.testing.assert_allclose(result.pose.vector, pose.vector, atol=1e-6)
    warm = fitter.fit_from(photo, result.alpha, result.pose)  # a warm start runs every stage
    assert len(warm.history_alpha) == len(fitter.cascade.stages) + 1
    fitter.landmarker = fitter.detector
    own = fitter.fit(photo, box=fitter.detect_faces(photo)[0].box)
    assert len(own.history_alpha) == len(fitter.cascade.stages) + 1


def test_a_crowd_is_capped_at_100_faces_and_says_so(monkeypatch, tmp_path, small_fitter, capsys):
    import cv2
    from skimage import data

    import d3dmm.fit.fitter as fitter_module
    from d3dmm.cli.main import main
    from d3dmm.fit.face_detector import Face

    class Crowd:
        """101 copies of the astronaut's face box, scores falling."""

        name = "crowd"

        def detect(self, image):
            return [Face((180.0, 83.0, 277.0, 180.0), 2.0 - k / 100) for k in range(101)]

    monkeypatch.setattr(fitter_module, "default_face_detector", Crowd)
    cv2.imwrite(str(tmp_path / "crowd.png"), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    args = ["fit", str(tmp_path / "crowd.png"), "--fitter", str(small_fitter), "--outputs", "json", "--out",
            str(tmp_path / "out")]
    assert main(args) == 0
    assert "crowd.png: 101 faces found; the 100 best-scoring are fitted, 1 left (--max-faces K to choose)" in \
        capsys.readouterr().err
    assert len(list((tmp_path / "out").glob("crowd_face*.json"))) == 100
    assert main(args + ["--max-faces", "3"]) == 0  # a cap asked for is not announced; the rest removed
    assert "faces found" not in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["crowd_face0.json", "crowd_face1.json",
                                                                    "crowd_face2.json"]
