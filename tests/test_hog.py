import numpy as np
from skimage.feature import hog

from d3dmm.fit.hog import HogImage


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
