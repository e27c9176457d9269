"""Each fitting entry point checks its image once; ``d3dmm fit`` reads each photo's header once."""

import sys

import numpy as np
import pytest

import d3dmm.fit.canonical as canonical
from d3dmm.fit.cascade import Cascade
from d3dmm.fit.detector import LandmarkDetector
from d3dmm.fit.face_detector import DlibFaceDetector, Face, HaarFaceDetector, dlib_available
from d3dmm.fit.features import Features
from d3dmm.fit.fitter import Fitter
from d3dmm.fit.landmarker import DlibLandmarker, dlib_landmarker_available
from d3dmm.fit.regressor import LinearRegressor

BOX = (60.0, 40.0, 200.0, 180.0)
needs_dlib = pytest.mark.skipif(not (dlib_available() and dlib_landmarker_available()), reason="needs d3dmm[photos]")


def _fitter(model):
    """A fitter whose stages move nothing: made at once, and a fit still runs every step."""
    ids = model.defined_landmarks
    xy = model.landmarks()[ids, :2]
    size, margin = 96, 16
    mean_shape = (xy - xy.min(axis=0)) / np.ptp(xy, axis=0).max() * (size - 2 * margin) + margin
    features = Features()
    n = len(ids)
    detector = LandmarkDetector(ids, mean_shape, [LinearRegressor(np.zeros((n * features.dim, 2 * n)), np.zeros(2 * n))],
                                size, margin, features)
    n_shape = 5
    stage = LinearRegressor(np.zeros((n * (features.dim + 2), n_shape + 6), np.float32), np.zeros(n_shape + 6))
    return Fitter(model, detector, Cascade(n_shape, ids, [stage]))


def _found(cls):
    """A face detector of ``cls`` that runs as it does, then reports :data:`BOX` (noise holds no face)."""

    class Found(cls):
        def detect_checked(self, image):
            super().detect_checked(image)
            return [Face(BOX, 1.0)]

    return Found()


@pytest.fixture
def image():
    return np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)


@pytest.fixture
def checks(monkeypatch):
    """The images checked: ``check_image`` counted wherever a d3dmm module holds it."""
    checked = []
    real = canonical.check_image

    def counting(image):
        checked.append(image.shape)
        return real(image)

    for module in list(sys.modules.values()):
        if getattr(module, "__name__", "").startswith("d3dmm") and getattr(module, "check_image", None) is real:
            monkeypatch.setattr(module, "check_image", counting)
    return checked


@pytest.mark.parametrize("parts", ["haar+ours", pytest.param("dlib+dlib", marks=needs_dlib)])
def test_each_fit_entry_point_checks_its_image_once(small_model, image, checks, parts):
    fitter = _fitter(small_model)
    if parts == "haar+ours":
        fitter.face_detector = _found(HaarFaceDetector)
    else:
        fitter.face_detector, fitter.landmarker = _found(DlibFaceDetector), DlibLandmarker()
    start = fitter.fit(image, box=BOX)
    calls = {
        "fit": lambda: fitter.fit(image),
        "fit box": lambda: fitter.fit(image, box=BOX),
        "fit landmarks": lambda: fitter.fit(image, landmarks=start.initial_landmarks),
        "fit_faces": lambda: fitter.fit_faces(image),
        "fit_from": lambda: fitter.fit_from(image, start.alpha, start.pose),
        "fit_from_box": lambda: fitter.fit_from_box(image, BOX),
        "fit_from_landmarks": lambda: fitter.fit_from_landmarks(image, start.initial_landmarks),
    }
    for name, call in calls.items():
        checks.clear()
        call()
        assert checks == [image.shape], name


@pytest.mark.parametrize("parts", ["haar+ours", pytest.param("dlib+dlib", marks=needs_dlib)])
def test_detectors_called_directly_still_refuse_a_bad_image(small_model, parts):
    if parts == "haar+ours":
        detectors = [HaarFaceDetector().detect, lambda image: _fitter(small_model).detector.detect(image, BOX)]
    else:
        detectors = [DlibFaceDetector().detect, lambda image: DlibLandmarker().detect(image, BOX)]
    for detect in detectors:
        with pytest.raises(ValueError, match=r"image: expected \(H, W\) grey or \(H, W, 3\) RGB \(drop the alpha"):
            detect(np.zeros((240, 320, 4), np.uint8))
        with pytest.raises(ValueError, match=r"image: a float image must hold values in \[0, 1\]"):
            detect(np.full((240, 320), 2.0))


def test_the_fit_command_reads_each_photo_header_once(small_model, image, checks, tmp_path, monkeypatch):
    import cv2

    import d3dmm.io.image_io as image_io
    from d3dmm.cli.main import main

    headers = []
    real = image_io.check_image_file

    def counting(path, *args, **kwargs):
        headers.append(str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(image_io, "check_image_file", counting)
    _fitter(small_model).save(tmp_path / "f.npz")
    photos = [str(tmp_path / "a.png"), str(tmp_path / "b.jpg")]
    for photo in photos:
        cv2.imwrite(photo, image)
    box = ",".join(str(v) for v in BOX)
    assert main(["fit", *photos, "--fitter", str(tmp_path / "f.npz"), "--box", box, "--landmarker", "ours",
                 "--out", str(tmp_path / "out")]) == 0
    assert sorted(headers) == photos
    assert checks == [image.shape] * 2  # and each photo's pixels once
