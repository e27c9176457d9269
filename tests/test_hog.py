import numpy as np
import pytest
from skimage.feature import hog

from d3dmm.hog import FeatureStack, HogImage


def test_cells_match_scikit_image():
    rng = np.random.default_rng(0)
    image = rng.random((48, 64))
    image[10:30, 20:40] += 2.0
    cell = 8
    ours = HogImage(image)
    # scikit-image's cells: grid-aligned, each L1-normalised on its own (1 x 1 blocks).
    reference = hog(image, orientations=9, pixels_per_cell=(cell, cell), cells_per_block=(1, 1),
                    block_norm="L1", feature_vector=False)[:, :, 0, 0, :]
    rows, cols = reference.shape[:2]
    centres = np.array([[cell * c + cell / 2 - 0.5, cell * r + cell / 2 - 0.5] for r in range(rows) for c in range(cols)])
    got = ours.cells(centres, cell, 1)[:, 0, 0, :]
    got = got / (np.abs(got).sum(axis=1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(got.reshape(rows, cols, 9), reference, atol=1e-5)  # float32 channels


def test_descriptors_shape_and_normalisation():
    image = np.random.default_rng(1).random((60, 60))
    d = HogImage(image).descriptors(np.array([[30.0, 30.0], [5.0, 5.0], [100.0, 100.0]]), cell_px=6, n_cells=4)
    assert d.shape == (3, 144)
    np.testing.assert_allclose(np.linalg.norm(d[:2], axis=1), 1.0, atol=1e-6)
    assert d.max() < 0.3  # clipped at 0.2 before the second normalisation
    assert np.all(d[2] == 0)  # a point far outside the image has empty cells


@pytest.mark.parametrize("kind", ["hog", "patches"])
def test_stacked_features_equal_each_images_own(kind):
    # The trainer samples all images at once; the run-time samples one. Both must agree.
    from d3dmm.builtin import builtin_model
    from d3dmm.cascade import Cascade

    model = builtin_model()
    cascade = Cascade(10, model.defined_landmarks, [], 64, 0.3, 4, 2, kind)
    constants = cascade.prepare(model)
    rng = np.random.default_rng(3)
    images = rng.random((5, 64, 64))
    params = np.column_stack([rng.normal(0, 1, (5, 10)), np.log(0.3) + rng.normal(0, 0.05, 5),
                              rng.normal(0, 0.2, (5, 3)), 32 + rng.normal(0, 3, (5, 2))])
    lms = rng.normal(32, 10, (5, len(cascade.landmarks), 2))
    lms[0, 3] = np.nan  # a landmark the detector did not give
    sources = [cascade.feature_image(im, compact=True) for im in images]
    stack = FeatureStack.empty(kind, 5, (64, 64))
    for i, source in enumerate(sources):
        stack.add(i, source)
    got = cascade.features(stack[1:], constants, params[1:], lms[1:])
    want = np.array([cascade.features(s, constants, p, lm) for s, p, lm in zip(sources[1:], params[1:], lms[1:])])
    assert got.shape == want.shape == (4, len(cascade.landmarks) * (4 if kind == "patches" else 36) + 2 * len(cascade.landmarks))
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.count_nonzero(want[:, : -2 * len(cascade.landmarks)]) > 0.5 * want[:, : -2 * len(cascade.landmarks)].size  # the points fall on the images
    np.testing.assert_allclose(cascade.features(stack[:1], constants, params[:1], lms[:1])[0],
                               cascade.features(sources[0], constants, params[0], lms[0]), atol=1e-12)


def test_stack_refuses_an_image_of_another_size():
    stack = FeatureStack.empty("hog", 2, (64, 64))
    with pytest.raises(ValueError, match=r"feature stack: image 1 is \(32, 64\), expected \(64, 64\)"):
        stack.add(1, HogImage(np.zeros((32, 64))))
