"""Property-based tests of every parser and loader: random and mutated inputs.

The only allowed outcomes are a valid result or a ``ValueError`` (the project's error type
for bad input) whose message names the file. ``D3DMM_FUZZ_EXAMPLES`` sets the examples per
loader: a few dozen in ``make test`` (derandomised, so CI is repeatable), 10000 with
``D3DMM_FUZZ_EXAMPLES=10000`` for a nightly run (random).
"""

import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

EXAMPLES = int(os.environ.get("D3DMM_FUZZ_EXAMPLES", "40"))
LONG = EXAMPLES > 1000
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not LONG, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def outcome(load, path):
    """Run ``load(path)``: a result, or a ValueError naming the file (anything else fails)."""
    try:
        return load(path)
    except ValueError as exc:
        assert str(path) in str(exc), f"the error does not name the file: {exc}"
        return None


# -- mutations -----------------------------------------------------------------------
@st.composite
def byte_edits(draw, size):
    """A few edits of a file of ``size`` bytes: bytes flipped, inserted or deleted, or the file
    cut short. Drawn as edits, not as the edited bytes: hypothesis keeps what it draws, and a
    fitter file's copies would add up to gigabytes over a long run."""
    edits, n = [], size
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        at = draw(st.integers(0, max(n - 1, 0)))
        if kind == "flip":
            arg = draw(st.integers(1, 255))
        elif kind == "insert":
            arg = draw(st.binary(min_size=1, max_size=16))
            n += len(arg)
        elif kind == "delete":
            arg = draw(st.integers(1, 16))
            n -= max(0, min(at + arg, n) - at)
        else:
            arg, n = None, at
        edits.append((kind, at, arg))
    return edits


def apply_byte_edits(data, edits):
    """``data`` with :func:`byte_edits`' edits applied."""
    out = bytearray(data)
    for kind, at, arg in edits:
        if kind == "flip" and out:
            out[min(at, len(out) - 1)] ^= arg
        elif kind == "insert":
            out[at:at] = arg
        elif kind == "delete":
            del out[at : at + arg]
        elif kind == "truncate":
            del out[at:]
    return bytes(out)


def byte_mutations(data):
    """``data`` with a few bytes flipped, inserted or deleted, or cut short."""
    return byte_edits(len(data)).map(lambda edits: apply_byte_edits(data, edits))


def file_bytes(valid):
    return st.one_of(st.binary(max_size=2000), byte_mutations(valid))


SHAPES = st.lists(st.integers(0, 5), min_size=0, max_size=3).map(tuple)
DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.uint8, np.bool_, "U3"])


@st.composite
def array_values(draw, like=None):
    """A random array: random dtype and shape, or (when ``like`` is given) its shape with
    special values or its dtype changed."""
    if like is not None and draw(st.booleans()):
        a = np.array(like, copy=True)
        if a.dtype.kind == "f" and a.size:
            a.reshape(-1)[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300]))
            return a
        try:
            return a.astype(draw(st.sampled_from([np.float64, np.int64, np.bool_, "U3"])))
        except ValueError:  # text that is no number
            return a.astype("U3")
    dtype = draw(DTYPES)
    shape = draw(SHAPES)
    n = int(np.prod(shape)) if shape else 1
    if dtype == "U3":
        return np.array(draw(st.lists(st.text(max_size=3), min_size=n, max_size=n)), dtype="U3").reshape(shape)
    values = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=n, max_size=n))
    with np.errstate(invalid="ignore", over="ignore"):
        return np.nan_to_num(np.array(values), nan=0, posinf=1, neginf=-1).astype(dtype).reshape(shape) \
            if np.dtype(dtype).kind in "iub" else np.array(values, dtype=dtype).reshape(shape)


@st.composite
def npz_mutations(draw, arrays):
    """The fields of a valid ``.npz`` with one to three of them dropped, replaced or added."""
    out = dict(arrays)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(out) + ["extra"]))
        action = draw(st.sampled_from(["drop", "replace", "replace"]))
        if action == "drop" and key in out:
            del out[key]
        elif key.endswith("meta") and key in out and out[key].dtype.kind == "U" and draw(st.booleans()):
            try:
                document = json.loads(str(out[key]))
            except ValueError:
                document = None
            out[key] = np.array(json.dumps(draw(json_mutation(document))))
        else:
            out[key] = draw(array_values(out.get(key)))
    return out


JSON = st.recursive(st.none() | st.booleans() | st.integers(-10, 10**6) | st.floats() | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                    max_leaves=12)


@st.composite
def json_mutation(draw, value):
    """A JSON document: ``value`` with one key or item, at any depth, replaced or dropped."""
    if isinstance(value, dict) and value and draw(st.integers(0, 3)):
        key = draw(st.sampled_from(sorted(value)))
        out = dict(value)
        if draw(st.integers(0, 4)) == 0:
            del out[key]
        else:
            out[key] = draw(json_mutation(value[key]))
        return json.dumps(out) if value is not None and draw(st.integers(0, 9)) == 0 else out
    if isinstance(value, list) and value and draw(st.integers(0, 3)):
        i = draw(st.integers(0, len(value) - 1))
        out = list(value)
        out[i] = draw(json_mutation(value[i]))
        return out
    return draw(JSON)


def _write(folder, name, data):
    path = Path(folder) / Path(name).name
    path.write_bytes(data)
    return path


def _write_npz(folder, name, arrays):
    path = Path(folder) / Path(name).name
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _fields(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


# -- reference files ---------------------------------------------------------------
@pytest.fixture(scope="module")
def files(small_model, tmp_path_factory):
    from d3dmm.training.config import Config
    from d3dmm.io.frgc import write_abs
    from d3dmm.io.model_io import save_model_npz
    from d3dmm.core.pose import WeakPerspectivePose
    from d3dmm.io.pts import write_pts
    from d3dmm.io.targets import Target, save_target
    from d3dmm.training.synth import synthesize
    from d3dmm.training.train import load_training_set, train_fitter

    root = tmp_path_factory.mktemp("fuzz")
    config = Config()
    config.data.identities, config.data.samples_per_identity = 10, 1
    config.data.height, config.data.width, config.data.pixels_per_mm = 120, 160, 0.45
    synthesize(config, root / "ds", model=small_model, progress=False)
    save_model_npz(small_model, root / "model.npz")
    n = small_model.n_vertices
    save_target(Target(np.zeros((n, 3)), np.ones(n, bool), np.zeros(small_model.n_components),
                       WeakPerspectivePose(0.0, np.zeros(3), 1.0, 2.0, 3.0), {"identity": "id00000"}),
                root / "target.npz")
    samples, targets = load_training_set(root / "ds", progress=False)
    config.cascade.stages = config.cascade.detector_stages = 1
    config.cascade.augmentations = config.cascade.detector_perturbations = 1
    fitter, _ = train_fitter(small_model, samples, targets, config.cascade, progress=False)
    fitter.save(root / "fitter.npz")
    write_pts(root / "a.pts", np.arange(136, dtype=float).reshape(68, 2))
    write_abs(root / "a.abs", np.array([[True, False], [True, True]]), np.arange(12.0).reshape(2, 2, 3))
    from PIL import Image

    Image.fromarray(np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)).save(root / "a.png")
    Image.fromarray(np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)).save(root / "a.jpg", quality=80)
    return root


# -- .npz loaders ------------------------------------------------------------------
def _npz_case(files, name, load):
    valid = files / name
    arrays = _fields(valid)

    @FUZZ
    @given(data=st.data())
    def case(data):
        with tempfile.TemporaryDirectory() as folder:
            if data.draw(st.booleans()):
                raw = valid.read_bytes()
                blob = (data.draw(st.binary(max_size=2000)) if data.draw(st.booleans())
                        else apply_byte_edits(raw, data.draw(byte_edits(len(raw)))))
                path = _write(folder, name, blob)
            else:
                path = _write_npz(folder, name, data.draw(npz_mutations(arrays)))
            outcome(load, path)

    case()


def test_sample_files(files):
    from d3dmm.io.sample import load_sample

    _npz_case(files, "ds/samples/000000.npz", load_sample)


def test_model_files(files):
    from d3dmm.io.models import load_model

    _npz_case(files, "model.npz", load_model)


def test_target_files(files):
    from d3dmm.io.targets import load_target

    _npz_case(files, "target.npz", load_target)


def test_fitter_files(files):
    from d3dmm.fit.fitter import Fitter

    _npz_case(files, "fitter.npz", Fitter.load)


# -- text formats ----------------------------------------------------------------
def _text_case(files, name, load, alphabet=None):
    valid = (files / name).read_bytes()
    text = (st.text(max_size=300) if alphabet is None else st.text(alphabet=alphabet, max_size=300)).map(str.encode)

    @FUZZ
    @given(data=st.one_of(text, file_bytes(valid)))
    def case(data):
        with tempfile.TemporaryDirectory() as folder:
            outcome(load, _write(folder, name, data))

    case()


def test_pts_files(files):
    from d3dmm.io.pts import read_pts

    _text_case(files, "a.pts", read_pts, alphabet="0123456789.-+e nan{}:_version\n")
    _text_case(files, "a.pts", lambda p: read_pts(p, allow_nan=True))


def test_abs_files(files):
    from d3dmm.io.frgc import read_abs

    _text_case(files, "a.abs", read_abs, alphabet="0123456789.-e rowscolumnpixels(flagXYZ):\n")


def test_landmark_mappings(files):
    from d3dmm.io.model_io import read_landmark_mapping

    (files / "m.toml").write_text("[landmark_mappings]\n1 = 0\n37 = 5\n\"68\" = 99\n")
    _text_case(files, "m.toml", lambda p: read_landmark_mapping(p, 100), alphabet='[]_landmrkpig"=0123456789 +-.\n')


def test_region_files(files):
    from d3dmm.io.model_io import read_region_file

    (files / "r.json").write_text('{"face": [0, 1, 2], "eyes": [5]}')
    _text_case(files, "r.json", lambda p: read_region_file(p, 100), alphabet='{}[]":,0123456789 facey-.e')


def test_settings_files(files):
    from d3dmm.io.dataset import read_settings

    (files / "settings.json").write_text(json.dumps({"data": "x", "model": "ab", "registration": {"a": [1, 2.5]}}))
    _text_case(files, "settings.json", read_settings, alphabet='{}[]":,0123456789 datmoelrgisn-.e')


TOML_VALUES = st.one_of(st.integers(-10**9, 10**9), st.floats(), st.booleans(), st.text(max_size=6),
                        st.lists(st.one_of(st.integers(-5, 5), st.floats(-5, 5), st.text(max_size=3)), max_size=3))


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(str(v), repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


@st.composite
def config_texts(draw):
    """Known sections and keys with random values, and some unknown ones."""
    from d3dmm.training.config import Config

    sections = Config().to_dict()
    lines = []
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from(sorted(sections) + ["nope"]))
        keys = sorted(sections.get(section, {"x": 0}))
        lines.append(f"[{section}]")
        for key in draw(st.lists(st.sampled_from(keys + ["unknown_key"]), min_size=1, max_size=3, unique=True)):
            lines.append(f"{key} = {_toml_value(draw(TOML_VALUES))}")
    return "\n".join(lines) + "\n"


def test_toml_configs():
    from d3dmm.training.config import load_config

    valid = b"[data]\nidentities = 4\nyaw_deg = 20.0\n[cascade]\nlambdas = [1.0, 10.0]\n"

    @FUZZ
    @given(data=st.one_of(config_texts().map(str.encode), file_bytes(valid), st.text(max_size=200).map(str.encode)))
    def case(data):
        with tempfile.TemporaryDirectory() as folder:
            outcome(load_config, _write(folder, "c.toml", data))

    case()


def test_manifests(files):
    from d3dmm.io.dataset import Dataset

    manifest = json.loads((files / "ds" / "manifest.json").read_text())

    @FUZZ
    @given(data=st.one_of(json_mutation(manifest).map(lambda v: json.dumps(v).encode()),
                          file_bytes(json.dumps(manifest).encode())))
    def case(data):
        with tempfile.TemporaryDirectory() as folder:
            path = _write(folder, "manifest.json", data)
            try:
                Dataset(folder).sample_paths()
            except ValueError as exc:
                assert str(path) in str(exc), exc

    case()


# -- images ----------------------------------------------------------------------
@st.composite
def image_files(draw):
    """Pillow images of random mode, size and format."""
    from PIL import Image

    mode = draw(st.sampled_from(["L", "RGB", "RGBA", "P", "1", "I;16", "I", "F", "CMYK", "LA"]))
    w, h = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    fmt = draw(st.sampled_from(["PNG", "JPEG", "TIFF", "BMP", "PPM", "GIF", "WEBP"]))
    im = Image.new(mode, (w, h))
    buf = io.BytesIO()
    try:
        im.save(buf, format=fmt)
    except (OSError, ValueError, KeyError):
        buf = io.BytesIO()
        im.convert("RGB").save(buf, format="PNG")
    return buf.getvalue()


def test_image_files(files):
    from d3dmm.fit.canonical import check_image
    from d3dmm.io.image_io import check_image_file, read_image

    valid = [(files / "a.png").read_bytes(), (files / "a.jpg").read_bytes()]

    @FUZZ
    @given(data=st.one_of(image_files(), st.sampled_from(valid).flatmap(file_bytes), st.binary(max_size=500)),
           name=st.sampled_from(["x.png", "x.jpg", "x.tif", "x"]))
    def case(data, name):
        with tempfile.TemporaryDirectory() as folder:
            path = _write(folder, name, data)
            if outcome(lambda p: check_image_file(p, max_pixels=10**6), path) is None:
                return
            image = outcome(read_image, path)
            if image is not None:
                assert image.dtype == np.uint8 and image.ndim in (2, 3)
                if min(image.shape[:2]) >= 8:
                    check_image(image)

    case()
