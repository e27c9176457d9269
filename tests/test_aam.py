"""Active appearance models (issue 23): the warp, the fitters, the file, the bad inputs.

The AAM here is built in a second from synthetic faces made for the purpose: a 68-point
template (the small built-in model's landmarks, frontal), shapes moved by random similarities
and smooth deformations, and one texture of blobs warped onto each, with a gain, a bias and
noise, on a random background.
"""

import json

import numpy as np
import pytest

from d3dmm.aam import load_aam, make_fitter, save_aam
from d3dmm.aam.landmarker import AAMLandmarker
from d3dmm.aam.model import AAM_FORMAT_VERSION
from d3dmm.aam.warp import PiecewiseAffine, sample_bilinear, triangulate
from d3dmm.io.fileio import NpzReader, save_npz
from d3dmm.training.aam import build_aam, load_aam_images
from d3dmm.training.config import AAMConfig

SIZE = 128


def _texture(points):
    """A face-like grey texture at template points (mm): blobs for the eyes, nose, mouth, brows."""
    blobs = [((-16, -10), 5, -0.5), ((16, -10), 5, -0.5), ((0, 8), 6, 0.3), ((0, 26), 8, -0.4), ((-18, -22), 6, -0.3),
             ((18, -22), 6, -0.3), ((0, -30), 12, 0.2)]
    value = 0.55 + 0.05 * np.sin(points[:, 0] / 6.0)
    for (cx, cy), r, a in blobs:
        value = value + a * np.exp(-((points[:, 0] - cx) ** 2 + (points[:, 1] - cy) ** 2) / (2 * r**2))
    return value


def _template():
    """A 68-point iBUG layout (mm, y down): jaw, brows, nose, eyes, lips, drawn from arcs."""
    def arc(cx, cy, rx, ry, a0, a1, n):
        t = np.linspace(a0, a1, n)
        return np.column_stack([cx + rx * np.cos(t), cy + ry * np.sin(t)])

    jaw = arc(0, -5, 68, 70, np.pi, 0, 17)[:, ::1] * [1, -1] + [0, -10]
    brows = np.vstack([arc(-30, -20, 22, 8, np.pi, 2 * np.pi, 5), arc(30, -20, 22, 8, np.pi, 2 * np.pi, 5)])
    bridge = np.column_stack([np.zeros(4), np.linspace(-12, 16, 4)])
    nostrils = np.column_stack([np.linspace(-12, 12, 5), [22, 24, 25, 24, 22]])
    eyes = np.vstack([arc(-28, -5, 12, 5, np.pi, -np.pi, 7)[:6], arc(28, -5, 12, 5, 0, 2 * np.pi, 7)[:6][::-1]])
    outer = arc(0, 44, 26, 11, np.pi, -np.pi, 13)[:12]
    inner = arc(0, 44, 16, 4, np.pi, -np.pi, 9)[:8]
    points = np.vstack([jaw, brows, bridge, nostrils, eyes, outer, inner])
    assert points.shape == (68, 2)
    return points - points.mean(axis=0)


@pytest.fixture(scope="module")
def faces():
    """(images, shapes (N, 68, 2) px, template (68, 2) mm, triangles)."""
    rng = np.random.default_rng(0)
    template = _template()
    triangles = triangulate(template)
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    pixels = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    images, shapes = [], []
    modes = rng.normal(size=(3, 68, 2)) * [[1.5, 1.0]]
    for _ in range(14):
        angle = rng.uniform(-0.1, 0.1)
        turn = rng.uniform(0.55, 0.65) * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        deformed = template + np.tensordot(rng.normal(size=3), modes, axes=1)
        shape = deformed @ turn.T + SIZE / 2 + rng.uniform(-6, 6, 2)
        near = np.all((pixels >= shape.min(axis=0) - 1) & (pixels <= shape.max(axis=0) + 1), axis=1)
        back = np.full(pixels.shape, np.nan)
        back[near] = PiecewiseAffine(shape, triangles).transform(pixels[near], deformed)  # image -> template (mm)
        inside = np.isfinite(back[:, 0])
        image = 0.5 + 0.15 * np.sin(pixels[:, 0] / 9.0 + rng.uniform(0, 6)) * np.cos(pixels[:, 1] / 7.0)
        image[inside] = rng.uniform(0.8, 1.1) * _texture(back[inside]) + rng.uniform(-0.05, 0.05)
        image = np.clip(image + rng.normal(0, 0.01, len(image)), 0, 1).reshape(SIZE, SIZE)
        images.append(np.round(255 * image).astype(np.uint8))
        shapes.append(shape)
    return images, np.array(shapes), template, triangles


def _config(**kw):
    base = dict(levels=2, reference_size=60.0, shape_components=8, appearance_components=8, cootes_perturbations=4,
                starts=1)
    base.update(kw)
    return AAMConfig(**base)


@pytest.fixture(scope="module")
def aam(faces):
    images, shapes, _, _ = faces
    return build_aam(images, shapes, [f"id{i}" for i in range(len(images))], _config())


def _model_image(aam, shape, size=(SIZE, SIZE)):
    """An image made from the model: the mean appearance warped onto ``shape``, a flat background."""
    frame = aam.levels[0].frame
    reference = frame.image(aam.levels[0].appearance_mean)
    from scipy import ndimage

    inside = np.zeros(frame.size, bool)
    inside[frame.rows, frame.cols] = True
    _, (ri, ci) = ndimage.distance_transform_edt(~inside, return_indices=True)
    reference = reference[ri, ci]
    ys, xs = np.mgrid[0 : size[0], 0 : size[1]]
    pixels = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    back = PiecewiseAffine(shape, aam.triangles).transform(pixels, frame.mean)
    image = np.full(len(pixels), 0.0)
    ok = np.isfinite(back[:, 0])
    image[ok] = sample_bilinear(reference, back[ok] - frame.origin)
    image = image.reshape(size)
    return (image - image.min()) / (image.max() - image.min())


# -- the warp ---------------------------------------------------------------------------------
def test_warp_matches_scikit_image(rng):
    from skimage.transform import PiecewiseAffineTransform, warp

    src = rng.uniform(5, 55, (30, 2))
    dst = src * 1.3 + rng.normal(0, 1.5, src.shape) + [4, -3]
    if hasattr(PiecewiseAffineTransform, "from_estimate"):  # scikit-image 0.26
        tform = PiecewiseAffineTransform.from_estimate(src, dst)
    else:
        tform = PiecewiseAffineTransform()
        assert tform.estimate(src, dst)
    from scipy.spatial import Delaunay

    ours = PiecewiseAffine(src, Delaunay(src).simplices)  # skimage's own triangulation
    queries = rng.uniform(0, 60, (4000, 2))
    theirs = tform(queries)
    mine = ours.transform(queries, dst)
    inside = np.isfinite(mine[:, 0])
    assert inside.sum() > 1500
    np.testing.assert_allclose(mine[inside], theirs[inside], atol=1e-9)
    assert np.all(theirs[~inside] == -1)  # skimage marks the points outside the mesh
    # The sampler against skimage's bilinear warp (edge mode) of an image through the same map.
    image = rng.uniform(0, 1, (80, 90))
    ys, xs = np.mgrid[0:60, 0:60]
    grid = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    which, _ = ours.locate(grid)
    expected = warp(image, tform, order=1, mode="edge", output_shape=(60, 60)).ravel()
    got = sample_bilinear(image, ours.transform(grid[which >= 0], dst))
    np.testing.assert_allclose(got, expected[which >= 0], atol=1e-9)


def test_triangulation_drops_slivers_and_orients():
    points = np.array([[0, 0], [10, 0], [20, 0.001], [10, 10], [0, 10]], float)
    tri = triangulate(points)
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    area = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))
    assert np.all(area > 1.0)


# -- the shape model --------------------------------------------------------------------------
def test_shape_model_projects_its_own_shapes(aam, rng):
    shape = aam.shape
    params = np.r_[rng.normal(0, 20, 4), rng.normal(0, 1, shape.n_modes) * np.sqrt(shape.variances)]
    np.testing.assert_allclose(shape.project(shape.instance(params)), params, atol=1e-8)
    basis = np.hstack([shape.similarity_basis, shape.basis])
    np.testing.assert_allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-10)


# -- the fitters ------------------------------------------------------------------------------
def test_icia_recovers_a_known_displacement(aam):
    truth = aam.shape.mean * 1.1 + [SIZE / 2 + 2, SIZE / 2 - 1]
    image = _model_image(aam, truth)
    result = make_fitter("icia", aam).fit(image, truth + [3.0, -2.0])
    error = np.linalg.norm(result.shape - truth, axis=1).mean()
    assert result.converged and error < 0.3  # from 3.6 px (0.08 to 0.11 px measured)
    assert result.errors[-1] < result.errors[0]


@pytest.mark.parametrize("name", ["icia", "simultaneous", "forward_additive", "cootes"])
def test_every_fitter_improves_a_displaced_start(aam, faces, name):
    images, shapes, _, _ = faces
    start = shapes[0] + [4.0, 3.0]
    result = make_fitter(name, aam).fit(images[0], start)
    before, after = (np.linalg.norm(s - shapes[0], axis=1).mean() for s in (start, result.shape))
    assert after < 0.5 * before, (name, before, after)
    assert result.method == name and result.iterations == len(result.errors) == len(result.error_levels)


def test_gradient_orientation_features(faces):
    images, shapes, _, _ = faces
    model = build_aam(images, shapes, [f"id{i}" for i in range(len(images))], _config(features="igo"))
    assert model.channels == 2 and len(model.levels[0].appearance_mean) == 2 * model.levels[0].frame.n_pixels
    start = shapes[0] + [4.0, 3.0]
    for name in ("icia", "simultaneous"):
        result = make_fitter(name, model).fit(images[0], start)
        assert np.linalg.norm(result.shape - shapes[0], axis=1).mean() < 1.0  # from 5 px (0.18 to 0.29 measured)


def test_a_hopeless_start_is_flagged_diverged(aam, faces):
    images, shapes, _, _ = faces
    centre = shapes[0].mean(axis=0)
    upside_down = centre - (shapes[0] - centre)  # the face turned half round: no way back
    result = make_fitter("icia", aam).fit(images[0], upside_down)
    assert not result.converged and result.diverged
    assert result.reason == "the error rose 3 iterations in a row"
    assert all(b > a for a, b in zip(result.errors[-4:], result.errors[-3:]))
    landmarker = AAMLandmarker(aam, fitter="icia")
    points = landmarker.fit_from(images[0], upside_down)
    assert not landmarker.results[-1].converged
    np.testing.assert_array_equal(points, upside_down)  # the start is kept
    # Most of it off the image: stopped there, not fitted to the border.
    result = make_fitter("icia", aam).fit(images[0], shapes[0] - centre + 5.0)
    assert not result.converged and result.reason == "the shape left the image"


# -- the file ---------------------------------------------------------------------------------
def test_file_round_trip(aam, faces, tmp_path):
    path = tmp_path / "aam.npz"
    save_aam(aam, path)
    again = load_aam(path)
    np.testing.assert_array_equal(again.shape.mean, aam.shape.mean)
    np.testing.assert_array_equal(again.shape.basis, aam.shape.basis)
    np.testing.assert_array_equal(again.triangles, aam.triangles)
    np.testing.assert_array_equal(again.box_shape, aam.box_shape)
    for a, b in zip(again.levels, aam.levels):
        np.testing.assert_array_equal(a.appearance_mean, b.appearance_mean)
        np.testing.assert_array_equal(a.appearance_basis, b.appearance_basis)
        np.testing.assert_array_equal(a.cootes.w, b.cootes.w)
        assert a.shape.n_modes == b.shape.n_modes and a.frame.n_pixels == b.frame.n_pixels
    assert again.meta == json.loads(json.dumps(again.meta)) and again.features == aam.features
    images, shapes, _, _ = faces
    for name in ("icia", "cootes"):
        one, two = (make_fitter(name, m).fit(images[1], shapes[1] + 2.0) for m in (aam, again))
        np.testing.assert_array_equal(one.shape, two.shape)


def _rewrite(path, out, **changes):
    arrays = dict(NpzReader(path).arrays)
    arrays.update(changes)
    save_npz(out, arrays)
    return out


def test_bad_files_are_refused_by_name(aam, tmp_path):
    path = tmp_path / "aam.npz"
    save_aam(aam, path)
    other = _rewrite(path, tmp_path / "v2.npz", format_version=np.array(AAM_FORMAT_VERSION + 1))
    with pytest.raises(ValueError) as info:
        load_aam(other)
    assert str(info.value) == f"{other}: field 'format_version' is 2; this d3dmm reads AAM format 1"
    wrong = _rewrite(path, tmp_path / "shape.npz", **{"shape/basis": np.zeros((10, 3))})
    with pytest.raises(ValueError) as info:
        load_aam(wrong)
    assert str(info.value) == f"{wrong}: field 'shape/basis' has shape (10, 3), expected (136, any)"
    short = _rewrite(path, tmp_path / "a0.npz", **{"level1/appearance_mean": np.zeros(7)})
    with pytest.raises(ValueError) as info:
        load_aam(short)
    pixels = aam.levels[1].frame.n_pixels
    assert str(info.value) == f"{short}: field 'level1/appearance_mean' has shape (7,), expected ({pixels},)"
    folded = _rewrite(path, tmp_path / "tri.npz", triangles=np.array([[0, 1, 99]]))
    with pytest.raises(ValueError) as info:
        load_aam(folded)
    assert str(info.value) == f"{folded}: field 'triangles': vertex ids must lie in 0..67"


def test_bad_training_data_is_refused_by_name(faces, tmp_path):
    import cv2

    from d3dmm.io.pts import write_pts

    images, shapes, _, _ = faces
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(9):
        cv2.imwrite(str(folder / f"f{i}.png"), images[i])
        write_pts(folder / f"f{i}.pts", shapes[i])
    cv2.imwrite(str(folder / "extra.png"), images[9])  # no .pts: not an AAM image
    with pytest.raises(ValueError) as info:
        load_aam_images(folder)
    assert str(info.value) == f"{folder}: 9 images with landmarks; an AAM needs at least 10"
    with pytest.raises(ValueError) as info:
        build_aam(images[:9], shapes[:9], list("abcdefghi"), _config(), source="nine")
    assert str(info.value) == "nine: 9 images with landmarks; an AAM needs at least 10"
    write_pts(folder / "extra.pts", shapes[9][:49])
    with pytest.raises(ValueError) as info:
        load_aam_images(folder)
    assert str(info.value) == f"{folder / 'extra.pts'}: 49 points; an AAM needs the 68 iBUG points"
    write_pts(folder / "extra.pts", shapes[9])
    loaded, points, identities = load_aam_images(folder)
    assert len(loaded) == 10 and points.shape == (10, 68, 2) and identities[0] == "extra"
    np.testing.assert_allclose(points[1], shapes[0])


def test_an_initial_shape_off_the_image_is_refused(aam, faces):
    images, shapes, _, _ = faces
    fitter = make_fitter("icia", aam)
    with pytest.raises(ValueError) as info:
        fitter.fit(images[0], shapes[0] + 1000.0)
    x0, y0 = np.round(shapes[0].min(axis=0) + 1000.0, 2)
    x1, y1 = np.round(shapes[0].max(axis=0) + 1000.0, 2)
    assert str(info.value) == f"initial_shape: its box ({x0}, {y0}, {x1}, {y1}) lies outside the {SIZE}x{SIZE} image"
    with pytest.raises(ValueError) as info:
        fitter.fit(images[0], shapes[0][:60])
    assert str(info.value) == "initial_shape: expected (68, 2) points (the AAM's), got shape (60, 2)"


def test_appearance_methods_and_options(tmp_path, capsys):
    from d3dmm.cli.main import main
    from d3dmm.training.aam.appearance import fit_appearance

    from d3dmm.training.aam.appearance import METHODS

    known = ", ".join(METHODS)
    with pytest.raises(ValueError) as info:
        fit_appearance(np.zeros((3, 4)), method="bogus")
    assert str(info.value) == f"--appearance: unknown 'bogus' (known: {known})"
    x = np.random.default_rng(0).normal(size=(20, 6))
    mask = np.ones_like(x, bool)
    mask[0, 0] = False
    mean, basis, variances = fit_appearance(x, mask, components=3)
    np.testing.assert_allclose(basis.T @ basis, np.eye(3), atol=1e-12)
    assert variances.shape == (3,) and np.all(np.diff(variances) <= 0)
    assert main(["aam", "--data", str(tmp_path), "--out", str(tmp_path / "a.npz"), "--appearance", "bogus"]) == 2
    assert capsys.readouterr().err.strip() == f"d3dmm aam: error: --appearance: unknown 'bogus' (known: {known})"
    import cv2

    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((32, 32), np.uint8))
    assert main(["fit", str(tmp_path / "x.png"), "--aam", str(tmp_path / "a.npz"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().endswith("--aam: only with --landmarker aam")


def test_aam_command_from_a_folder_of_pts(faces, tmp_path, capsys):
    import cv2

    from d3dmm.cli.main import main
    from d3dmm.io.pts import write_pts

    images, shapes, _, _ = faces
    for i in range(10):
        cv2.imwrite(str(tmp_path / f"f{i:02d}.png"), images[i])
        write_pts(tmp_path / f"f{i:02d}.pts", shapes[i])
    config = tmp_path / "c.toml"
    config.write_text("[aam]\nlevels = 2\nreference_size = 60.0\nshape_components = 6\nappearance_components = 6\n"
                      "cootes = false\nfitter = \"icia\"\nstarts = 1\n")
    assert main(["aam", "--data", str(tmp_path), "--out", str(tmp_path / "m.npz"), "--config", str(config)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path / 'm.npz'}: 10 images of 10 identities, 6 shape modes")
    model = load_aam(tmp_path / "m.npz")
    assert model.levels[0].cootes is None and model.meta["fitter"] == "icia"
    with pytest.raises(ValueError, match="the AAM holds no update matrix"):
        make_fitter("cootes", model)


def test_config_keys_keep_old_run_directories():
    from d3dmm.training.config import Config, config_from_dict, run_settings

    config = Config()
    settings = run_settings(config)
    assert "aam" not in settings and "landmarker" not in settings["evaluation"]
    config.evaluation.landmarker = "aam"
    assert run_settings(config)["aam"]["fitter"] == "simultaneous"
    with pytest.raises(ValueError, match=r"\[evaluation\] landmarker: expected one of ours, dlib, aam, got 'x'"):
        config_from_dict({"evaluation": {"landmarker": "x"}}, "c.toml")
    with pytest.raises(ValueError, match=r"\[aam\] fitter: 'cootes' needs cootes = true"):
        config_from_dict({"aam": {"fitter": "cootes", "cootes": False}}, "c.toml")


def test_curvature_start_places_the_mean_on_five_points(aam, faces):
    _, shapes, _, _ = faces
    indices = [27, 30, 33, 39, 42]
    start = aam.start_from_points(shapes[2][indices], indices)
    assert start.shape == (68, 2)
    assert np.linalg.norm(start[indices] - shapes[2][indices], axis=1).mean() < 3.0


@pytest.mark.slow
def test_fit_command_with_the_aam_landmarker(tmp_path, capsys, monkeypatch):
    import cv2

    from d3dmm.aam.fitters import AAMFitter
    from d3dmm.cli.main import main
    from d3dmm.fit.canonical import landmark_box
    from d3dmm.io.pts import read_pts
    from d3dmm.io.sample import load_sample

    config = tmp_path / "c.toml"
    config.write_text("[model]\nidentities = 20\nspacing_mm = 3.0\n[data]\nheight = 240\nwidth = 320\npixels_per_mm = 0.9\n"
                      "[cascade]\nstages = 1\naugmentations = 1\ndetector_stages = 1\ndetector_perturbations = 1\n"
                      "[aam]\nlevels = 2\nshape_components = 8\nappearance_components = 10\ncootes_perturbations = 3\n"
                      "starts = 1\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds"), "--identities", "12",
                 "--samples-per-identity", "1"]) == 0
    assert main(["aam", "--config", str(config), "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "a.npz")]) == 0
    assert main(["train", "--config", str(config), "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "f.npz")]) == 0
    capsys.readouterr()
    s = load_sample(tmp_path / "ds" / "samples" / "000000.npz")
    cv2.imwrite(str(tmp_path / "face.png"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    box = landmark_box(s.landmarks)
    command = ["fit", str(tmp_path / "face.png"), "--fitter", str(tmp_path / "f.npz"), "--landmarker", "aam",
               "--aam", str(tmp_path / "a.npz"), "--box", ",".join(str(v) for v in box), "--outputs", "pts,json"]
    assert main(command + ["--out", str(tmp_path / "out")]) == 0
    record = json.loads((tmp_path / "out" / "face.json").read_text())
    assert record["landmarker"] == "aam" and record["landmarker_converged"] is True
    # A fit that diverges keeps its start shape, says so, and the command still succeeds.
    real = AAMFitter.fit

    def diverging(self, image, start):
        result = real(self, image, start)
        result.converged, result.reason = False, "the error rose 3 iterations in a row"
        return result

    monkeypatch.setattr(AAMFitter, "fit", diverging)
    assert main(command + ["--out", str(tmp_path / "out2")]) == 0
    assert "the AAM fit diverged (the error rose 3 iterations in a row); its start shape is kept" in capsys.readouterr().err
    record = json.loads((tmp_path / "out2" / "face.json").read_text())
    assert record["landmarker_converged"] is False
    start = load_aam(tmp_path / "a.npz").start_in_box(box)
    np.testing.assert_allclose(read_pts(tmp_path / "out2" / "face_detected.pts"), start, atol=1e-9)


def test_evaluation_landmarker_choice(faces):
    from d3dmm.training.config import Config
    from d3dmm.training.crossval import test_landmarker
    from d3dmm.training.train import TrainingImage

    images, shapes, _, _ = faces
    config = Config()
    own = object()
    assert test_landmarker(config, own) is own  # the default: the fold's detector, as before
    config.evaluation.landmarker = "aam"
    with pytest.raises(ValueError, match="d3dmm evaluate has not"):
        test_landmarker(config, own)
    config.aam = _config()
    training = [TrainingImage(i, s, f"id{k}") for k, (i, s) in enumerate(zip(images, shapes))]
    landmarker = test_landmarker(config, own, training)
    assert isinstance(landmarker, AAMLandmarker) and landmarker.fitter.name == "simultaneous"
    x0, y0 = shapes[3].min(axis=0)
    x1, y1 = shapes[3].max(axis=0)
    points = landmarker.detect(images[3], (x0, y0, x1, y1))
    assert points.shape == (68, 2) and len(landmarker.results) == 1


# -- online adaptation of the update matrix (d3dmm track --method aam --adapt) ---------------------
def test_adapting_the_gradient_matrix_on_a_static_face_predicts_held_out_residual_changes_better(aam, faces):
    from d3dmm.aam.fitters import MODE_LIMIT, compose
    from d3dmm.aam.image import fitting_frame
    from d3dmm.track.aam_adapt import AdaptiveUpdate, spread

    images, shapes, _, _ = faces
    # The face lit from one side: a change of its texture the appearance model does not span.
    ramp = np.linspace(0.6, 1.2, images[0].shape[1])[None, :]
    image, truth = np.clip(images[0] * ramp, 0, 255).astype(np.uint8), shapes[0]
    fitter = make_fitter("icia", aam)
    trained = {l: p["sd_t"].T.copy() for l, p in fitter._prepared.items()}
    adaptive = AdaptiveUpdate(fitter, lam=5.0, pairs=10, seed=0)
    frame = fitting_frame(image, truth, aam.shape.mean, len(aam.levels), aam.features)
    rng = np.random.default_rng(7)
    at = {}
    for l in fitter.levels:
        level = aam.levels[l]
        basis = level.basis

        def residual(x, level=level, l=l, basis=basis):  # the fitter's residual, projected out
            r = fitter.sample(level, frame.levels[l], x)[0] - level.appearance_mean
            return r - basis @ (basis.T @ r)

        params = level.shape.clamp(level.shape.project(frame.to_frame(truth) * level.scale), MODE_LIMIT)
        held_out = rng.normal(size=(30, level.shape.n_parameters)) * spread(level)
        changes = np.array([residual(compose(level, params, -d)) - residual(params) for d in held_out])
        at[l] = (level, residual, params, held_out, changes)

    # One frame's samples are what the module says: antithetic displacements, the residual's change
    # at the displaced warp less the gradient matrix's prediction.
    level, residual, params, _, _ = at[0]
    sigma = spread(level)
    z, y = adaptive.samples(level, frame.levels[0], params, trained[0], sigma)
    assert z.shape == (20, level.shape.n_parameters) and y.shape == (20, len(level.appearance_mean))
    np.testing.assert_array_equal(z[:10], -z[10:])
    d = z[3] * sigma
    np.testing.assert_allclose(y[3], residual(compose(level, params, -d)) - residual(params) - trained[0] @ d,
                               rtol=0, atol=1e-10)

    def miss(l, sd):  # the gradient matrix's relative error on the held-out residual changes
        _, _, _, held_out, changes = at[l]
        return float(np.linalg.norm(changes - held_out @ sd.T) / np.linalg.norm(changes))

    before = {l: miss(l, trained[l]) for l in fitter.levels}
    for _ in range(8):  # eight frames of the static face
        adaptive.learn(image, truth)
    after = {l: miss(l, adaptive.gradient_matrix(l)) for l in fitter.levels}
    for l in fitter.levels:
        # Measured: 0.93 and 1.08 (levels 1, 0: no better than predicting no change) to 0.67 and 0.78.
        assert after[l] < 0.8 * before[l] and after[l] < 0.8, (before, after)
        np.testing.assert_allclose(fitter._prepared[l]["sd_t"], adaptive.gradient_matrix(l).T, rtol=0, atol=0)
    adaptive.reset()  # back to the trained matrices
    for l in fitter.levels:
        np.testing.assert_array_equal(fitter._prepared[l]["sd_t"], trained[l].T)
        np.testing.assert_array_equal(adaptive.gradient_matrix(l), trained[l])
    # A fitter never adapted keeps the trained matrices.
    np.testing.assert_array_equal(make_fitter("icia", aam)._prepared[0]["sd_t"], trained[0].T)
    with pytest.raises(ValueError, match="only the icia fitter has a fixed update matrix to adapt, not 'simultaneous'"):
        AdaptiveUpdate(make_fitter("simultaneous", aam))
