import json
import subprocess
import sys

import pytest

from d3dmm import __version__
from d3dmm.cli.main import main


def test_version():
    out = subprocess.run([sys.executable, "-m", "d3dmm", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"d3dmm {__version__}"


@pytest.mark.parametrize("command", ["synth", "model", "register", "train", "fit"])
def test_subcommand_help(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert f"usage: d3dmm {command}" in capsys.readouterr().out


def test_synth_command(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[model]\nidentities = 10\nspacing_mm = 4.0\n[data]\nheight = 120\nwidth = 160\npixels_per_mm = 0.5\n")
    code = main(["synth", "--config", str(config), "--out", str(tmp_path / "ds"), "--identities", "2",
                 "--samples-per-identity", "1", "--previews"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["n_samples"] == 2 and summary["failures"] == 0
    assert len(list((tmp_path / "ds" / "previews").glob("*.png"))) == 2


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[data]\nidentitis = 2\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds")]) == 2
    assert "unknown key 'identitis'" in capsys.readouterr().err


def test_model_export(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[model]\nidentities = 10\nspacing_mm = 4.0\n")
    assert main(["model", "--config", str(config), "--out", str(tmp_path / "m.npz")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["landmarks_defined"] == 68 and info["n_components"] <= 9
    assert main(["model", "--model", str(tmp_path / "m.npz")]) == 0


def test_register_command(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[model]\nidentities = 20\nspacing_mm = 3.0\n[data]\nheight = 240\nwidth = 320\npixels_per_mm = 0.9\n"
                      "[registration]\nstiffness = [2.0, 0.5]\nlandmark_weight = [1.0, 0.0]\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds"), "--identities", "2",
                 "--samples-per-identity", "1"]) == 0
    capsys.readouterr()
    assert main(["register", "--config", str(config), "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "t")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["registered"] == 2 and summary["failed"] == 0
    assert len(list((tmp_path / "t" / "targets").glob("*.npz"))) == 2


def test_register_refuses_a_directory_without_manifest(tmp_path, capsys):
    assert main(["register", "--data", str(tmp_path), "--out", str(tmp_path / "t")]) == 2
    assert "manifest.json: no such file" in capsys.readouterr().err


def test_train_and_fit_commands(tmp_path, capsys):
    import cv2
    import numpy as np

    from d3dmm.fit.canonical import landmark_box
    from d3dmm.io.pts import read_pts
    from d3dmm.io.sample import load_sample

    config = tmp_path / "c.toml"
    config.write_text("[model]\nidentities = 20\nspacing_mm = 3.0\n[data]\nheight = 240\nwidth = 320\npixels_per_mm = 0.9\n"
                      "[cascade]\nstages = 2\naugmentations = 2\ndetector_stages = 2\ndetector_perturbations = 2\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds"), "--identities", "12",
                 "--samples-per-identity", "2"]) == 0
    capsys.readouterr()
    assert main(["train", "--config", str(config), "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "f.npz")]) == 0
    # One line for people; the full report beside the fitter, and on stdout with --json.
    line = capsys.readouterr().out
    report = json.loads((tmp_path / "f.json").read_text())
    errors = report["cascade_stage_errors"]
    assert line == (f"wrote {tmp_path / 'f.npz'}: {report['cascade_stages']} of at most 2 cascade stages kept, "
                    f"held-out error {errors[-1]['held_out']:.3f} (start {errors[0]['held_out']:.3f}), "
                    f"{report['seconds']:.0f} s; report {tmp_path / 'f.json'}\n")
    assert len(errors) == report["cascade_stages"] + 1 and report["samples"] == 24
    from d3dmm.fit.fitter import Fitter

    lambdas = Fitter.load(tmp_path / "f.npz").meta.lambdas
    for name in ("landmark", "landmark_contour"):
        chosen = report["baseline_lambdas"][name]
        assert lambdas[name] == chosen["lambda"] == chosen["grid"][int(np.argmin(chosen["face_rmse_mm"]))]
    assert main(["train", "--config", str(config), "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "g.npz"),
                 "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((tmp_path / "g.json").read_text())
    assert printed["cascade_stage_errors"] == errors  # the same data and seeds: the same fitter
    s = load_sample(tmp_path / "ds" / "samples" / "000000.npz")
    cv2.imwrite(str(tmp_path / "face.png"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    box = ",".join(str(v) for v in landmark_box(s.landmarks))
    assert main(["fit", str(tmp_path / "face.png"), "--fitter", str(tmp_path / "f.npz"), "--box", box,
                 "--out", str(tmp_path / "out"), "--outputs", "overlay,mesh,pts,json,depth,npy"]) == 0
    out = tmp_path / "out"
    assert {p.name for p in out.iterdir()} == {"face.ply", "face.npy", "face_depth.png", "face_depth.json", "face.pts",
                                               "face_detected.pts", "face_overlay.png", "face_faces.png", "face.json"}
    depth = np.load(out / "face.npy", allow_pickle=False)
    scale = json.loads((out / "face_depth.json").read_text())
    png = cv2.imread(str(out / "face_depth.png"), cv2.IMREAD_UNCHANGED)  # the face's neighbourhood, near bright
    valid = png > 0
    back = scale["far_mm"] - scale["scale_mm"] * (png[valid].astype(float) - 1)
    part = depth[scale["y0"]:scale["y0"] + png.shape[0], scale["x0"]:scale["x0"] + png.shape[1]]
    np.testing.assert_allclose(back, part[valid], atol=2 * scale["scale_mm"] + 1e-6)
    assert read_pts(out / "face.pts").shape == (68, 2)
    assert main(["fit", str(tmp_path / "missing.png"), "--fitter", str(tmp_path / "f.npz"), "--out", str(out)]) == 1
    assert "not a readable image" in capsys.readouterr().err


def test_bad_options_and_files_are_one_line_errors(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[data]\nyaw_deg = nan\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds")]) == 2
    assert "[data] yaw_deg: expected a finite number, got nan" in capsys.readouterr().err
    config.write_text("[cascade]\nlambdas = [nan, 1]\n")
    assert main(["synth", "--config", str(config), "--out", str(tmp_path / "ds")]) == 2
    assert "[cascade] lambdas: expected finite numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["synth", "--out", str(tmp_path / "ds"), "-j", "0"])
    assert info.value.code == 2 and "argument -j/--jobs: expected at least 1, got 0" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "x.png"), "--box", "a,b,c,d", "--out", str(tmp_path / "o")]) == 2
    assert "--box: expected 4 comma-separated numbers X0,Y0,X1,Y1, got 'a,b,c,d'" in capsys.readouterr().err
    # A file where the output directory should be: one line naming it, no traceback.
    (tmp_path / "taken").write_text("")
    assert main(["model", "--out", str(tmp_path / "taken" / "m.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("d3dmm model: error: ") and "taken" in err and "Traceback" not in err


def test_outputs_follow_the_umask(tmp_path):
    import os

    from d3dmm.io.fileio import write_json

    old = os.umask(0o027)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
