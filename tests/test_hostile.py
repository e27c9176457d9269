"""A hostile user's and an unlucky operator's inputs, kept as a table so they stay fixed.

Each case runs a command in-process (``main``) or an API call and must end valid (exit 0, or
a result) or clear (one ``ValueError`` or one error line with exit 2 that contains the
expected text, which names the file, field, option or key). ``outcome`` sorts what happens
into valid / clear / unclear / silent / traceback / hang (a case still running after
``HANG_S`` seconds); only the first two pass. A few cases need a real process (signals, a
closed pipe) and run one. ``tally`` counts the outcomes of the whole table.
"""

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace

import numpy as np
import pytest

from d3dmm.cli.main import main

HANG_S = 20
MODEL_TOML = "[model]\nidentities = 10\nspacing_mm = 4.0\n"
CONFIG = (MODEL_TOML + "[data]\nidentities = 5\nsamples_per_identity = 2\nheight = 120\nwidth = 160\n"
          "pixels_per_mm = 0.5\n[cascade]\nstages = 1\naugmentations = 1\ndetector_stages = 1\n"
          "detector_perturbations = 1\n")


@dataclass
class Cli:
    code: int
    err: str


def cli(*args):
    """``d3dmm ARGS`` in-process: its exit code and stderr (an argparse error is exit 2 too)."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:
            code = exc.code
    return Cli(code, err.getvalue())


class _Hang(BaseException):
    pass


def _alarm(signum, frame):
    raise _Hang()


def outcome(case, w):
    """``(kind, text)``: what running ``case`` in the world ``w`` did."""
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    result = None
    try:
        result = case.run(w)
    except _Hang:
        return "hang", ""
    except ValueError as exc:
        error, text = True, str(exc)
    except Exception as exc:  # noqa: BLE001 - any other exception is the fault this table looks for
        return "traceback", f"{type(exc).__name__}: {exc}"
    else:
        error, text = False, ""
        if isinstance(result, Cli):
            text = result.err
            if "Traceback" in text:
                return "traceback", text
            error = result.code != 0
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    if case.expect is None:
        return ("unclear", text) if error else ("valid", text)
    if not error:
        return "silent", text
    # One line of the command's own (progress bars and argparse's usage aside).
    lines = [line for line in text.splitlines() if line.startswith("d3dmm")]
    clear = case.expect in text and (not isinstance(result, Cli) or len(lines) == 1 and result.code == case.code)
    return ("clear" if clear else "unclear"), text


@dataclass
class Case:
    name: str
    run: object
    expect: str | None  # None: valid; else a text the one error line must contain
    code: int = 2


# -- the world: one tiny data set, its fitter, another model ---------------------------------
@pytest.fixture(scope="module")
def w(tmp_path_factory):
    from d3dmm.io.builtin import build_builtin_model
    from d3dmm.io.model_io import save_model_npz
    from d3dmm.io.sample import load_sample
    from d3dmm.training.config import load_config
    from d3dmm.training.train import load_training_set, train_fitter

    root = tmp_path_factory.mktemp("hostile")
    (root / "c.toml").write_text(CONFIG)
    assert cli("synth", "--config", root / "c.toml", "--out", root / "ds").code == 0
    samples, targets = load_training_set(root / "ds", progress=False)
    from d3dmm.io.models import load_model

    model = load_model(root / "ds" / "model.npz")
    fitter, _ = train_fitter(model, samples, targets, load_config(root / "c.toml").cascade, progress=False)
    fitter.save(root / "fitter.npz")
    save_model_npz(build_builtin_model(seed=5, n_identities=10, spacing_mm=4.0), root / "other.npz")
    os.mkfifo(root / "fifo")
    (root / "adir").mkdir()
    sample = load_sample(root / "ds" / "samples" / "000000.npz")

    class World:
        pass

    world = World()
    world.root, world.model, world.fitter, world.sample = root, model, fitter, sample
    world.n = 0
    return world


def fresh(w, name="x"):
    """A new path under the world's folder."""
    w.n += 1
    return w.root / f"{name}{w.n}"


def text_file(w, text, name="f.toml"):
    path = fresh(w)
    path.mkdir()
    path = path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def config_case(body, expect):
    """``d3dmm synth --config`` of a config with ``body`` (before any work)."""
    return lambda w: cli("synth", "--config", text_file(w, body), "--out", fresh(w))


def synth_with(*options):
    return lambda w: cli("synth", "--config", w.root / "c.toml", "--out", fresh(w), *options)


def lc_with(*options):
    return lambda w: cli("learning-curve", "--config", w.root / "c.toml", "--out", fresh(w), *options)


def copied_ds(w):
    import shutil

    target = fresh(w, "ds")
    shutil.copytree(w.root / "ds", target)
    return target


def npz_fields(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def write_npz(w, arrays, name="f.npz"):
    path = fresh(w)
    path.mkdir()
    path = path / name
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def fitter_with(change):
    """``Fitter.load`` of the world's fitter with ``change(arrays, meta)`` applied."""

    def run(w):
        from d3dmm.fit.fitter import Fitter

        arrays = npz_fields(w.root / "fitter.npz")
        meta = json.loads(str(arrays["meta"]))
        change(arrays, meta)
        arrays["meta"] = np.array(json.dumps(meta))
        return Fitter.load(write_npz(w, arrays, "fitter.npz"))

    return run


def set_meta(path, value):
    def change(arrays, meta):
        *parents, last = path.split(".")
        obj = meta
        for p in parents:
            obj = obj[p]
        obj[last] = value

    return change


def set_array(name, value):
    def change(arrays, meta):
        arrays[name] = np.asarray(value)

    return change


def model_with(change):
    def run(w):
        from d3dmm.io.models import load_model

        arrays = npz_fields(w.root / "ds" / "model.npz")
        change(arrays)
        return load_model(write_npz(w, arrays, "model.npz"))

    return run


def deep_json(depth):
    return "[" * depth + "]" * depth


def mapping_case(body):
    def run(w):
        from d3dmm.io.model_io import read_landmark_mapping

        return read_landmark_mapping(text_file(w, "[landmark_mappings]\n" + body), 100)

    return run


def fit_case(call):
    """``call(fitter, image, landmarks, sample)`` with the world's fitter and first sample."""
    return lambda w: call(w.fitter, w.sample.image, w.sample.landmarks, w.sample)


def regions_case(text):
    return lambda w: cli("model", "--model", w.root / "ds" / "model.npz", "--regions", text_file(w, text, "r.json"))


def manifest_case(text):
    def run(w):
        from d3dmm.io.dataset import Dataset

        folder = fresh(w)
        folder.mkdir()
        (folder / "manifest.json").write_bytes(text if isinstance(text, bytes) else text.encode())
        return Dataset(folder)

    return run


# -- helpers of the cases --------------------------------------------------------------------
def _dangling(w):
    link = fresh(w, "link")
    link.symlink_to(w.root / "no" / "where")
    return link


def _fifo(w, name):
    folder = fresh(w)
    folder.mkdir()
    os.mkfifo(folder / name)
    return folder / name


def _load(folder):
    from d3dmm.io.dataset import Dataset

    return Dataset(folder)


def _dataset_with(w, change):
    folder = copied_ds(w)
    (folder / "manifest.json").unlink()
    change(folder)
    return folder


def _write(name, text):
    return lambda folder: (folder / name).write_text(text)


def _folder_with(w, name, text):
    folder = fresh(w)
    folder.mkdir()
    if text is None:
        os.mkfifo(folder / name)
    else:
        (folder / name).write_text(text)
    return folder


def _other_settings(w):
    from d3dmm.io.dataset import Dataset, manifest_fingerprint

    return json.dumps({"data": str((w.root / "ds").resolve()), "model": "0" * 16, "registration": {},
                       "data_manifest": manifest_fingerprint(Dataset(w.root / "ds").manifest)})


def _settings_race(w):
    """Run B records its settings while run A's appear (A got there between B's look and B's
    write): B must compare with A's, not write over them."""
    import d3dmm.io.dataset as dataset

    path = fresh(w, "race") / "settings.json"
    real = dataset.write_json

    def write_then_a_arrives(target, obj):
        real(target, obj)
        if not path.exists():
            real(path, {"seed": "A"})

    dataset.write_json = write_then_a_arrives
    try:
        dataset.guard_settings(path, {"seed": "B"}, "another run's settings")
    finally:
        dataset.write_json = real
        assert json.loads(path.read_text()) == {"seed": "A"}


def _assert_none(value):
    assert value is None


def _empty_region(name):
    def change(a):
        names = list(a["region_names"]) + [name]
        masks = np.concatenate([a["region_masks"], np.zeros((1, a["region_masks"].shape[1]), bool)])
        a.update(region_names=np.array(names), region_masks=masks)

    return change


def _sample_with(w, **fields):
    arrays = npz_fields(w.root / "ds" / "samples" / "000000.npz")
    arrays.update(fields)
    return write_npz(w, arrays, "s.npz")


def _target_with_meta(w, meta):
    from d3dmm.core.pose import WeakPerspectivePose
    from d3dmm.io.targets import Target, load_target, save_target

    n = w.model.n_vertices
    path = fresh(w, "t") / "t.npz"
    save_target(Target(np.zeros((n, 3)), np.ones(n, bool), np.zeros(3), WeakPerspectivePose(0.0), {"identity": "a"}), path)
    arrays = npz_fields(path)
    arrays["meta"] = np.array(meta)
    return load_target(write_npz(w, arrays, "t.npz"))


def _nan_written_as_null(w):
    from d3dmm.io.fileio import write_json

    path = fresh(w, "j")
    write_json(path, {"a": float("nan"), "b": [1.0, float("inf")]})
    def refuse(constant):
        raise AssertionError(f"{path}: {constant} is not JSON")

    assert json.loads(path.read_text(), parse_constant=refuse) == {"a": None, "b": [1.0, None]}


def _eye_line(landmarks):
    out = np.full((68, 2), np.nan)
    corners = [36, 39, 42, 45]  # the eye corners, level: a box of no height
    out[corners] = landmarks[corners]
    out[corners, 1] = landmarks[corners, 1].mean()
    return out


def _fold_round_trip(w):
    from d3dmm.io.fileio import write_json
    from d3dmm.training.crossval import _fold_rows

    path = fresh(w, "fold")
    write_json(path, {"samples": [{"sample": "a", "ours": {"face": 1.5, "face_complete": float("nan")}}]})
    rows = _fold_rows(path)
    assert rows[0]["sample"] == "a" and rows[0]["ours"]["face"] == 1.5 and np.isnan(rows[0]["ours"]["face_complete"])


def _interrupted(w, keep_model=True, swap=False):
    """A copy of the data set as a killed synth leaves it: samples, no manifest."""
    folder = copied_ds(w)
    (folder / "manifest.json").unlink()
    if not keep_model:
        (folder / "model.npz").unlink()
    if swap:
        samples = folder / "samples"
        (samples / "000000.npz").unlink()
        (samples / "000001.npz").rename(samples / "000000.npz")
    return folder


def _linked_sample(w):
    folder = copied_ds(w)
    target = folder / "samples" / "000002.npz"
    target.unlink()
    target.symlink_to(w.root / "ds" / "samples" / "000000.npz")
    return folder


def _while_locked(w, run):
    from d3dmm.io.lock import output_lock

    out = fresh(w, "locked")
    with output_lock(out, "d3dmm test"):
        return run(out)


def _stale_lock(w):
    out = fresh(w, "stale")
    out.mkdir()
    (out / ".lock").write_text("999999999 d3dmm synth\n")  # no such process, and no flock held
    result = cli("model", "--model", w.root / "ds" / "model.npz")
    from d3dmm.io.lock import output_lock

    with output_lock(out, "d3dmm test") as path:
        assert path.read_text().startswith(f"{os.getpid()} d3dmm test")
    return result


def _orphan_lock(w):
    import fcntl

    from d3dmm.io.lock import output_lock

    out = fresh(w, "orphan")
    out.mkdir()
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT)
    os.write(fd, b"999999999 d3dmm synth\n")
    fcntl.flock(fd, fcntl.LOCK_EX)  # still held: as by a worker that outlived its dead parent
    try:
        with output_lock(out, "d3dmm test") as path:
            assert path.read_text().startswith(f"{os.getpid()} ")
    finally:
        os.close(fd)


def _partial_removed(w):
    folder = copied_ds(w)
    partial = folder / "samples" / ".000001.npz.partial-abcd1234.npz"
    partial.write_bytes(b"half")
    kept = folder / "samples" / ".mine"
    kept.write_bytes(b"x")
    result = cli("synth", "--config", w.root / "c.toml", "--out", folder)
    assert result.code == 0 and not partial.exists() and kept.exists()


def _lock_released(w):
    folder = copied_ds(w)
    assert cli("synth", "--config", w.root / "c.toml", "--out", folder).code == 0
    assert not (folder / ".lock").exists()
    assert cli("synth", "--config", w.root / "c.toml", "--out", folder).code == 0


def _other_model_ds(w):
    folder = fresh(w, "ods")
    assert cli("synth", "--config", w.root / "c.toml", "--out", folder, "--model", w.root / "other.npz",
               "--identities", "1", "--samples-per-identity", "1").code == 0
    return folder


def _landmarks_set(name, i, value):
    def change(arrays, meta):
        a = arrays[name].astype(np.int64)
        if value == "dup":
            a[1] = a[0]
        else:
            a[i] = value
        arrays[name] = a

    return change


def _nan_in(name):
    def change(arrays, meta):
        a = arrays[name].astype(float)
        a.reshape(-1)[0] = np.nan
        arrays[name] = a

    return change


def _rms_cut(arrays, meta):
    meta["training"]["cascade_stage_errors"][-1]["held_out_rms"] = [1.0]


def _stage_cut(arrays, meta):
    name = next(k for k in sorted(arrays) if k.startswith("cascade/stage0/") and arrays[k].ndim == 2)
    arrays[name] = arrays[name][:-1]


def _bad_header(w, header, data=b""):
    import struct
    import zipfile

    from d3dmm.fit.fitter import Fitter

    path = fresh(w, "h")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("meta.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + data)
    return Fitter.load(path)


def _disk_full(w):
    import errno

    import d3dmm.io.fileio as fileio

    real = fileio.np.lib.format.write_array

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    fileio.np.lib.format.write_array = full
    try:
        out = fresh(w)
        out.mkdir()
        result = cli("model", "--model", w.root / "ds" / "model.npz", "--out", out / "m.npz")
        assert not [p for p in out.iterdir()], "a partial file was left"
        return result
    finally:
        fileio.np.lib.format.write_array = real


# -- the table ---------------------------------------------------------------------------------
CASES = [
    # Config files: where they are, what they hold.
    Case("config FIFO", lambda w: cli("synth", "--config", w.root / "fifo", "--out", fresh(w)),
         "fifo: is a FIFO (named pipe), expected a regular file"),
    Case("config /dev/zero", lambda w: cli("synth", "--config", "/dev/zero", "--out", fresh(w)),
         "/dev/zero: is a character device, expected a regular file"),
    Case("config /dev/urandom", lambda w: cli("synth", "--config", "/dev/urandom", "--out", fresh(w)),
         "/dev/urandom: is a character device"),
    Case("config directory", lambda w: cli("synth", "--config", w.root / "adir", "--out", fresh(w)),
         "adir: is a directory, expected a regular file"),
    Case("config missing", lambda w: cli("synth", "--config", w.root / "nope.toml", "--out", fresh(w)),
         "nope.toml: no such file"),
    Case("config nested 10000 deep", config_case("a = " + "[" * 10000 + "]" * 10000, None),
         "not a readable TOML file (nested deeper than 64 levels)"),
    Case("config nested 70 deep", config_case("a = " + "[" * 70 + "]" * 70, None),
         "not a readable TOML file (nested deeper than 64 levels)"),
    Case("config 17 MB", config_case("# " + "x" * (17 * 2**20) + "\n", None),
         "larger than 16777216 bytes, the most d3dmm reads of a TOML file"),
    Case("config not UTF-8", config_case(b"[data]\nseed = 1 # \xff\xfe\n", None), "not UTF-8"),
    Case("config not TOML", config_case("[data\n", None), "not valid TOML"),
    Case("config unknown section", config_case("[dta]\n", None), "unknown section [dta]"),
    Case("config unknown key", config_case("[data]\nidentitis = 2\n", None), "[data] unknown key 'identitis'"),
    Case("config section not a table", config_case("data = 3\n", None), "[data] must be a table"),
    Case("identities = 1e20", config_case("[data]\nidentities = 1e20\n", None),
         "[data] identities: expected int, got float"),
    Case("identities = 10**11", config_case("[data]\nidentities = 100000000000\n", None),
         "[data] identities: expected at most 100000, got 100000000000"),
    Case("identities = true", config_case("[data]\nidentities = true\n", None), "[data] identities: expected int"),
    Case("samples_per_identity = 1000", config_case("[data]\nsamples_per_identity = 1000\n", None),
         "[data] samples_per_identity: expected at most 100, got 1000"),
    Case("a million and more samples", config_case("[data]\nidentities = 100000\nsamples_per_identity = 11\n", None),
         "[data] identities * samples_per_identity: expected at most 1000000, got 1100000"),
    Case("[data] seed = -1", config_case("[data]\nseed = -1\n", None), "[data] seed: expected a seed in 0..2**63-1, got -1"),
    Case("[data] seed = 2**64", config_case("[data]\nseed = 18446744073709551616\n", None), "[data] seed"),
    Case("[model] seed = -1", config_case("[model]\nseed = -1\n", None), "[model] seed: expected a seed in 0..2**63-1"),
    Case("[cascade] seed = -1", config_case("[cascade]\nseed = -1\n", None), "[cascade] seed: expected a seed"),
    Case("[evaluation] seed = -1", config_case("[evaluation]\nseed = -1\n", None), "[evaluation] seed: expected a seed"),
    Case("[model] identities = 100000", config_case("[model]\nidentities = 100000\n", None),
         "[model] identities: expected at most 10000, got 100000"),
    Case("[model] identities = 2", config_case("[model]\nidentities = 2\n", None), "[model] identities: expected at least 3"),
    Case("[model] spacing_mm = 0.1", config_case("[model]\nspacing_mm = 0.1\n", None), "[model] spacing_mm: expected a value in"),
    Case("[model] components = -1", config_case("[model]\ncomponents = -1\n", None), "[model] components"),
    Case("augmentations = 10**6", config_case("[cascade]\naugmentations = 1000000\n", None),
         "[cascade] augmentations: expected at most 100, got 1000000"),
    Case("detector_perturbations = 10**6", config_case("[cascade]\ndetector_perturbations = 1000000\n", None),
         "[cascade] detector_perturbations: expected at most 100"),
    Case("stages = 1000", config_case("[cascade]\nstages = 1000\n", None), "[cascade] stages: expected at most 100"),
    Case("detector_stages = 0", config_case("[cascade]\ndetector_stages = 0\n", None), "[cascade] detector_stages"),
    Case("bootstrap = 10**9", config_case("[evaluation]\nbootstrap = 1000000000\n", None),
         "[evaluation] bootstrap: expected at most 100000, got 1000000000"),
    Case("folds = 1000", config_case("[evaluation]\nfolds = 1000\n", None), "[evaluation] folds: expected at most 100"),
    Case("folds = 1", config_case("[evaluation]\nfolds = 1\n", None), "[evaluation] folds: expected at least 2"),
    Case("lambda_samples = 10**9", config_case("[evaluation]\nlambda_samples = 1000000000\n", None),
         "[evaluation] lambda_samples: expected at most 100000"),
    Case("slow_subset = -1", config_case("[evaluation]\nslow_subset = -1\n", None), "[evaluation] slow_subset"),
    Case("fold_jobs = 10**6", config_case("[evaluation]\nfold_jobs = 1000000\n", None), "[evaluation] fold_jobs"),
    Case("depth_noise_mm = 1e300", config_case("[data]\ndepth_noise_mm = 1e300\n", None),
         "[data] depth_noise_mm: expected a value in [0, 10], got 1e+300"),
    Case("detail_mm = 1e9", config_case("[data]\ndetail_mm = 1e9\n", None), "[data] detail_mm: expected a value in [0, 10]"),
    Case("landmark_lambdas = [1e308]", config_case("[evaluation]\nlandmark_lambdas = [1e308]\n", None),
         "[evaluation] landmark_lambdas: expected positive values of at most 1e+12"),
    Case("eos_lambdas = [0.0]", config_case("[evaluation]\neos_lambdas = [0.0]\n", None), "[evaluation] eos_lambdas"),
    Case("cascade lambdas = [-1]", config_case("[cascade]\nlambdas = [-1.0]\n", None), "[cascade] lambdas"),
    Case("cascade lambdas = []", config_case("[cascade]\nlambdas = []\n", None), "[cascade] lambdas"),
    Case("height = 100000", config_case("[data]\nheight = 100000\n", None), "[data] height"),
    Case("width = 10", config_case("[data]\nwidth = 10\n", None), "[data] height/width: expected at least 64 px"),
    Case("yaw_deg = nan", config_case("[data]\nyaw_deg = nan\n", None), "[data] yaw_deg: expected a finite number"),
    Case("pixels_per_mm = inf", config_case("[data]\npixels_per_mm = inf\n", None), "[data] pixels_per_mm"),
    Case("landmarks = 'foo'", config_case("[data]\nlandmarks = \"foo\"\n", None), "[data] landmarks: expected one of"),
    Case("defects = 'all'", config_case("[data]\ndefects = \"all\"\n", None), "[data] defects"),
    Case("[mff] levels = [1000.0]", config_case("[mff]\nlevels = [1000.0, 2.0, 1.0]\n", None),
         "[mff] levels: expected whole numbers in 1..64"),
    Case("[mff] vertices = 10**9", config_case("[mff]\nvertices = 1000000000\n", None), "[mff] vertices: expected at most"),
    Case("[mff] levels and iterations differ", config_case("[mff]\nlevels = [1.0]\n", None), "[mff] levels and iterations"),
    Case("[cascade] start unknown", config_case("[cascade]\nstart = \"middle\"\n", None), "[cascade] start"),
    Case("[cascade] features unknown", config_case("[cascade]\nfeatures = \"sift\"\n", None), "[cascade] features"),
    Case("[evaluation] methods not strings", config_case("[evaluation]\nmethods = [1]\n", None),
         "[evaluation] methods: expected a list of strings"),
    Case("held_out_fraction = 1", config_case("[cascade]\nheld_out_fraction = 1.0\n", None), "[cascade] held_out_fraction"),
    Case("a valid config", lambda w: cli("model", "--config", text_file(w, MODEL_TOML), "--model",
                                         w.root / "ds" / "model.npz"), None),
    # Options.
    Case("--identities 0", synth_with("--identities", "0"), "--identities: expected at least 1, got 0"),
    Case("--identities 1e9", synth_with("--identities", "1e9"), "--identities: expected an integer, got '1e9'"),
    Case("--identities 10**9", synth_with("--identities", "1000000000"),
         "command line [data] identities: expected at most 100000, got 1000000000"),
    Case("--samples-per-identity 0", synth_with("--samples-per-identity", "0"), "--samples-per-identity: expected at least 1"),
    Case("--samples-per-identity 10**4", synth_with("--samples-per-identity", "10000"),
         "command line [data] samples_per_identity: expected at most 100"),
    Case("--seed -1", synth_with("--seed", "-1"), "--seed: expected at least 0, got -1"),
    Case("--seed x", synth_with("--seed", "x"), "--seed: expected an integer, got 'x'"),
    Case("-j 0", synth_with("-j", "0"), "-j/--jobs: expected at least 1"),
    Case("--sizes 1e9", lc_with("--sizes", "1e9"), "--sizes: expected comma-separated integers, got '1e9'"),
    Case("--sizes 10**9", lc_with("--sizes", "1000000000"),
         "learning curve sizes: expected training identity counts of at most 100000"),
    Case("--sizes 1,a", lc_with("--sizes", "1,a"), "--sizes: expected comma-separated integers"),
    Case("--sizes 1", lc_with("--sizes", "1"), "learning curve sizes: expected training identity counts of at least"),
    Case("--sizes 99999 plus test identities", lc_with("--sizes", "99999", "--test-identities", "100"),
         "learning curve (--sizes plus --test-identities): [data] identities: expected at most 100000"),
    Case("--test-identities 0", lc_with("--test-identities", "0"), "--test-identities: expected at least 1"),
    Case("--out a file", lambda w: cli("synth", "--config", w.root / "c.toml", "--out", w.root / "c.toml"),
         "is a file, expected a directory"),
    Case("--out dangling symlink (synth)", lambda w: cli("synth", "--out", _dangling(w)),
         "a symbolic link to"),
    Case("--out dangling symlink (train)", lambda w: cli("train", "--data", w.root / "ds", "--out", _dangling(w)),
         "which does not exist"),
    Case("model --out a directory", lambda w: cli("model", "--model", w.root / "ds" / "model.npz", "--out", w.root / "adir"),
         "is a directory, expected a file"),
    # Model files and their companions.
    Case("--model FIFO", lambda w: cli("model", "--model", w.root / "fifo"), "fifo: is a FIFO (named pipe), expected a model file"),
    Case("--model /dev/zero", lambda w: cli("model", "--model", "/dev/zero"), "/dev/zero: is a character device"),
    Case("--model a directory", lambda w: cli("model", "--model", w.root / "adir"), "adir: is a directory, expected a model file"),
    Case("--model missing", lambda w: cli("model", "--model", w.root / "gone.npz"), "gone.npz: no such file"),
    Case("--model FIFO named .mat", lambda w: cli("model", "--model", _fifo(w, "m.mat")), "m.mat: is a FIFO"),
    Case("--model unknown type", lambda w: cli("model", "--model", w.root / "c.toml"), "unknown model file type '.toml'"),
    Case("--landmarks FIFO", lambda w: cli("model", "--model", w.root / "ds" / "model.npz", "--landmarks", w.root / "fifo"),
         "fifo: is a FIFO"),
    Case("--landmarks '37' and '037'", lambda w: cli("model", "--model", w.root / "ds" / "model.npz", "--landmarks",
                                                     text_file(w, "[landmark_mappings]\n37 = 1\n\"037\" = 2\n")),
         "landmark_mappings keys '37' and '037' both name iBUG landmark 37"),
    Case("--regions FIFO", lambda w: cli("model", "--model", w.root / "ds" / "model.npz", "--regions", w.root / "fifo"),
         "fifo: is a FIFO"),
    Case("--regions nested 10000 deep", regions_case(deep_json(10000)),
         "not a readable JSON region file (nested deeper than 64 levels)"),
    Case("--regions a key twice", regions_case('{"eyes": [1], "eyes": [2]}'),
         "not a readable JSON region file (the key 'eyes' appears twice in one object)"),
    Case("--regions a list", regions_case("[1, 2]"), "expected a JSON object of region name to vertex ids"),
    Case("--regions ids out of range", regions_case('{"eyes": [100000]}'), "region 'eyes' has vertex ids outside"),
    Case("--regions ids not integers", regions_case('{"eyes": [1.5]}'), "region 'eyes' must be a list of integer"),
    Case("--regions an empty region", regions_case('{"eyes": []}'), "model region 'eyes': no vertex"),
    Case("--regions not JSON", regions_case("{"), "not a readable JSON region file"),
    Case("--regions valid", regions_case('{"eyes": [1, 2, 3]}'), None),
    Case("model metadata nested 100 deep", model_with(lambda a: a.update(metadata=np.array(deep_json(100)))),
         "field 'metadata': not a readable JSON string (nested deeper than 64 levels)"),
    Case("model metadata a key twice", model_with(lambda a: a.update(metadata=np.array('{"a": 1, "a": 2}'))),
         "the key 'a' appears twice"),
    Case("model with an empty facial_component", model_with(_empty_region("facial_component")),
         "model region 'facial_component': no vertex"),
    Case("model with degenerate triangles", model_with(lambda a: a.update(triangles=np.zeros_like(a["triangles"]))),
         "model triangles:"),
    Case("model triangles out of range", model_with(lambda a: a.update(triangles=a["triangles"] + 10**6)),
         "model triangles: vertex ids outside"),
    Case("model landmark_ids -2", model_with(lambda a: a.update(landmark_ids=np.full(68, -2))),
         "model landmark_ids: ids outside"),
    Case("model variances negative", model_with(lambda a: a.update(variances=-a["variances"])),
         "model variances: expected positive values"),
    Case("model mean in metres", model_with(lambda a: a.update(mean=a["mean"] / 1000)), "wrong units?"),
    Case("model mean NaN", model_with(lambda a: a["mean"].__setitem__((0, 0), np.nan)), "field 'mean' has non-finite"),
    Case("model format_version 9", model_with(lambda a: a.update(format_version=np.array(9))), "format_version is 9"),
    Case("model valid", model_with(lambda a: None), None),
    # Landmark mappings.
    Case("mapping '37' and '037'", mapping_case('37 = 1\n"037" = 2\n'),
         "landmark_mappings keys '37' and '037' both name iBUG landmark 37"),
    Case("mapping '037' and '37'", mapping_case('"037" = 2\n37 = 1\n'),
         "landmark_mappings keys '037' and '37' both name iBUG landmark 37"),
    Case("mapping '17' and '1_7'", mapping_case('17 = 1\n"1_7" = 2\n'), "keys '17' and '1_7' both name iBUG landmark 17"),
    Case("mapping '037' alone", mapping_case('"037" = 2\n'),
         "landmark_mappings key '037' is not written as an iBUG index 1..68 (expected '37')"),
    Case("mapping '1_7' alone", mapping_case('"1_7" = 2\n'), "key '1_7' is not written as an iBUG index"),
    Case("mapping '+5'", mapping_case('"+5" = 2\n'), "key '+5' is not written as an iBUG index"),
    Case("mapping ' 5'", mapping_case('" 5" = 2\n'), "key ' 5' is not written as an iBUG index"),
    Case("mapping '0'", mapping_case("0 = 2\n"), "key '0' is outside the iBUG range 1..68"),
    Case("mapping '69'", mapping_case("69 = 2\n"), "key '69' is outside the iBUG range 1..68"),
    Case("mapping 'nose'", mapping_case("nose = 2\n"), "key 'nose' is not an iBUG index 1..68"),
    Case("mapping value 1.5", mapping_case("5 = 1.5\n"), "landmark_mappings.5 is 1.5, expected an integer vertex id"),
    Case("mapping value true", mapping_case("5 = true\n"), "expected an integer vertex id"),
    Case("mapping value -1", mapping_case("5 = -1\n"), "landmark_mappings.5 = -1 is outside the model's vertex ids 0..99"),
    Case("mapping value 100", mapping_case("5 = 100\n"), "landmark_mappings.5 = 100 is outside"),
    Case("mapping empty", mapping_case(""), "[landmark_mappings] maps no landmark"),
    Case("mapping missing table", lambda w: __import__("d3dmm.io.model_io", fromlist=["x"]).read_landmark_mapping(
        text_file(w, "x = 1\n"), 100), "missing table [landmark_mappings]"),
    Case("mapping valid", mapping_case("1 = 0\n37 = 5\n"), None),
    # Manifests and the other JSON documents.
    Case("manifest FIFO", lambda w: _load(_dataset_with(w, lambda d: os.mkfifo(d / "manifest.json"))),
         "manifest.json: is a FIFO (named pipe), expected a regular file"),
    Case("manifest a directory", lambda w: _load(_dataset_with(w, lambda d: (d / "manifest.json").mkdir())),
         "manifest.json: is a directory"),
    Case("manifest nested 10000 deep", manifest_case(deep_json(10000)),
         "manifest.json: not a readable manifest (nested deeper than 64 levels)"),
    Case("manifest nested 65 deep", manifest_case('{"samples": [], "x": ' + deep_json(65) + "}"),
         "not a readable manifest (nested deeper than 64 levels)"),
    Case("manifest a key twice", manifest_case('{"samples": [], "samples": []}'),
         "not a readable manifest (the key 'samples' appears twice in one object)"),
    Case("manifest a list", manifest_case("[]"), "manifest.json: expected an object with a 'samples' list"),
    Case("manifest not UTF-8", manifest_case(b'{"samples": ["\xff"]}'), "manifest.json: not a readable manifest (not UTF-8"),
    Case("manifest not JSON", manifest_case("{"), "manifest.json: not a readable manifest"),
    Case("manifest entry a number", manifest_case('{"samples": [3]}'), "samples[0]: expected an object"),
    Case("manifest valid and empty", manifest_case('{"samples": []}'), None),
    Case("manifest over the size cap", lambda w: __import__("d3dmm.io.fileio", fromlist=["x"]).read_json(
        text_file(w, '{"samples": []}' + " " * 100, "manifest.json"), "manifest", max_bytes=64),
         "manifest.json: larger than 64 bytes, the most d3dmm reads of a manifest"),
    Case("register: manifest a list", lambda w: cli("register", "--data", _dataset_with(w, _write("manifest.json", "[]")),
                                                    "--out", fresh(w)),
         "expected an object with a 'samples' list"),
    Case("synth: an earlier manifest a list", lambda w: cli("synth", "--config", w.root / "c.toml", "--out",
                                                           _dataset_with(w, _write("manifest.json", "[]"))),
         "manifest.json: this directory holds a data set made with other [data] settings"),
    Case("synth: an earlier manifest nested deep", lambda w: cli(
        "synth", "--config", w.root / "c.toml", "--out", _dataset_with(w, _write("manifest.json", deep_json(5000)))),
         "manifest.json: not a readable manifest (nested deeper than 64 levels)"),
    Case("register: settings.json nested deep", lambda w: cli("register", "--data", w.root / "ds", "--out",
                                                              _folder_with(w, "settings.json", deep_json(5000))),
         "settings.json: not a readable settings file (nested deeper than 64 levels)"),
    Case("register: settings.json a list", lambda w: cli("register", "--data", w.root / "ds", "--out",
                                                         _folder_with(w, "settings.json", "[]")),
         "settings.json: not a readable settings file (expected a JSON object)"),
    Case("register: settings.json a FIFO", lambda w: cli("register", "--data", w.root / "ds", "--out",
                                                         _folder_with(w, "settings.json", None)),
         "settings.json: is a FIFO"),
    Case("register: settings of another registration", lambda w: cli(
        "register", "--data", w.root / "ds", "--out", _folder_with(w, "settings.json", _other_settings(w))),
         "holds targets made from other data, model or settings"),
    Case("two runs recording their settings at once", lambda w: _settings_race(w),
         "settings.json: another run's settings; use a new --out directory"),
    Case("fold file nested deep is redone", lambda w: _assert_none(__import__(
        "d3dmm.training.crossval", fromlist=["x"])._fold_rows(text_file(w, deep_json(5000), "fold.json"))), None),
    Case("sample meta nested deep", lambda w: __import__("d3dmm.io.sample", fromlist=["x"]).load_sample(
        _sample_with(w, meta=np.array(deep_json(5000)))), "field 'meta': not a readable JSON string (nested deeper"),
    Case("target meta nested deep", lambda w: _target_with_meta(w, deep_json(5000)),
         "field 'meta': not a readable JSON string (nested deeper"),
    Case("JSON writer: NaN is null", lambda w: _nan_written_as_null(w), None),
    Case("a fold file's null is NaN again", lambda w: _fold_round_trip(w), None),
    # Resume: what a rerun keeps.
    Case("synth resume with another seed", lambda w: cli("synth", "--config", w.root / "c.toml", "--out",
                                                         _interrupted(w), "--seed", "1"),
         "000000.npz: made by an earlier run with seed 0, this run's is 1; use a new --out directory"),
    Case("synth resume with another model", lambda w: cli("synth", "--config", w.root / "c.toml", "--out",
                                                          _interrupted(w), "--model", w.root / "other.npz"),
         "model.npz: this directory holds a data set of another model (fingerprint"),
    Case("synth resume with other [data]", lambda w: cli("synth", "--config", text_file(
        w, CONFIG.replace("[data]\n", "[data]\ndepth_noise_mm = 0.5\n")), "--out", _interrupted(w)),
         "made by an earlier run with other [data] settings (depth_noise_mm)"),
    Case("synth resume, samples of another run's model", lambda w: cli(
        "synth", "--config", w.root / "c.toml", "--out", _interrupted(w, keep_model=False), "--model",
        w.root / "other.npz"), "000000.npz: made by an earlier run with the model of fingerprint"),
    Case("synth resume, a sample at another's place", lambda w: cli(
        "synth", "--config", w.root / "c.toml", "--out", _interrupted(w, swap=True)),
         "000000.npz: sample 1 of its data set, at the place of sample 0"),
    Case("synth resume with the same settings", lambda w: cli("synth", "--config", w.root / "c.toml", "--out",
                                                              _interrupted(w)), None),
    Case("synth rerun with other [data] (finished)", lambda w: cli("synth", "--config", w.root / "c.toml", "--out",
                                                                  copied_ds(w), "--seed", "3"),
         "manifest.json: this directory holds a data set made with other [data] settings"),
    Case("train without --targets, another model", lambda w: cli("train", "--config", w.root / "c.toml", "--data",
                                                                w.root / "ds", "--model", w.root / "other.npz",
                                                                "--out", fresh(w) / "f.npz"),
         "samples made with another model (fingerprint"),
    Case("train: a sample linked from another data set", lambda w: cli(
        "train", "--config", w.root / "c.toml", "--data", _linked_sample(w), "--out", fresh(w) / "f.npz"),
         "000002.npz: a sample of identity 'id00000', but the manifest's entry is of 'id00001'"),
    # One run per output directory.
    Case("synth on a locked --out", lambda w: _while_locked(w, lambda out: cli(
        "synth", "--config", w.root / "c.toml", "--out", out)), "in use by another run (d3dmm test, pid"),
    Case("register on a locked --out", lambda w: _while_locked(w, lambda out: cli(
        "register", "--data", w.root / "ds", "--out", out)), "in use by another run (d3dmm test"),
    Case("train in a locked folder", lambda w: _while_locked(w, lambda out: cli(
        "train", "--data", w.root / "ds", "--out", out / "f.npz")), "in use by another run (d3dmm test"),
    Case("evaluate on a locked --out", lambda w: _while_locked(w, lambda out: cli(
        "evaluate", "--fitter", w.root / "fitter.npz", "--data", w.root / "ds", "--out", out)), "in use by another run"),
    Case("crossval on a locked --out", lambda w: _while_locked(w, lambda out: cli("crossval", "--out", out)),
         "in use by another run"),
    Case("learning-curve on a locked --out", lambda w: _while_locked(w, lambda out: cli("learning-curve", "--out", out)),
         "in use by another run"),
    Case("a lock whose holder ended", lambda w: _stale_lock(w), None),
    Case("a lock held by an orphan of an ended holder", lambda w: _orphan_lock(w), None),
    Case("a killed run's partial files are removed", lambda w: _partial_removed(w), None),
    Case("the lock is released and removed", lambda w: _lock_released(w), None),
    # Fitter files.
    Case("--fitter FIFO", lambda w: cli("evaluate", "--fitter", w.root / "fifo", "--data", w.root / "ds", "--out", fresh(w)),
         "fifo: is a FIFO (named pipe), expected a .npz file"),
    Case("--fitter /dev/zero", lambda w: cli("evaluate", "--fitter", "/dev/zero", "--data", w.root / "ds", "--out", fresh(w)),
         "/dev/zero: is a character device, expected a .npz file"),
    Case("--fitter a directory", lambda w: cli("evaluate", "--fitter", w.root / "adir", "--data", w.root / "ds",
                                               "--out", fresh(w)), "adir: is a directory, expected a .npz file"),
    Case("--fitter missing", lambda w: cli("evaluate", "--fitter", w.root / "no.npz", "--data", w.root / "ds",
                                           "--out", fresh(w)), "no.npz: no such file"),
    Case("--fitter not a zip", lambda w: cli("evaluate", "--fitter", w.root / "c.toml", "--data", w.root / "ds",
                                             "--out", fresh(w)), "not a readable .npz file (not a zip archive)"),
    Case("evaluate with a fitter of another model", lambda w: cli(
        "evaluate", "--config", w.root / "c.toml", "--fitter", w.root / "fitter.npz", "--data", _other_model_ds(w),
        "--out", fresh(w)), "a data set made with the model of fingerprint"),
    Case("cascade/landmarks holds -1", fitter_with(_landmarks_set("cascade/landmarks", 0, -1)),
         "field 'cascade/landmarks': iBUG indices outside 0..67"),
    Case("cascade/landmarks holds 68", fitter_with(_landmarks_set("cascade/landmarks", 0, 68)),
         "field 'cascade/landmarks': iBUG indices outside 0..67"),
    Case("cascade/landmarks twice", fitter_with(_landmarks_set("cascade/landmarks", 0, "dup")),
         "field 'cascade/landmarks': a landmark listed twice"),
    Case("cascade/landmarks empty", fitter_with(set_array("cascade/landmarks", np.zeros(0, np.int64))),
         "field 'cascade/landmarks'"),
    Case("cascade/landmarks float", fitter_with(set_array("cascade/landmarks", np.zeros(3))),
         "field 'cascade/landmarks' has dtype float64"),
    Case("detector/indices holds 1000", fitter_with(_landmarks_set("detector/indices", 0, 1000)),
         "field 'detector/indices': iBUG indices outside 0..67"),
    Case("detector/indices holds -5", fitter_with(_landmarks_set("detector/indices", 0, -5)),
         "field 'detector/indices': iBUG indices outside 0..67"),
    Case("detector/mean_shape NaN", fitter_with(_nan_in("detector/mean_shape")),
         "field 'detector/mean_shape' has non-finite values"),
    Case("cascade.size 1e6", fitter_with(set_meta("cascade.size", 10**6)),
         "meta field 'cascade.size': expected an integer <= 1024, got 1000000"),
    Case("cascade.size 2.5", fitter_with(set_meta("cascade.size", 2.5)), "meta field 'cascade.size': expected an integer"),
    Case("detector.size 1e6", fitter_with(set_meta("detector.size", 10**6)), "meta field 'detector.size'"),
    Case("detector.margin 1e6", fitter_with(set_meta("detector.margin", 10**6)), "meta field 'detector.margin'"),
    Case("cascade.n_shape 10**6", fitter_with(set_meta("cascade.n_shape", 10**6)), "meta field 'cascade.n_shape'"),
    Case("cascade.canonical_scale -1", fitter_with(set_meta("cascade.canonical_scale", -1.0)),
         "meta field 'cascade.canonical_scale'"),
    Case("features cell_px 1e6", fitter_with(set_meta("cascade.features.cell_px", 10**6)),
         "meta field 'cascade.features.cell_px': expected an integer <= 64"),
    Case("features n_cells 6.5", fitter_with(set_meta("detector.features.n_cells", 6.5)),
         "meta field 'detector.features.n_cells': expected an integer >= 1, got 6.5"),
    Case("features n_cells '4'", fitter_with(set_meta("detector.features.n_cells", "4")),
         "meta field 'detector.features.n_cells'"),
    Case("features kind unknown", fitter_with(set_meta("detector.features.kind", "sift")), "unknown feature kind 'sift'"),
    Case("cascade.stages 1000 long", fitter_with(set_meta("cascade.stages", ["linear"] * 1000)),
         "meta field 'cascade.stages': expected at most 100 items, got 1000"),
    Case("start a string", fitter_with(set_meta("start", "x")), "meta field 'start': expected an object, got 'x'"),
    Case("start a list", fitter_with(set_meta("start", [1])), "meta field 'start': expected an object"),
    Case("start.kind unknown", fitter_with(set_meta("start.kind", "middle")), "meta field 'start.kind': expected one of"),
    Case("start.sigma_mm negative", fitter_with(set_meta("start.sigma_mm", -1.0)), "meta field 'start.sigma_mm'"),
    Case("lambdas negative", fitter_with(set_meta("lambdas", {"landmark": -1.0})), "meta field 'lambdas.landmark'"),
    Case("box_corrections wrong", fitter_with(set_meta("box_corrections", {"haar": {"shift": 1}})),
         "meta field 'box_corrections.haar"),
    Case("format_version 99", fitter_with(set_meta("format_version", 99)), "fitter format version 99"),
    Case("meta nested deep", fitter_with(set_meta("config", {"a": json.loads(deep_json(70))})),
         "field 'meta': not a readable JSON string (nested deeper than 64 levels)"),
    Case("held_out_rms of the wrong length", fitter_with(_rms_cut), "held_out_rms': expected"),
    Case("meta without a format version", fitter_with(lambda a, m: m.clear() or m.update(x=1)),
         "fitter format version None"),
    Case("meta not JSON", lambda w: __import__("d3dmm.fit.fitter", fromlist=["x"]).Fitter.load(write_npz(
        w, {**npz_fields(w.root / "fitter.npz"), "meta": np.array("{")}, "fitter.npz")),
         "field 'meta': not a readable JSON string (Expecting property name"),
    Case("a stage matrix of the wrong shape", fitter_with(_stage_cut), "has shape"),
    Case("the fitter as written", fitter_with(lambda a, m: None), None),
    Case("an array header cut short (the long fuzz's find)", lambda w: _bad_header(
        w, b"{'descr': '<f8', 'fortran_order': False, 'shape': (2,\n"), "not a readable .npz file (('EOF in multi-line"),
    Case("an array header declaring 24 GB (the long fuzz's find)", lambda w: _bad_header(
        w, b"{'descr': '<f8', 'fortran_order': False, 'shape': (3000000000,), }\n", b"\0" * 64),
         "field 'meta' declares shape (3000000000,) of float64 (24000000000 bytes), the file holds 64"),
    Case("an array header with a null byte", lambda w: _bad_header(w, b"{'descr': '<f8', \x00 }\n"),
         "not a readable .npz file (Cannot parse header"),
    # Arrays given to the API.
    Case("fit: landmarks at 1e9 px", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=lm + 1e9)),
         "lies outside the 160x120 image"),
    Case("fit: all 68 landmarks on one point", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=np.full((68, 2), 50.0))),
         "landmarks: the landmarks span 0x0 px"),
    Case("fit: landmarks all NaN", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=np.full((68, 2), np.nan))),
         "landmarks: 0 usable, need at least"),
    Case("fit: landmarks infinite", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=np.where(lm > 0, np.inf, lm))),
         "landmarks: infinite values"),
    Case("fit: landmarks of the wrong shape", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=lm[:10])),
         "landmarks: expected shape (68, 2)"),
    Case("fit: landmarks 100 times the face", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=lm * 100)),
         "landmarks: "),
    Case("fit: valid landmarks", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=lm)), None),
    Case("fit: the eye corners alone, on one line", fit_case(lambda f, im, lm, s: f.fit(im, landmarks=_eye_line(lm))),
         None),
    Case("fit_from: a start pose far off the image", fit_case(
        lambda f, im, lm, s: f.fit_from(im, np.zeros(3), replace(f.fit(im, landmarks=lm).pose, tx=1e6))),
         "pose: their box ("),
    Case("fit_from: a pose of scale e^-20", fit_case(
        lambda f, im, lm, s: f.fit_from(im, np.zeros(3), replace(f.fit(im, landmarks=lm).pose, log_scale=-20.0))),
         "pose: the landmarks span"),
    Case("fit_from: not a pose", fit_case(lambda f, im, lm, s: f.fit_from(im, np.zeros(3), (1, 2, 3))),
         "pose: expected a WeakPerspectivePose, got tuple"),
    Case("fit_from: alpha NaN", fit_case(lambda f, im, lm, s: f.fit_from(im, np.full(3, np.nan),
                                                                       f.fit(im, landmarks=lm).pose)), "alpha: expected"),
    Case("fit_from: valid", fit_case(lambda f, im, lm, s: f.fit_from(im, np.zeros(3), f.fit(im, landmarks=lm).pose)), None),
    Case("fit: a float16 image", fit_case(lambda f, im, lm, s: f.fit((im / 255).astype(np.float16), landmarks=lm)),
         "image: expected uint8, float32 or float64, got float16"),
    Case("fit: a bool image", fit_case(lambda f, im, lm, s: f.fit(im > 0, landmarks=lm)), "image: expected uint8"),
    Case("fit: 4 channels", fit_case(lambda f, im, lm, s: f.fit(np.dstack([im, im[..., :1]]), landmarks=lm)),
         "(drop the alpha channel)"),
    Case("fit: a 4x4 image", fit_case(lambda f, im, lm, s: f.fit(im[:4, :4], landmarks=lm)), "image: too small"),
    Case("fit: float image over 1", fit_case(lambda f, im, lm, s: f.fit(im.astype(float), landmarks=lm)),
         "image: a float image must hold values in [0, 1]"),
    Case("fit: box off the image", fit_case(lambda f, im, lm, s: f.fit(im, box=(1e6, 1e6, 1e6 + 50, 1e6 + 50))),
         "lies outside the 160x120 image"),
    Case("fit: box too small", fit_case(lambda f, im, lm, s: f.fit(im, box=(10, 10, 12, 12))), "is not face-sized"),
    Case("fit: box of text", fit_case(lambda f, im, lm, s: f.fit(im, box=("a", "b", "c", "d"))), "box: expected 4 finite"),
    Case("fit: box of 3 numbers", fit_case(lambda f, im, lm, s: f.fit(im, box=(1, 2, 3))), "box: expected 4 finite"),
    Case("fit: box NaN", fit_case(lambda f, im, lm, s: f.fit(im, box=(np.nan, 0, 50, 50))), "box: expected 4 finite"),
    Case("fit: box on a blank image", fit_case(lambda f, im, lm, s: f.fit(np.zeros_like(im), box=(10, 10, 90, 90))),
         "the image is blank inside"),
    # Image files.
    Case("image FIFO", lambda w: __import__("d3dmm.io.image_io", fromlist=["x"]).check_image_file(w.root / "fifo"),
         "fifo: is a FIFO (named pipe), expected an image file"),
    Case("image /dev/zero", lambda w: __import__("d3dmm.io.image_io", fromlist=["x"]).read_image("/dev/zero"),
         "/dev/zero: is a character device, expected an image file"),
    Case("image a directory", lambda w: __import__("d3dmm.io.image_io", fromlist=["x"]).read_image(w.root / "adir"),
         "adir: is a directory, expected an image file"),
    Case("image missing", lambda w: __import__("d3dmm.io.image_io", fromlist=["x"]).read_image(w.root / "gone.png"),
         "gone.png: not a readable image (no such file)"),
    # Disk and pipe.
    Case("a full disk names the file", lambda w: _disk_full(w), "m.npz: No space left on device"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_case(case, w):
    kind, text = outcome(case, w)
    assert kind == ("valid" if case.expect is None else "clear"), f"{kind}: {text}"


def tally(w):
    """Counts of each outcome over the whole table (and the cases that are not valid or clear)."""
    counts, bad = {k: 0 for k in ("valid", "clear", "unclear", "silent", "traceback", "hang")}, []
    for case in CASES:
        kind, text = outcome(case, w)
        counts[kind] += 1
        if kind not in ("valid", "clear"):
            bad.append((case.name, kind, text))
    return counts, bad


# -- cases that need a process of their own: signals, a closed pipe ---------------------------
def _run(args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "d3dmm", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


# Slow (make test-all): once beside the other xdist worker the SIGINT case ran all 800 samples and
# exited 1 without the "interrupted" line (a sample's failure, as if the interrupt were caught as an
# error inside a native call); not understood yet, and it passed alone every time.
@pytest.mark.slow
@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_a_signal_ends_synth_with_one_line_and_no_partial_file(w, tmp_path, sig, code, word):
    out = tmp_path / "ds"
    config = tmp_path / "c.toml"
    config.write_text(CONFIG.replace("identities = 5", "identities = 400"))
    proc = _run(["synth", "--config", config, "--out", out])
    deadline = time.monotonic() + 60
    while not list((out / "samples").glob("*.npz")) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    lines = [line for line in err.splitlines() if line.startswith("d3dmm")]
    assert proc.returncode == code and lines == [f"d3dmm synth: {word}"], err[-2000:]
    assert "Traceback" not in err
    assert not [p for p in out.rglob(".*") if ".partial-" in p.name]
    assert not (out / ".lock").exists()


def test_a_closed_pipe_is_silent(w):
    proc = _run(["model", "--model", w.root / "ds" / "model.npz"])
    proc.stdout.close()  # as `| head -0` would
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 141 and err == ""


def test_a_second_process_on_a_locked_out_fails_at_once_naming_the_holder(w, tmp_path):
    from d3dmm.io.lock import output_lock

    with output_lock(tmp_path / "out", "d3dmm synth"):
        proc = _run(["synth", "--config", w.root / "c.toml", "--out", tmp_path / "out"])
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.strip() == (f"d3dmm synth: error: {tmp_path / 'out'}: in use by another run (d3dmm synth, pid "
                           f"{os.getpid()}); wait for it to end or use another --out")


def test_the_table_is_large_enough():
    assert len(CASES) + 4 >= 150
