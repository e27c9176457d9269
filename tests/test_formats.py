"""File formats: round trips and the bad-input errors that name file and field."""

import gzip
import json

import numpy as np
import pytest
import scipy.io

from d3dmm.training.config import load_config
from d3dmm.io.frgc import read_abs, read_frgc_sample, write_abs
from d3dmm.io.model_io import load_bfm2009, load_bfm2017, load_model_npz, read_landmark_mapping, save_model_npz
from d3dmm.io.models import load_model
from d3dmm.io.pts import read_pts, write_pts
from d3dmm.io.sample import Sample, load_sample, save_sample


def _sample(h=20, w=30, rng=None):
    rng = rng or np.random.default_rng(0)
    points = np.zeros((h, w, 3), np.float32)
    points[..., 0], points[..., 1] = np.meshgrid(np.arange(w), np.arange(h))
    points[..., 2] = 1000 + rng.normal(size=(h, w))
    points[:3] = np.nan
    lm = rng.uniform(0, 20, (68, 2)).astype(np.float32)
    lm[:5] = np.nan
    return Sample(image=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), points=points, landmarks=lm,
                  landmarks_visible=np.isfinite(lm[:, 0]), identity="s01", pixels_per_mm=1.0,
                  pose=np.arange(7.0), alpha=np.ones(4), vertices=np.ones((6, 3)))


def _resave(path, **changes):
    with np.load(path, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)


# --- samples ---------------------------------------------------------------

def test_sample_round_trip(tmp_path):
    s = _sample()
    save_sample(s, tmp_path / "a.npz")
    t = load_sample(tmp_path / "a.npz")
    np.testing.assert_array_equal(t.image, s.image)
    np.testing.assert_array_equal(t.points, s.points)
    np.testing.assert_array_equal(t.landmarks, s.landmarks)
    assert t.identity == "s01" and t.pixels_per_mm == 1.0
    np.testing.assert_array_equal(t.pose, s.pose)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"image": None}, "missing field 'image'"),
        ({"image": np.zeros((20, 30, 3), np.float32)}, "field 'image' has dtype float32"),
        ({"points": np.zeros((20, 31, 3), np.float32)}, r"field 'points' has shape \(20, 31, 3\)"),
        ({"depth": np.zeros((20, 30), np.float32)}, "field 'depth' differs from points"),
        ({"landmarks": np.zeros((67, 2), np.float32)}, r"field 'landmarks' has shape \(67, 2\)"),
        ({"landmarks_visible": np.zeros(68, np.int8)}, "field 'landmarks_visible' has dtype int8"),
        ({"format_version": np.array(99)}, "format_version' is 99"),
        ({"pose": np.array([np.nan] * 7)}, "field 'pose' has non-finite values"),
        ({"meta": np.array("{not json")}, "field 'meta': not a readable JSON string"),
    ],
)
def test_bad_sample_fields(tmp_path, change, message):
    path = tmp_path / "s.npz"
    save_sample(_sample(), path)
    _resave(path, **change)
    with pytest.raises(ValueError, match=message) as info:
        load_sample(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    "change, message",
    [
        (None, None),
        ({"image": None}, "missing field 'image'"),
        ({"image": np.zeros((20, 30), np.uint16)}, r"field 'image' must be \(H, W\) or \(H, W, 3\) uint8"),
        ({"landmarks": np.zeros((67, 2), np.float32)}, r"field 'landmarks' has shape \(67, 2\)"),
        ({"format_version": np.array(99)}, "format_version' is 99"),
    ],
)
def test_training_reads_image_and_landmarks_only(tmp_path, change, message):
    from d3dmm.io.sample import load_image_and_landmarks

    path = tmp_path / "s.npz"
    s = _sample()
    save_sample(s, path)
    if change is None:
        image, landmarks, identity = load_image_and_landmarks(path)
        np.testing.assert_array_equal(image, s.image)
        np.testing.assert_array_equal(landmarks, s.landmarks)
        assert identity == "s01"
        return
    _resave(path, **change)
    with pytest.raises(ValueError, match=message) as info:
        load_image_and_landmarks(path)
    assert str(path) in str(info.value)


def test_all_invalid_depth_and_truncated_file(tmp_path):
    path = tmp_path / "s.npz"
    save_sample(_sample(), path)
    nan = np.full((20, 30, 3), np.nan, np.float32)
    _resave(path, points=nan, depth=nan[..., 2])
    with pytest.raises(ValueError, match="field 'depth' has no valid pixel"):
        load_sample(path)
    save_sample(_sample(), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable .npz file"):
        load_sample(path)


def test_pickled_object_field_is_refused(tmp_path):
    path = tmp_path / "s.npz"
    save_sample(_sample(), path)
    _resave(path, identity=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="not a readable .npz file"):
        load_sample(path)


# --- FRGC ------------------------------------------------------------------

@pytest.mark.parametrize("name", ["scan.abs", "scan.abs.gz"])
def test_abs_round_trip_exact(tmp_path, name):
    rng = np.random.default_rng(2)
    flags = rng.random((12, 16)) > 0.3
    xyz = rng.normal(size=(12, 16, 3)) * 100
    write_abs(tmp_path / name, flags, xyz)
    got_flags, got = read_abs(tmp_path / name)
    np.testing.assert_array_equal(got_flags, flags)
    np.testing.assert_array_equal(got[flags], xyz[flags])
    assert np.isnan(got[~flags]).all()


def test_frgc_sample(tmp_path):
    import cv2

    h, w = 12, 16
    ys, xs = np.mgrid[0:h, 0:w]
    xyz = np.stack([xs * 0.5, -ys * 0.5, -(1000 + xs * 0.1)], axis=-1).astype(float)
    flags = np.ones((h, w), bool)
    flags[0, 0] = False
    write_abs(tmp_path / "04201d123.abs", flags, xyz)
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0] = 200  # red in RGB
    cv2.imwrite(str(tmp_path / "04201d123.ppm"), image[..., ::-1])
    s = read_frgc_sample(tmp_path / "04201d123.abs", tmp_path / "04201d123.ppm")
    assert s.identity == "04201"
    assert s.pixels_per_mm == pytest.approx(2.0)
    assert s.image[0, 0, 0] == 200 and s.image[0, 0, 2] == 0
    # Camera frame: y down, z into the scene.
    np.testing.assert_allclose(s.points[2, 3], [1.5, 1.0, 1000.3], rtol=1e-6)
    assert np.isnan(s.depth[0, 0])
    cv2.imwrite(str(tmp_path / "small.ppm"), image[:5])
    with pytest.raises(ValueError, match="must match pixel for pixel"):
        read_frgc_sample(tmp_path / "04201d123.abs", tmp_path / "small.ppm")


@pytest.mark.parametrize(
    "text, message",
    [
        ("12 rows\n", "truncated header"),
        ("twelve rows\n16 columns\npixels (flag X Y Z):\n1 2", "header line 1"),
        ("2 rows\n2 columns\npixels (flag X Y Z):\n1 1 1 1\n0 0 0 0\n0 0 0 0\n", "expected 16 values"),
        ("1 rows\n1 columns\npixels (flag X Y Z):\n1\nabc\n0\n0\n", "not a number"),
    ],
)
def test_bad_abs(tmp_path, text, message):
    path = tmp_path / "bad.abs"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        read_abs(path)
    assert str(path) in str(info.value)


def test_truncated_gzip_abs(tmp_path):
    path = tmp_path / "bad.abs.gz"
    payload = gzip.compress(b"2 rows\n2 columns\npixels (flag X Y Z):\n" + b"1 " * 400)
    path.write_bytes(payload[: len(payload) // 2])
    with pytest.raises(ValueError, match="not a readable .abs file"):
        read_abs(path)


# --- .pts ------------------------------------------------------------------

def test_pts_round_trip_exact(tmp_path):
    pts = np.random.default_rng(3).uniform(0, 640, (68, 2)).astype(np.float32).astype(float)
    write_pts(tmp_path / "a.pts", pts)
    np.testing.assert_array_equal(read_pts(tmp_path / "a.pts"), pts)
    text = (tmp_path / "a.pts").read_text()
    assert text.startswith("version: 1\nn_points: 68\n{\n")
    # 1-based on disk.
    assert float(text.split("\n")[3].split()[0]) == pts[0, 0] + 1


@pytest.mark.parametrize(
    "text, message",
    [
        ("version: 1\n{\n1 2\n}\n", "missing header field 'n_points'"),
        ("version: 1\nn_points: 3\n{\n1 2\n}\n", "n_points is 3 but 1 point lines follow"),
        ("version: 1\nn_points: 1\n{\n1 x\n}\n", "not two numbers"),
        ("version: 1\nn_points: 1\n{\n1 2\n", "missing"),
    ],
)
def test_bad_pts(tmp_path, text, message):
    path = tmp_path / "bad.pts"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_pts(path)


def test_pts_refuses_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN or infinite"):
        write_pts(tmp_path / "a.pts", np.full((68, 2), np.nan))


# --- models ----------------------------------------------------------------

def test_model_npz_round_trip(tmp_path, small_model):
    save_model_npz(small_model, tmp_path / "m.npz")
    m = load_model_npz(tmp_path / "m.npz")
    np.testing.assert_array_equal(m.basis, small_model.basis)
    np.testing.assert_array_equal(m.landmark_ids, small_model.landmark_ids)
    np.testing.assert_array_equal(m.regions["facial_component"], small_model.regions["facial_component"])
    np.testing.assert_array_equal(m.albedo_mean, small_model.albedo_mean)
    assert m.metadata == small_model.metadata
    assert load_model(tmp_path / "m.npz").n_vertices == small_model.n_vertices


def test_model_npz_bad_version_and_shape(tmp_path, small_model):
    path = tmp_path / "m.npz"
    save_model_npz(small_model, path)
    _resave(path, format_version=np.array(7))
    with pytest.raises(ValueError, match="format_version is 7; this d3dmm reads model format 1"):
        load_model_npz(path)
    save_model_npz(small_model, path)
    _resave(path, variances=np.ones(3))
    with pytest.raises(ValueError, match="field 'variances' has shape"):
        load_model_npz(path)


def _mapping(path, pairs):
    path.write_text("[landmark_mappings]\n" + "".join(f"{k} = {v}\n" for k, v in pairs))
    return path


def _bfm_like(small_model):
    """The small model in BFM's frame (y up, z toward the viewer) and micrometres."""
    signs = np.tile([1.0, -1.0, -1.0], small_model.n_vertices)
    mean_um = small_model.mean.reshape(-1) * signs * 1000
    basis = small_model.basis * signs[:, None]
    sd_um = small_model.std * 1000
    return mean_um, basis, sd_um


def test_bfm2009_loader(tmp_path, small_model):
    mean_um, basis, sd_um = _bfm_like(small_model)
    scipy.io.savemat(tmp_path / "01_MorphableModel.mat", {
        "shapeMU": mean_um[:, None], "shapePC": basis, "shapeEV": sd_um[:, None],
        "tl": (small_model.triangles + 1).astype(float),
    })
    ids = small_model.landmark_ids
    mapping = _mapping(tmp_path / "ibug_to_bfm.txt", [(k + 1, ids[k]) for k in range(17, 68)])
    regions = tmp_path / "regions.json"
    regions.write_text(json.dumps({"nose": [0, 1, 2]}))
    m = load_bfm2009(tmp_path / "01_MorphableModel.mat", mapping, regions)
    np.testing.assert_allclose(m.mean, small_model.mean, atol=1e-9)
    np.testing.assert_allclose(m.variances, small_model.variances, rtol=1e-9)
    np.testing.assert_array_equal(m.triangles, small_model.triangles)
    assert np.all(m.landmark_ids[:17] == -1) and np.all(m.landmark_ids[17:] == ids[17:])
    assert m.regions["nose"].sum() == 3
    np.testing.assert_allclose(m.instance(small_model.std[:3]), small_model.instance(small_model.std[:3]), atol=1e-9)


def test_bfm2017_loader(tmp_path, small_model):
    h5py = pytest.importorskip("h5py")
    mean_um, basis, sd_um = _bfm_like(small_model)
    with h5py.File(tmp_path / "bfm2017.h5", "w") as f:
        f["shape/model/mean"] = mean_um / 1000
        f["shape/model/pcaBasis"] = basis
        f["shape/model/pcaVariance"] = (sd_um / 1000) ** 2
        f["shape/representer/cells"] = small_model.triangles.T
    six = [30, 36, 39, 42, 45, 48]
    mapping = _mapping(tmp_path / "map.toml", [(k + 1, small_model.landmark_ids[k]) for k in six])
    m = load_bfm2017(tmp_path / "bfm2017.h5", mapping)
    np.testing.assert_allclose(m.mean, small_model.mean, atol=1e-9)
    assert m.defined_landmarks.tolist() == six
    with h5py.File(tmp_path / "broken.h5", "w") as f:
        f["shape/model/mean"] = mean_um
    with pytest.raises(ValueError, match="missing dataset 'shape/model/pcaBasis'"):
        load_bfm2017(tmp_path / "broken.h5", mapping)


def test_bfm_bad_inputs(tmp_path, small_model):
    mean_um, basis, sd_um = _bfm_like(small_model)
    good = {"shapeMU": mean_um[:, None], "shapePC": basis, "shapeEV": sd_um[:, None],
            "tl": (small_model.triangles + 1).astype(float)}
    mapping = _mapping(tmp_path / "map.toml", [(31, 5)])
    path = tmp_path / "m.mat"
    scipy.io.savemat(path, {k: v for k, v in good.items() if k != "shapeEV"})
    with pytest.raises(ValueError, match="missing field 'shapeEV'"):
        load_bfm2009(path, mapping)
    scipy.io.savemat(path, {**good, "shapeMU": good["shapeMU"] * 1e6})  # wrong units
    with pytest.raises(ValueError, match="wrong units"):
        load_bfm2009(path, mapping)
    scipy.io.savemat(path, {**good, "tl": good["tl"] - 1})
    with pytest.raises(ValueError, match="BFM 2009 triangles are 1-based"):
        load_bfm2009(path, mapping)
    scipy.io.savemat(path, good)
    with pytest.raises(ValueError, match="needs a landmark mapping file"):
        load_bfm2009(path, None)
    path.write_bytes(b"MATLAB garbage")
    with pytest.raises(ValueError, match="not a readable .mat file"):
        load_bfm2009(path, mapping)


@pytest.mark.parametrize(
    "body, message",
    [
        ("[other]\n1 = 2\n", r"missing table \[landmark_mappings\]"),
        ("[landmark_mappings]\n69 = 2\n", "outside the iBUG range 1..68"),
        ("[landmark_mappings]\n3 = 999999\n", "outside the model's vertex ids"),
        ("[landmark_mappings]\n3 = \"a\"\n", "expected an integer vertex id"),
        ("[landmark_mappings\n", "not valid TOML"),
    ],
)
def test_bad_landmark_mapping(tmp_path, body, message):
    path = tmp_path / "map.toml"
    path.write_text(body)
    with pytest.raises(ValueError, match=message) as info:
        read_landmark_mapping(path, 100)
    assert str(path) in str(info.value)


# --- config ----------------------------------------------------------------

@pytest.mark.parametrize(
    "body, message",
    [
        ("[data]\nidentitis = 3\n", r"\[data\] unknown key 'identitis'"),
        ("[data]\nidentities = \"ten\"\n", r"\[data\] identities: expected int, got str"),
        ("[data]\nprevies = true\n", "unknown key 'previes'"),
        ("[data]\nyaw_deg = true\n", "yaw_deg: expected float, got bool"),
        ("[modle]\npath = \"x\"\n", r"unknown section \[modle\]"),
        ("[data]\ndefects = \"some\"\n", "defects: expected one of"),
        ("[cascade]\nstagez = 5\n", r"\[cascade\] unknown key 'stagez'"),
        ("[cascade]\nlambdas = [1, \"a\"]\n", "lambdas: expected a list of numbers"),
        ("[data\n", "not valid TOML"),
        ("[data]\nheight = 1000000000\n", r"\[data\] height: expected a value in \[64, 8192\], got 1e\+09"),
        ("[data]\nyaw_deg = 400.0\n", r"\[data\] yaw_deg: expected a value in \[0, 90\], got 400"),
        ("[data]\npixels_per_mm = 1000.0\n", r"\[data\] pixels_per_mm: expected a value in \[0.05, 20\], got 1000"),
        ("[model]\nspacing_mm = 0.01\n", r"\[model\] spacing_mm: expected a value in \[0.5, 20\], got 0.01"),
        ("[registration]\nmax_normal_angle_deg = 720.0\n", r"max_normal_angle_deg: expected a value in \[0, 180\]"),
    ],
)
def test_bad_config(tmp_path, body, message):
    path = tmp_path / "c.toml"
    path.write_text(body)
    with pytest.raises(ValueError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_config_defaults_and_int_as_float(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[data]\nyaw_deg = 20\nidentities = 4\n")
    c = load_config(path)
    assert c.data.yaw_deg == 20.0 and isinstance(c.data.yaw_deg, float)
    assert c.data.identities == 4 and c.data.samples_per_identity == 3
    assert load_config(None).model.path == "builtin"


# --- meshes ----------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_export_keeps_vertex_order(tmp_path, small_model, suffix):
    import trimesh

    from d3dmm.io.mesh_io import export_mesh

    path = tmp_path / f"face{suffix}"
    export_mesh(path, small_model.mean, small_model.triangles, colors=small_model.albedo_mean)
    mesh = trimesh.load(path, process=False)
    np.testing.assert_allclose(mesh.vertices, small_model.mean, atol=1e-5)
    np.testing.assert_array_equal(mesh.faces, small_model.triangles)
    with pytest.raises(ValueError, match="unknown mesh type 'xyz'"):
        export_mesh(tmp_path / "face.xyz", small_model.mean, small_model.triangles)


def test_pts_with_undefined_landmarks_keeps_the_indices(tmp_path):
    pts = np.random.default_rng(4).uniform(0, 640, (68, 2))
    pts[:17] = np.nan
    with pytest.raises(ValueError, match="cannot be written to .pts"):
        write_pts(tmp_path / "a.pts", pts)
    write_pts(tmp_path / "a.pts", pts, allow_nan=True)
    with pytest.raises(ValueError, match="non-finite point coordinates"):
        read_pts(tmp_path / "a.pts")
    back = read_pts(tmp_path / "a.pts", allow_nan=True)
    np.testing.assert_allclose(back, pts, equal_nan=True)
    half = pts.copy()
    half[20, 0] = np.nan  # one coordinate only: not an undefined landmark
    with pytest.raises(ValueError, match="cannot be written"):
        write_pts(tmp_path / "b.pts", half, allow_nan=True)


def test_json_files_put_a_list_of_scalars_on_one_line_and_a_row_of_numbers_a_line(tmp_path):
    from d3dmm.io.fileio import write_json

    obj = {"b": {"alpha": [0.5, float("nan"), 2], "empty": [], "none": {}}, "a": [[1.0, 2.0], [3.0, None]],
           "c": [{"k": "], ["}, [1, [2]]], "s": "x"}
    write_json(tmp_path / "x.json", obj)
    text = (tmp_path / "x.json").read_text()
    assert json.loads(text) == {"a": [[1.0, 2.0], [3.0, None]], "b": {"alpha": [0.5, None, 2], "empty": [], "none": {}},
                                "c": [{"k": "], ["}, [1, [2]]], "s": "x"}
    assert text == ('{\n  "a": [\n    [1.0, 2.0],\n    [3.0, null]\n  ],\n'
                    '  "b": {\n    "alpha": [0.5, null, 2],\n    "empty": [],\n    "none": {}\n  },\n'
                    '  "c": [\n    {\n      "k": "], ["\n    },\n    [\n      1,\n      [2]\n    ]\n  ],\n'
                    '  "s": "x"\n}\n')
