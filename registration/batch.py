"""Registering a whole data set: ``d3dmm register``.

Parallel over samples with joblib (or a Dask cluster through joblib's dask backend),
one target file per sample written atomically under ``OUT/targets/``, so a rerun skips
finished samples; a sample that fails is recorded with its error and the batch goes
on; ``OUT/summary.json`` gives counts, failures, mean residuals and time.
"""

from __future__ import annotations

import sys
import time
import traceback
from dataclasses import asdict
from pathlib import Path

import numpy as np

from d3dmm.io.dataset import Dataset, guard_settings, manifest_fingerprint, read_settings, target_path
from d3dmm.io.fileio import NpzReader, write_json
from d3dmm.io.model_io import model_fingerprint, save_model_npz
from d3dmm.io.models import cached_model, load_model
from d3dmm.io.sample import LANDMARK_CONVENTIONS, load_sample
from d3dmm.io.targets import Target, load_target, save_target
from d3dmm.workers import task_backend, worker_task

from .config import RegistrationConfig
from .curvature import NoFaceError
from .register import register

def register_one(model_path, sample_path, out_path, config_dict, single_thread=False, convention=None):
    """Register one sample file and write its target; returns a result record (never raises).

    ``convention``: the convention of the sample's landmarks when the file does not say
    (its data set's manifest, else ``vertices``); the file's own field wins.
    """
    start = time.perf_counter()
    try:
        with worker_task(single_thread):  # single_thread: in a pool's worker process
            model = cached_model(model_path)
            sample = load_sample(sample_path)
            config = RegistrationConfig(**config_dict)
            convention = sample.landmark_convention or convention or "vertices"
            try:
                result = register(model, sample.points, sample.landmarks, sample.pixels_per_mm, config,
                                  convention=convention)
            except NoFaceError as exc:
                raise NoFaceError(f"{sample_path}: {exc}") from None
        meta = {
            "sample": str(sample_path), "identity": sample.identity,
            "scan_residual_mm": result.scan_residual_mm, "target_rms_mm": result.target_rms_mm,
            "observed_fraction": float(result.observed.mean()), "landmarks_used": result.landmarks_used,
            "landmark_convention": convention, "landmark_source": result.landmark_source,
            "landmarks_dropped": result.landmarks_dropped,
            "factorisations": result.factorisations, "cg_iterations": result.cg_iterations,
            "diagnostics": result.diagnostics, "seconds": result.seconds,
            **truth_errors(model, result.fit.vertices(model), sample.vertices),
        }
        save_target(Target(result.vertices, result.observed, result.alpha, result.pose, meta), out_path)
        return {"sample": str(sample_path), "ok": True, **{k: meta[k] for k in SUMMARY_KEYS if k in meta},
                "seconds": result.seconds}
    except Exception as exc:  # one bad sample must not stop the batch
        return {"sample": str(sample_path), "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "trace": traceback.format_exc(limit=3), "seconds": time.perf_counter() - start}


# Per-target values the summary averages (the truth errors only where the samples have a truth).
SUMMARY_KEYS = ("scan_residual_mm", "target_rms_mm", "target_error_all_mm", "target_error_face_mm",
                "target_error_all_p95_mm", "target_error_all_max_mm")


def truth_errors(model, fitted, truth):
    """The target fit's distance to the true surface, over every vertex and over the scan-visible face.

    Depth RMSE sees only what the scan sees; a whole-head model's unseen sides show here.

    Parameters
    ----------
    model : MorphableModel
    fitted : (n, 3) float, camera-frame mm
    truth : (n, 3) float or None
        The sample's true vertices (synthetic data of the same model); None gives ``{}``.

    Returns
    -------
    dict
        ``target_error_all_mm`` and ``target_error_face_mm`` (mean distances),
        ``target_error_all_p95_mm`` (the 95th percentile over the vertices) and
        ``target_error_all_max_mm``.
    """
    if truth is None or np.shape(truth) != np.shape(fitted):
        return {}
    d = np.linalg.norm(np.asarray(fitted) - np.asarray(truth), axis=1)
    return {"target_error_all_mm": float(d.mean()), "target_error_face_mm": float(d[model.regions["face"]].mean()),
            "target_error_all_p95_mm": float(np.percentile(d, 95)), "target_error_all_max_mm": float(d.max())}


def manifest_convention(data, say=True):
    """The landmark convention the data set's manifest states (``[data] landmarks``), else
    ``vertices``, said once on stderr; a sample file's own field wins over it."""
    recorded = data.manifest.get("data", {}).get("landmarks") if isinstance(data.manifest.get("data"), dict) else None
    if recorded in LANDMARK_CONVENTIONS:
        return recorded
    if say:
        print(f"{data.path}: the manifest states no landmark convention; samples that do not state theirs are "
              "read as 'vertices'", file=sys.stderr)
    return "vertices"


def _complete_target(path):
    """Whether a target file exists and loads (one left corrupt by a crash is redone)."""
    try:
        load_target(path)
    except ValueError:
        return False
    return True


def register_dataset(data_dir, out_dir, model=None, config=None, n_jobs=1, scheduler=None, progress=True,
                     model_source=None):
    """Register every sample of a data set.

    Parameters
    ----------
    data_dir : str or Path
        A data set (``manifest.json``, ``samples/``).
    out_dir : str or Path
    model : MorphableModel, optional
        Default: the model the data set was made with (its ``model.npz``). A given model
        is written to ``OUT/model.npz``, which the workers read.
    config : RegistrationConfig, optional
    n_jobs : int
    scheduler : str, optional
        Address of a Dask scheduler; the same joblib code then runs on that cluster.
    model_source : str, optional
        How the model was given, recorded in ``OUT/settings.json``.

    Returns
    -------
    dict
        The summary, also written to ``OUT/summary.json``: counts, failures, the means of
        the scan residual, of the template-to-fit RMS and, for synthetic data, of the
        targets' distance to the truth over all vertices and over the scan-visible face.
    """
    from joblib import Parallel, delayed
    from tqdm import tqdm

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    data = Dataset(data_dir)
    own_path = data.model_path
    given = model is not None
    if not given:
        model_source = str(own_path)
        model = load_model(own_path)  # fail early, before any work, on an unreadable model
    fingerprint = model_fingerprint(model)
    # The workers read the model from a file: the data set's own when it is that model,
    # else a copy beside the targets.
    same = not given or (own_path.is_file() and model_fingerprint(load_model(own_path)) == fingerprint)
    model_path = own_path if same else out_dir / "model.npz"
    config = config or RegistrationConfig()
    config_dict = asdict(config)
    refusal = f"{out_dir} holds targets made from other data, model or settings"
    settings_path = out_dir / "settings.json"
    if settings_path.is_file() and not data.made_from(read_settings(settings_path)):  # the same data, wherever it is
        raise ValueError(f"{settings_path}: {refusal}; use a new --out directory")
    guard_settings(settings_path, {"data": str(data_dir.resolve()), "model": fingerprint,
                                   "data_manifest": manifest_fingerprint(data.manifest),
                                   "registration": config_dict, "model_source": str(model_source or "given")},
                   refusal, compare=("model", "registration"))
    if model_path != own_path and not model_path.is_file():
        save_model_npz(model, model_path)
    samples = data.sample_paths()
    todo = [s for s in samples if not _complete_target(target_path(out_dir, s))]
    start = time.perf_counter()
    records = []
    single = n_jobs != 1 or scheduler is not None
    convention = manifest_convention(data)
    calls = (delayed(register_one)(str(model_path), str(s), str(target_path(out_dir, s)), config_dict, single,
                                   convention)
             for s in todo)
    with task_backend(scheduler):
        jobs = Parallel(n_jobs=-1 if scheduler else n_jobs, return_as="generator_unordered")(calls)
        for record in tqdm(jobs, total=len(todo), desc="register", unit="scan", disable=not progress):
            records.append(record)
    elapsed = time.perf_counter() - start
    ok = [r for r in records if r["ok"]]
    failures = [{"sample": r["sample"], "error": r["error"]} for r in records if not r["ok"]]
    # The means cover every target in the directory, those of earlier runs too (their meta).
    done = {r["sample"] for r in ok}
    earlier = [NpzReader(target_path(out_dir, s)).json("meta") for s in samples
               if str(s) not in done and target_path(out_dir, s).is_file()]
    every = ok + earlier
    summary = {
        "n_samples": len(samples),
        "skipped_existing": len(samples) - len(todo),
        "registered": len(ok),
        "targets": len(every),
        "failed": len(failures),
        "failures": failures,
    }
    for key in SUMMARY_KEYS:
        values = [r[key] for r in every if key in r and r[key] is not None and np.isfinite(r[key])]
        summary[f"mean_{key}"] = float(np.mean(values)) if values else None
    errors = [r["target_error_all_mm"] for r in every if r.get("target_error_all_mm") is not None]
    # The worst target: the largest of the scans' mean distances to the truth.
    summary["worst_target_error_all_mm"] = float(np.max(errors)) if errors else None
    summary["landmark_source"] = config.landmark_source
    summary["landmark_convention"] = convention
    summary["mean_seconds_per_scan"] = float(np.mean([r["seconds"] for r in every])) if every else None
    summary["wall_seconds"] = elapsed
    write_json(out_dir / "summary.json", summary)
    return summary
