import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from d3dmm.training.config import load_config
from d3dmm.io.model_io import load_model_npz
from d3dmm.training.crossval import crossval, evaluate, identity_folds
from d3dmm.training.train import load_training_set, train_fitter

CONFIG = """
[model]
identities = 20
spacing_mm = 3.0
[data]
identities = 9
samples_per_identity = 2
height = 240
width = 320
pixels_per_mm = 0.9
[cascade]
stages = 2
augmentations = 2
detector_stages = 2
detector_perturbations = 2
min_identities = 2
min_samples = 2
[evaluation]
folds = 3
lambda_samples = 4
"""


def test_folds_are_identity_disjoint_and_deterministic():
    ids = np.repeat([f"id{i}" for i in range(25)], 3)
    folds = identity_folds(ids, 10, seed=4)
    for ident in np.unique(ids):
        assert len(set(folds[ids == ident])) == 1
    assert set(folds) == set(range(10))
    np.testing.assert_array_equal(folds, identity_folds(ids, 10, seed=4))
    with pytest.raises(ValueError, match="5 identities cannot fill 10 folds"):
        identity_folds(ids[:15], 10, seed=0)


@pytest.mark.slow  # end to end; `make test-all`
def test_crossval_tests_every_sample_once_and_resumes(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(CONFIG)
    config = load_config(path)
    out = tmp_path / "cv"
    summary = crossval(config, out, progress=False)
    results = json.loads((out / "results.json").read_text())
    samples = [r["sample"] for r in results["samples"]]
    assert len(samples) == len(set(samples)) == results["n_samples"] == 18
    folds = {}
    for r in results["samples"]:
        folds.setdefault(r["identity"], set()).add(r["fold"])
    assert all(len(f) == 1 for f in folds.values())
    # The registration targets are the floor: far below every fitted method.
    assert summary["targets"]["face"] < 0.5 * summary["landmark"]["face"]
    assert summary["landmark"]["ratio_to_landmark"]["face"] == pytest.approx(1.0)
    assert "| ours |" in (out / "report.md").read_text()
    lo, hi = summary["ours"]["ratio_to_landmark_ci95"]["face"]
    assert lo <= summary["ours"]["ratio_to_landmark"]["face"] <= hi
    assert ("eos" in summary) == ("eos" in results["samples"][0])
    # A rigid alignment removes the fitted methods' pose errors, so it lowers their RMSE.
    for m in ("ours", "landmark", "mean_shape"):
        assert summary[m]["face_rigid"] < 0.95 * summary[m]["face"]
    # The error split: the true shape under each fitted pose beats the fitted shape there.
    for m in ("ours", "landmark"):
        assert summary[m]["face_true_shape"] < summary[m]["face"]
    assert "| ours | " in (out / "report.md").read_text().split("the error split")[1]
    for name in ("ced_face.png", "ced_facial_component.png", "samples.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in (out / "report.md").read_text()
    fits = np.load(out / "folds" / "fold00_fits.npz", allow_pickle=False)
    fold0 = [r for r in results["samples"] if r["fold"] == 0]
    assert fits["ours/pose"].shape == (len(fold0), 7) and fits["landmark/alpha"].shape[0] == len(fold0)
    # Resume: a lost fold is recomputed, the others are kept.
    kept = out / "folds" / "fold00.json"
    stamp = kept.stat().st_mtime_ns
    (out / "folds" / "fold01.json").unlink()
    (out / "folds" / "fold02.json").write_text('{"samples": [')  # left half-written by a crash
    crossval(config, out, progress=False)
    assert kept.stat().st_mtime_ns == stamp and (out / "folds" / "fold01.json").is_file()
    again = json.loads((out / "results.json").read_text())["samples"]
    assert [(r["sample"], r["ours"]["face"]) for r in again] == [(r["sample"], r["ours"]["face"]) for r in results["samples"]]
    config.evaluation.folds = 4
    with pytest.raises(ValueError, match="other settings"):
        crossval(config, out, progress=False)
    # One trained fitter scored with the same protocol, the targets beside it.
    samples, targets = load_training_set(out / "data", out / "targets", progress=False)
    model = load_model_npz(out / "data" / "model.npz")
    fitter, _ = train_fitter(model, samples, targets, config.cascade, progress=False)
    # The baselines take the lambdas the fitter's metadata records (d3dmm train writes them),
    # else the middle of their grid.
    fitter.meta = replace(fitter.meta, lambdas={"landmark": 64.0})
    result = evaluate(fitter, out / "data", tmp_path / "eval", config, targets_dir=out / "targets")
    scored = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert scored["n_samples"] == 18 and result["targets"]["face"] < result["landmark"]["face"]
    grid = config.evaluation.landmark_lambdas
    assert scored["landmark_lambda"] == 64.0 != grid[len(grid) // 2] == scored["landmark_contour_lambda"]
    assert (tmp_path / "eval" / "report.md").read_text().startswith("# Evaluation of one fitter: 18 samples")


@pytest.mark.slow  # end to end; `make test-all`
def test_learning_curve_trains_on_the_first_n_identities_and_resumes(tmp_path):
    from d3dmm.training.learning_curve import check_sizes, learning_curve

    path = tmp_path / "c.toml"
    path.write_text(CONFIG)
    config = load_config(path)
    out = tmp_path / "lc"
    points = learning_curve(config, out, [6, 3], test_identities=4, progress=False)
    assert [p["identities"] for p in points] == [3, 6]
    assert all(p["test_samples"] == 4 for p in points)
    # Time and peak memory per size (the peak: the process's, at least the loaded model's).
    assert all(p["seconds"] > 0 and p["peak_mb"] > 50 for p in points)
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    # 6 training + 4 test identities, one sample each.
    assert len(json.loads((out / "data" / "manifest.json").read_text())["samples"]) == 10
    stamp = (out / "points" / "n000003.json").stat().st_mtime_ns
    again = learning_curve(config, out, [3, 6], test_identities=4, progress=False)
    assert (out / "points" / "n000003.json").stat().st_mtime_ns == stamp
    assert again == points
    with pytest.raises(ValueError, match="other settings"):
        learning_curve(config, out, [3, 8], test_identities=4, progress=False)
    with pytest.raises(ValueError, match="at least 2 \\(\\[cascade\\] min_identities, min_samples\\), got \\[1, 5\\]"):
        check_sizes([5, 1])
    config.cascade.min_identities = 5
    with pytest.raises(ValueError, match="at least 5 .*, got \\[3, 6\\]"):
        learning_curve(config, tmp_path / "lc2", [3, 6], test_identities=4, progress=False)
    assert not (tmp_path / "lc2").exists()


def _dask_config(tmp_path, jobs):
    path = tmp_path / f"dask{jobs}.toml"
    path.write_text(CONFIG + f'fold_jobs = {jobs}\nmethods = ["ours", "landmark", "targets"]\n')
    return load_config(path)


@pytest.mark.slow  # two cross-validations and a cluster; `make test-all`
def test_crossval_and_learning_curve_on_a_local_dask_cluster_equal_the_local_runs(tmp_path):
    import shutil

    distributed = pytest.importorskip("distributed")
    from d3dmm.training.learning_curve import learning_curve

    local, remote = tmp_path / "local", tmp_path / "remote"
    crossval(_dask_config(tmp_path, 2), local, progress=False)
    remote.mkdir()
    for part in ("data", "targets"):  # the same data and targets: the folds are what runs on the cluster
        shutil.copytree(local / part, remote / part)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        crossval(_dask_config(tmp_path, 2), remote, progress=False, scheduler=cluster.scheduler_address)
        on_cluster = learning_curve(_dask_config(tmp_path, 1), tmp_path / "lc_remote", [3, 5], test_identities=3,
                                    progress=False, scheduler=cluster.scheduler_address)
    a, b = (_untimed(json.loads((d / "results.json").read_text())) for d in (local, remote))
    for row in a["samples"] + b["samples"]:
        row["sample"] = Path(row["sample"]).name  # the runs' own directories
    assert a["samples"] == b["samples"] and a["summary"] == b["summary"] and len(a["samples"]) == 18
    here = learning_curve(_dask_config(tmp_path, 1), tmp_path / "lc_local", [3, 5], test_identities=3, progress=False)
    assert _untimed([p["summary"] for p in here]) == _untimed([p["summary"] for p in on_cluster])


def _untimed(record):
    """``record`` without its timings (``seconds``), which differ from run to run."""
    if isinstance(record, dict):
        return {k: _untimed(v) for k, v in record.items() if k != "seconds" and not k.endswith("_seconds")}
    if isinstance(record, list):
        return [_untimed(v) for v in record]
    return record


def test_a_cluster_that_does_not_answer_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    import d3dmm.workers as workers

    monkeypatch.setattr(workers, "CONNECT_SECONDS", 1)
    with pytest.raises(ValueError, match=r"^--scheduler tcp://127\.0\.0\.1:9: no Dask scheduler answers there \("):
        with workers.task_backend("tcp://127.0.0.1:9"):
            pass
