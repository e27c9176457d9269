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


def test_the_streamed_dual_cascade_is_the_in_memory_one_exactly(small_model):
    # 10 identities x 6: 48 training rows < 204 features: the dual, from the same matrix.
    data = _training_set(small_model, 10, 6, seed=1)
    memory = _trainer(stream_above=None).fit(small_model, *data)
    streamed = _trainer(stream_above=0).fit(small_model, *data)
    _assert_same_cascade(streamed, memory, 0.0)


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
    # 10 samples x 11 parameters, two double arrays, and a megabyte to spare.
    need = (2 * 10 * 11 * 8 + 2**20) / 2**20
    message = (f"{tmp_path}: streamed training needs {need:.1f} MB of disk for its memory-mapped state, 0.5 MB free "
               "(free some, or pass the trainer another scratch_dir)")
    with pytest.raises(OSError, match=re.escape(message)):
        _trainer(stream_above=0, scratch_dir=tmp_path).fit(small_model, *data)


def test_a_sample_that_fails_to_read_is_named_and_training_stops(small_model, tmp_path):
    grays, *rest = _training_set(small_model, 5, 2)
    grays[7] = np.zeros(5)  # not an image
    with pytest.raises(ValueError, match=re.escape("training sample 7 (identity 'id3'): could not be read and "
                                                   "binned (")) as err:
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
