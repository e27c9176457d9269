"""The streamed cascade trainer (bounded memory) against the in-memory one, and its errors."""

import re

import numpy as np
import pytest

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.optim.descent import Streamed
from d3dmm.optim.ridge import Moments
from d3dmm.training import streaming
from d3dmm.training.cascade import CascadeTrainer
from d3dmm.training.config import load_config
from d3dmm.training.ridge import fit_stage


def _training_set(model, identities, per, seed=0):
    """Smooth random images, starts at disturbed poses, targets at the true ones, and the
    true landmarks (noisy) as the initial ones: what CascadeTrainer.fit takes."""
    rng = np.random.default_rng(seed)
    k = 5
    grays, starts, targets, lms, groups = [], [], [], [], []
    for ident in range(identities):
        image = rng.random((24, 32))
        image = np.kron(image, np.ones((8, 8)))  # 192 x 256, blocky: gradients everywhere
        alpha = model.sample_alpha(rng)[:k] / model.std[:k]
        for _ in range(per):
            truth = WeakPerspectivePose.from_euler(0.9 + 0.05 * rng.normal(), yaw=10 * rng.normal(),
                                                   pitch=5 * rng.normal(), roll=3 * rng.normal(),
                                                   tx=128 + 4 * rng.normal(), ty=96 + 4 * rng.normal())
            start = WeakPerspectivePose.from_vector(truth.vector + rng.normal(size=6) * [0.03, 0.05, 0.05, 0.05, 3, 3])
            lm = np.full((68, 2), np.nan)
            defined = model.defined_landmarks
            seen = truth.project(model.landmarks(alpha * model.std[:k])[defined])
            lm[defined] = seen + rng.normal(size=(len(defined), 2))
            grays.append(image)
            starts.append((np.zeros(k), start))
            targets.append((alpha, truth))
            lms.append(lm)
            groups.append(f"id{ident}")
    return grays, starts, targets, np.array(lms), groups


def _trainer(**kw):
    return CascadeTrainer(n_stages=3, n_shape=5, lambdas=(0.1, 10.0, 1000.0), features="patches", n_cells=1,
                          n_jobs=1, **kw)


def _assert_same_cascade(streamed, memory, rtol):
    assert len(streamed.cascade_.stages) == len(memory.cascade_.stages) >= 1
    for a, b in zip(streamed.cascade_.stages, memory.cascade_.stages):
        assert a.w.dtype == b.w.dtype == np.float32
        np.testing.assert_allclose(a.w, b.w, rtol=rtol, atol=rtol * np.abs(b.w).max())
        np.testing.assert_allclose(a.b, b.b, rtol=rtol, atol=rtol * np.abs(b.b).max())
    assert streamed.lambdas_ == memory.lambdas_


def test_the_streamed_primal_cascade_equals_the_in_memory_one(small_model, tmp_path):
    # 27 identities x 10: 220 training rows > 68 x 3 = 204 features, so both solve in the primal.
    data = _training_set(small_model, 27, 10)
    memory = _trainer(stream_above=None).fit(small_model, *data)
    streamed = _trainer(stream_above=0, scratch_dir=tmp_path).fit(small_model, *data)
    assert streamed.streamed_ and not memory.streamed_
    # Within single precision (the in-memory system is centred in single precision, the moments in double).
    _assert_same_cascade(streamed, memory, 1e-5)
    for a, b in zip(streamed.stage_errors_, memory.stage_errors_):
        assert a["held_out"] == pytest.approx(b["held_out"], rel=1e-5)
        assert a["train"] == pytest.approx(b["train"], rel=1e-5)
    assert list(tmp_path.iterdir()) == []  # the memory-mapped state is gone


class _Counted(list):
    """A list of images that counts the reads."""

    reads = 0

    def __getitem__(self, i):
        self.reads += 1
        return super().__getitem__(i)


def test_the_streamed_dual_cascade_is_the_in_memory_one_exactly(small_model):
    # 10 identities x 6: 48 training rows < 204 features: the dual, from the same matrix.
    grays, *rest = _training_set(small_model, 10, 6, seed=1)
    memory = _trainer(stream_above=None).fit(small_model, grays, *rest)
    counted = _Counted(grays)
    streamed = _trainer(stream_above=0).fit(small_model, counted, *rest)
    _assert_same_cascade(streamed, memory, 0.0)
    # A pass a stage, but each image read once: the canonical images are read back from the scratch file.
    assert len(streamed.cascade_.stages) >= 2 and counted.reads == len(grays) == 60


def test_the_accumulated_solve_equals_a_double_reference():
    rng = np.random.default_rng(0)
    n, d, m = 3000, 120, 4
    # Single-precision rows far from the origin, as HOG's (all positive): the shift keeps the sums exact.
    x = (5 + rng.normal(size=(n, d)) @ rng.normal(size=(d, d)) / 10).astype(np.float32)
    y = x.astype(np.float64) @ rng.normal(size=(d, m)) + rng.normal(size=(n, m))
    held = np.arange(n) >= 2400
    train_m, held_m = Moments(d, m), Moments(d, m)
    for start in range(0, n, 256):
        rows = slice(start, start + 256)
        train_m.add(x[rows][~held[rows]], y[rows][~held[rows]])
        held_m.add(x[rows][held[rows]], y[rows][held[rows]])
    lambdas, scale = [1e-2, 1.0, 100.0], np.ones(m)
    w, b, lam, errors = fit_stage(Streamed(train_m, held_m, None), None, None, None, lambdas, scale, per_target=True)
    xt, yt = x[~held].astype(np.float64), y[~held]
    xc, yc = xt - xt.mean(0), yt - yt.mean(0)
    reference_errors = []
    for value in lambdas:
        ref = np.linalg.solve(xc.T @ xc + value * np.eye(d), xc.T @ yc)
        ref_b = yt.mean(0) - xt.mean(0) @ ref
        reference_errors.append((((y[held] - x[held].astype(np.float64) @ ref - ref_b) / scale) ** 2).mean(axis=0))
    reference_errors = np.array(reference_errors)
    np.testing.assert_allclose(errors, reference_errors.mean(axis=1), rtol=1e-9)
    chosen = np.asarray(lambdas)[np.argmin(reference_errors, axis=0)]
    np.testing.assert_array_equal(lam, chosen)
    ref = np.column_stack([np.linalg.solve(xc.T @ xc + v * np.eye(d), xc.T @ yc[:, j]) for j, v in enumerate(chosen)])
    assert np.linalg.norm(w - ref) / np.linalg.norm(ref) < 1e-6
    np.testing.assert_allclose(b, yt.mean(0) - xt.mean(0) @ ref, rtol=1e-6)


def test_too_little_disk_is_refused_with_what_is_needed(small_model, tmp_path, monkeypatch):
    data = _training_set(small_model, 5, 2)
    monkeypatch.setattr(streaming.shutil, "disk_usage", lambda path: type("U", (), {"free": 2**19})())
    # 10 samples x 11 parameters, two double arrays; 10 canonical 128 px float32 images; and a megabyte to spare.
    need = (2 * 10 * 11 * 8 + 10 * 128 * 128 * 4 + 2**20) / 2**20
    message = (f"{tmp_path}: streamed training needs {need:.1f} MB of disk for its memory-mapped state and canonical "
               "images, 0.5 MB free (free some, or pass the trainer another scratch_dir)")
    with pytest.raises(OSError, match=re.escape(message)):
        _trainer(stream_above=0, scratch_dir=tmp_path).fit(small_model, *data)


def test_a_sample_that_fails_to_read_is_named_and_training_stops(small_model, tmp_path):
    grays, *rest = _training_set(small_model, 5, 2)
    grays[7] = np.zeros(5)  # not an image
    with pytest.raises(ValueError, match=re.escape("training sample 7 (identity 'id3'): could not be read and "
                                                   "warped (")) as err:
        _trainer(stream_above=0, scratch_dir=tmp_path).fit(small_model, grays, *rest)
    assert str(err.value).endswith("; training stopped")
    assert list(tmp_path.iterdir()) == []  # cleaned up on the way out


def test_stream_above_is_validated(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[cascade]\nstream_above = -1\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}: [cascade] stream_above: expected a sample count >= 0 "
                                                   "(0: always stream), got -1")):
        load_config(path)
    path.write_text("[cascade]\nstream_above = 0\n")
    assert load_config(path).cascade.stream_above == 0


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, small_model):
    """A small rendered data set (6 identities x 2 images, 120 x 160: small and fast)."""
    from d3dmm.training.config import Config
    from d3dmm.training.synth import synthesize

    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = 6, 2, 4
    c.data.height, c.data.width, c.data.pixels_per_mm = 120, 160, 0.45
    root = tmp_path_factory.mktemp("stream") / "ds"
    synthesize(c, root, model=small_model, progress=False)
    return root


def _small_config(**kw):
    from d3dmm.training.config import CascadeConfig

    return CascadeConfig(stages=2, augmentations=2, detector_stages=1, detector_perturbations=1, features="patches",
                         min_identities=2, min_samples=2, **kw)


def test_images_left_in_their_files_train_the_same_fitter(small_model, rendered):
    from d3dmm.training.images import StoredTrainingImage
    from d3dmm.training.train import TrainingImage, load_training_set, train_fitter

    held, targets = load_training_set(rendered, progress=False)
    stored, stored_targets = load_training_set(rendered, progress=False, hold_images=False)
    assert all(type(s) is TrainingImage for s in held) and all(type(s) is StoredTrainingImage for s in stored)
    assert all(np.array_equal(a.image, b.image) and np.array_equal(a.landmarks, b.landmarks, equal_nan=True)
               for a, b in zip(held, stored))
    a, _ = train_fitter(small_model, held, targets, _small_config(stream_above=None), progress=False)
    b, report = train_fitter(small_model, stored, stored_targets, _small_config(stream_above=0), progress=False)
    assert report["augmented_samples"] == 24 < len(b.cascade.stages[0].w)  # the dual, from the same rows
    assert len(a.cascade.stages) == len(b.cascade.stages) >= 1
    for x, y in [*zip(a.detector.stages, b.detector.stages), *zip(a.cascade.stages, b.cascade.stages)]:
        np.testing.assert_array_equal(x.w, y.w)
        np.testing.assert_array_equal(x.b, y.b)


def test_a_sample_file_that_no_longer_reads_is_named_mid_training(small_model, rendered, tmp_path):
    import shutil as sh

    from d3dmm.training.train import load_training_set, train_fitter

    copy = tmp_path / "ds"
    sh.copytree(rendered, copy)
    samples, targets = load_training_set(copy, progress=False, hold_images=False)
    broken = samples[5].path
    broken.write_bytes(b"not a sample")  # after loading: the detector's read of it fails
    with pytest.raises(ValueError, match=re.escape(str(broken))):
        train_fitter(small_model, samples, targets, _small_config(stream_above=0), progress=False)


def test_the_streamed_detector_is_the_in_memory_one(small_model, tmp_path):
    from d3dmm.training.detector import DetectorTrainer

    grays, _, _, lms, groups = _training_set(small_model, 12, 3, seed=2)
    grays, lms, groups = grays[::3], lms[::3], groups[::3]  # one image per identity
    fits = [DetectorTrainer(n_stages=2, perturbations=3, lambdas=(1.0, 100.0), n_cells=1, stream_above=above,
                            scratch_dir=tmp_path).fit(grays, lms, groups) for above in (None, 0)]
    memory, streamed = fits
    assert streamed.streamed_ and not memory.streamed_
    assert len(streamed.detector_.stages) == 2 and streamed.lambdas_ == memory.lambdas_
    for a, b in zip(streamed.detector_.stages, memory.detector_.stages):
        np.testing.assert_array_equal(a.w, b.w)  # the same rows (the dual's single precision), applied in double
    assert streamed.stage_errors_ == memory.stage_errors_
    assert list(tmp_path.iterdir()) == []
