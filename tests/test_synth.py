import json
import shutil

import numpy as np
import pytest

from d3dmm.training.config import Config
from d3dmm.core.model import MorphableModel
from d3dmm.io.model_io import load_model_npz, save_model_npz
from d3dmm.render.renderer import MeshRenderer
from d3dmm.io.sample import load_sample
from d3dmm.training.faces import IdentitySource
from d3dmm.training.synth import synthesize


def _config(identities=3, per=2, **data):
    c = Config()
    c.data.identities, c.data.samples_per_identity = identities, per
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    for k, v in data.items():
        setattr(c.data, k, v)
    return c


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, small_model):
    out = tmp_path_factory.mktemp("ds") / "j1"
    manifest = synthesize(_config(), out, n_jobs=1, previews=True, model=small_model, progress=False)
    return out, manifest


def test_manifest_and_files(dataset):
    out, manifest = dataset
    assert manifest["n_samples"] == 6 and not manifest["failures"]
    assert [s["identity"] for s in manifest["samples"]] == ["id00000"] * 2 + ["id00001"] * 2 + ["id00002"] * 2
    assert json.loads((out / "manifest.json").read_text())["n_samples"] == 6
    assert len(list((out / "previews").glob("*.png"))) == 6
    assert (out / "model.npz").is_file()
    for s in manifest["samples"]:
        assert 0.03 <= s["invalid_fraction"] <= 0.45


def test_byte_identical_across_jobs(dataset, small_model, tmp_path):
    out, _ = dataset
    synthesize(_config(), tmp_path / "j2", n_jobs=2, model=small_model, progress=False)
    for f in sorted((out / "samples").glob("*.npz")):
        assert f.read_bytes() == (tmp_path / "j2" / "samples" / f.name).read_bytes(), f.name


def test_sample_ground_truth_is_consistent(dataset, small_model):
    out, _ = dataset
    model = load_model_npz(out / "model.npz")
    s = load_sample(out / "samples" / "000001.npz")
    assert s.is_synthetic and s.image.shape == (240, 320, 3) and s.image.dtype == np.uint8
    # The true vertices re-rendered give depth_complete.
    r = MeshRenderer(s.vertices, model.triangles).render(240, 320, s.pixels_per_mm, shade=False)
    both = r.mask & np.isfinite(s.depth_complete)
    assert np.abs(r.depth[both] - s.depth_complete[both]).max() < 1e-3
    # Valid depth is the complete depth plus about 0.3 mm of noise (and a few spikes).
    diff = (s.depth - s.depth_complete)[s.valid]
    assert 0.2 < np.median(np.abs(diff)) / 0.6745 < 0.4
    # landmarks_vertices are the projections of the true landmark vertices; the landmarks are
    # annotated (the default) near them.
    lm_px = s.vertices[model.landmark_ids, :2] * s.pixels_per_mm
    np.testing.assert_allclose(s.landmarks_vertices, lm_px, atol=1e-3)
    iod = np.linalg.norm(lm_px[36] - lm_px[45])
    assert 0.01 < np.linalg.norm(s.landmarks - lm_px, axis=1).mean() / iod < 0.15
    assert s.landmarks_visible.mean() > 0.8
    # alpha is the least-squares fit of the true (model-frame) shape.
    assert s.alpha.shape == (model.n_components,)


def test_model_floor_in_range(default_model):
    source = IdentitySource(default_model, seed=11, detail_mm=Config().data.detail_mm)
    floors = [source.identity(i).floor_rms_mm for i in range(5)]
    assert all(0.3 <= f <= 1.5 for f in floors), floors
    # Without the out-of-span detail the procedural test faces lie almost in the span.
    plain = IdentitySource(default_model, seed=11, detail_mm=0.0).identity(0).floor_rms_mm
    assert plain < floors[0]


def test_resume_keeps_existing_and_rebuilds_missing(dataset, small_model, tmp_path):
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    victim = copy / "samples" / "000003.npz"
    original = victim.read_bytes()
    victim.unlink()
    kept = copy / "samples" / "000000.npz"
    stamp = kept.stat().st_mtime_ns
    manifest = synthesize(_config(), copy, n_jobs=1, model=small_model, progress=False)
    assert victim.read_bytes() == original
    assert kept.stat().st_mtime_ns == stamp
    assert manifest["n_samples"] == 6
    with pytest.raises(ValueError, match="other \\[data\\] settings"):
        synthesize(_config(identities=4), copy, n_jobs=1, model=small_model, progress=False)


def test_hard_defects_lose_more(small_model, tmp_path):
    m = synthesize(_config(identities=2, per=2, defects="hard"), tmp_path / "hard", model=small_model, progress=False)
    fractions = [s["invalid_fraction"] for s in m["samples"]]
    assert all(0.3 <= f <= 0.5 for f in fractions), fractions


def test_other_model_with_fewer_landmarks(small_model, tmp_path):
    ids = small_model.landmark_ids.copy()
    ids[:17] = -1
    other = MorphableModel(small_model.mean, small_model.basis, small_model.variances, small_model.triangles, ids,
                           metadata={"source": "user"})
    save_model_npz(other, tmp_path / "user.npz")
    m = synthesize(_config(identities=2, per=1), tmp_path / "user", model=load_model_npz(tmp_path / "user.npz"),
                   model_source=str(tmp_path / "user.npz"), progress=False)
    assert not m["failures"]
    s = load_sample(tmp_path / "user" / "samples" / "000000.npz")
    assert np.isnan(s.landmarks[:17]).all() and np.isfinite(s.landmarks[17:]).all()
    assert 0.3 <= m["model_floor_rms_mm"] <= 1.5


def test_photometric_augmentation_is_seeded_and_stays_an_image():
    from d3dmm.training.photometric import augment

    gray = np.tile(np.linspace(0, 1, 128, dtype=np.float32), (128, 1))
    a = augment(gray, np.random.default_rng([0, 5]))
    b = augment(gray, np.random.default_rng([0, 5]))
    np.testing.assert_array_equal(a, b)
    assert a.shape == gray.shape and a.dtype == np.float32 and 0 <= a.min() and a.max() <= 1
    assert np.abs(a - gray).mean() > 0.01
    assert not np.array_equal(a, augment(gray, np.random.default_rng([0, 6])))
