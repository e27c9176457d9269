import numpy as np
from skimage.feature import hog

from d3dmm.fit.hog import HogImage, orientation_channels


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


def test_channels_do_not_depend_on_the_images_memory_alignment():
    # Vectorised kernels that round differently at an array's unaligned head made two identical
    # fits differ in the 8th digit (OpenCV's magnitude did); the binning must not.
    image = np.random.default_rng(2).random((96, 96)).astype(np.float32)
    reference = orientation_channels(image).copy()
    for offset in range(1, 16):
        buffer = np.empty(image.size + 16, np.float32)
        shifted = buffer[offset : offset + image.size].reshape(image.shape)
        shifted[...] = image
        np.testing.assert_array_equal(orientation_channels(shifted), reference)


def test_bins_follow_the_unsigned_orientation():
    # A pure horizontal ramp has gradient angle 0 (bin 0), a vertical one 90 degrees (bin 4), and
    # a ramp at 170 degrees lands in bin 8; magnitudes are the central differences' length.
    x = np.arange(32, dtype=np.float32)
    for angle, expected in ((0.0, 0), (90.0, 4), (170.0, 8), (-10.0, 8), (45.0, 2)):
        t = np.deg2rad(angle)
        image = 0.01 * (np.cos(t) * x[None, :] + np.sin(t) * x[:, None])
        channels = orientation_channels(image)[5:-5, 5:-5]
        assert np.all(channels.argmax(axis=-1) == expected), angle
        np.testing.assert_allclose(channels.sum(axis=-1), 0.02, rtol=1e-4)
