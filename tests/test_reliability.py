"""Hostile input: wrongly paired training inputs, too little training data, manifests that
reach outside their data set. Each is refused with a message naming what is wrong."""

import json
import shutil

import pytest

from d3dmm.cli.main import main
from d3dmm.io.dataset import Dataset

CONFIG = ("[model]\nidentities = 20\nspacing_mm = 3.0\n"
          "[data]\nheight = 240\nwidth = 320\npixels_per_mm = 0.9\n"
          "[registration]\nstiffness = [2.0, 0.5]\nlandmark_weight = [1.0, 0.0]\n"
          "[cascade]\nstages = 1\naugmentations = 1\ndetector_stages = 1\ndetector_perturbations = 1\n")


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    """Two data sets of the same size and model (seeds 1 and 2), each registered."""
    root = tmp_path_factory.mktemp("pairs")
    config = root / "c.toml"
    config.write_text(CONFIG)
    for name, seed in (("a", "1"), ("b", "2")):
        assert main(["synth", "--config", str(config), "--out", str(root / name), "--identities", "6",
                     "--samples-per-identity", "2", "--seed", seed]) == 0
        assert main(["register", "--config", str(config), "--data", str(root / name),
                     "--out", str(root / f"reg_{name}")]) == 0
    return root, config


def _train(root, config, data, targets, *extra):
    return main(["train", "--config", str(config), "--data", str(root / data), "--targets", str(root / targets),
                 "--out", str(root / "f.npz"), *extra])


def test_targets_of_another_data_set_are_refused(registered, capsys):
    root, config = registered
    capsys.readouterr()
    assert _train(root, config, "a", "reg_b") == 2
    err = capsys.readouterr().err
    assert f"targets registered from the data set {(root / 'b').resolve()}, not from {root / 'a'}" in err
    assert not (root / "f.npz").exists()


@pytest.mark.slow  # end to end; `make test-all`
def test_a_moved_data_set_keeps_its_targets(registered, tmp_path, capsys):
    root, config = registered
    shutil.copytree(root / "a", tmp_path / "a")
    shutil.copytree(root / "reg_a", tmp_path / "reg_a")
    assert _train(tmp_path, config, "a", "reg_a") == 0
    assert (tmp_path / "f.npz").is_file()


def test_a_target_of_another_identity_is_refused(registered, tmp_path, capsys):
    root, config = registered
    shutil.copytree(root / "a", tmp_path / "a")
    shutil.copytree(root / "reg_a", tmp_path / "reg_a")
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    first, other = manifest["samples"][0], next(e for e in manifest["samples"]
                                                if e["identity"] != manifest["samples"][0]["identity"])
    name = lambda e: e["file"].split("/")[-1]  # noqa: E731
    targets = tmp_path / "reg_a" / "targets"
    shutil.copy(targets / name(other), targets / name(first))
    capsys.readouterr()
    assert _train(tmp_path, config, "a", "reg_a") == 2
    err = capsys.readouterr().err
    assert (f"{targets / name(first)}: the target of identity {other['identity']!r}, but "
            f"{tmp_path / 'a' / first['file']} is of {first['identity']!r}") in err


def test_targets_of_another_model_are_refused(registered, tmp_path, capsys):
    root, config = registered
    other = tmp_path / "other.toml"
    other.write_text(CONFIG.replace("identities = 20", "identities = 12"))
    assert main(["model", "--config", str(other), "--out", str(tmp_path / "m.npz")]) == 0
    capsys.readouterr()
    assert _train(root, config, "a", "reg_a", "--model", str(tmp_path / "m.npz")) == 2
    assert f"{root / 'reg_a'}: targets registered with another model" in capsys.readouterr().err


@pytest.mark.parametrize("key, value, message", [
    ("min_identities", 7, "training set: 6 identities and 12 samples; training needs at least 7 identities and 10 "
                          "samples ([cascade] min_identities, min_samples)"),
    ("min_samples", 13, "training set: 6 identities and 12 samples; training needs at least 5 identities and 13 "
                        "samples ([cascade] min_identities, min_samples)"),
])
def test_too_small_a_training_set_is_refused(registered, tmp_path, capsys, key, value, message):
    root, _ = registered
    config = tmp_path / "c.toml"
    config.write_text(CONFIG + f"{key} = {value}\n")
    capsys.readouterr()
    assert _train(root, config, "a", "reg_a") == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("entry, message", [
    ({"file": "../b/samples/000000.npz", "identity": "x"}, "'file' '../b/samples/000000.npz' must be a relative "
                                                           "path inside the data set"),
    ({"file": "/etc/passwd", "identity": "x"}, "'file' '/etc/passwd' must be a relative path inside the data set"),
    ({"file": "copy/000001.npz", "identity": "x"}, "'file' 'copy/000001.npz' has the same name as samples[1] (targets are named by it)"),
    ({"identity": "x"}, "'file' must be a non-empty string, got None"),
    ({"file": 3, "identity": "x"}, "'file' must be a non-empty string, got 3"),
    ({"file": "samples/x.npz", "identity": ["x"]}, "'identity' must be a non-empty string, got ['x']"),
    ("samples/x.npz", "expected an object with 'file' and 'identity', got str"),
])
def test_manifest_entries_are_confined_to_their_data_set(registered, tmp_path, entry, message):
    root, _ = registered
    shutil.copytree(root / "a", tmp_path / "a")
    path = tmp_path / "a" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["samples"].append(entry)
    path.write_text(json.dumps(manifest))
    n = len(manifest["samples"]) - 1
    with pytest.raises(ValueError) as info:
        Dataset(tmp_path / "a")
    assert str(info.value) == f"{path}: samples[{n}]: {message}"


def test_a_corrupt_sample_or_target_left_by_a_crash_is_redone_on_resume(registered, tmp_path, capsys):
    from d3dmm.io.sample import load_sample
    from d3dmm.io.targets import load_target

    root, config = registered
    shutil.copytree(root / "a", tmp_path / "a")
    shutil.copytree(root / "reg_a", tmp_path / "reg_a")
    sample, target = tmp_path / "a" / "samples" / "000003.npz", tmp_path / "reg_a" / "targets" / "000003.npz"
    sample.write_bytes(sample.read_bytes()[:1000])
    target.write_bytes(b"PK\x03\x04 not a zip")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "a"), "--identities", "6",
                 "--samples-per-identity", "2", "--seed", "1"]) == 0
    again, reference = load_sample(sample), load_sample(root / "a" / "samples" / "000003.npz")
    assert (again.image == reference.image).all() and again.identity == reference.identity
    capsys.readouterr()
    assert main(["register", "--config", str(config), "--data", str(tmp_path / "a"), "--out", str(tmp_path / "reg_a")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["registered"] == 1 and summary["skipped_existing"] == 11
    assert load_target(target).meta["identity"] == reference.identity


@pytest.mark.parametrize("command, kind", [("synth", "dir"), ("model", "file"), ("register", "dir"), ("train", "file"),
                                           ("fit", "dir"), ("crossval", "dir"), ("evaluate", "dir"),
                                           ("learning-curve", "dir")])
def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, command, kind):
    from d3dmm.cli.main import OUTPUT_KINDS

    assert OUTPUT_KINDS[command] == kind
    args = {"synth": [], "model": [], "register": ["--data", str(tmp_path)], "train": ["--data", str(tmp_path)],
            "fit": [str(tmp_path / "x.png")], "crossval": [], "evaluate": ["--fitter", "f.npz", "--data", str(tmp_path)],
            "learning-curve": []}[command]
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_dir").mkdir()
    wrong = tmp_path / ("a_dir" if kind == "file" else "a_file")
    assert main([command, *args, "--out", str(wrong)]) == 2
    expected = "is a directory, expected a file" if kind == "file" else "is a file, expected a directory"
    assert f"d3dmm {command}: error: --out {wrong}: {expected}" in capsys.readouterr().err
    # Under a file, nothing can be made (a read-only directory is not refused to root).
    blocked = tmp_path / "a_file" / "out"
    assert main([command, *args, "--out", str(blocked)]) == 2
    assert f"--out {blocked}: cannot write in {tmp_path / 'a_file'} (not a directory)" in capsys.readouterr().err
    assert not (tmp_path / "a_dir").exists() or not any((tmp_path / "a_dir").iterdir())


def test_workers_end_with_their_parent(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(
        "import os, time\n"
        "from joblib import Parallel, delayed\n"
        "def task(i):\n"
        "    from d3dmm.workers import worker_task\n"
        "    with worker_task(True):\n"  # the set-up every pooled task runs under
        "        print(os.getpid(), flush=True)\n"
        "        time.sleep(120)\n"
        "Parallel(n_jobs=2)(delayed(task)(i) for i in range(2))\n")
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = set()
    while len(workers) < 2:  # the two workers' pids (a blank line, seen once under load, is skipped)
        line = parent.stdout.readline()
        if not line:
            break
        if line.strip():
            workers.add(int(line))
    assert len(workers) == 2 and parent.pid not in workers

    def alive(pid):
        try:
            with open(f"/proc/{pid}/status") as fh:
                return "\tZ" not in next(line for line in fh if line.startswith("State:"))
        except (FileNotFoundError, StopIteration):
            return False

    assert all(alive(p) for p in workers)
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [p for p in workers if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived their parent"


def test_a_file_that_is_no_zip_is_not_called_a_pickle(tmp_path):
    from d3dmm.fit.fitter import Fitter

    (tmp_path / "f.npz").write_text("hello")
    with pytest.raises(ValueError) as info:
        Fitter.load(tmp_path / "f.npz")
    assert str(info.value) == f"{tmp_path / 'f.npz'}: not a readable .npz file (not a zip archive)"


def test_targets_of_a_data_set_remade_in_place_are_refused(registered, tmp_path, capsys):
    root, config = registered
    shutil.copytree(root / "a", tmp_path / "a")
    assert main(["register", "--config", str(config), "--data", str(tmp_path / "a"), "--out", str(tmp_path / "reg")]) == 0
    shutil.rmtree(tmp_path / "a")
    shutil.copytree(root / "b", tmp_path / "a")  # another seed's samples, the same path
    capsys.readouterr()
    assert _train(tmp_path, config, "a", "reg") == 2
    assert (f"{tmp_path / 'reg'}: targets registered from the data set that was at {tmp_path / 'a'} before its "
            f"samples changed") in capsys.readouterr().err


@pytest.mark.parametrize("data", [
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\x00IHDR",  # Pillow: ValueError "Truncated IHDR chunk"
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00@\x00\x00\x000\x08\x02\x00\x00\x00.)\xebH\x00\x00\x00\x00IDAT"
    b"\x00\x00\x00\x00\x00\x00\x00\x00",  # Pillow: SyntaxError "broken PNG file"
])
def test_corrupt_pngs_the_fuzzer_found_are_errors_naming_the_file(tmp_path, data):
    from d3dmm.io.image_io import check_image_file, read_image

    path = tmp_path / "x.png"
    path.write_bytes(data)
    with pytest.raises(ValueError, match="not a readable image") as info:
        check_image_file(path)
        read_image(path)
    assert str(info.value).startswith(f"{path}: not a readable image (")
