"""Registering a whole data set: ``d3dmm register``.

Parallel over samples with joblib (or a Dask cluster through joblib's dask backend),
one target file per sample written atomically under ``OUT/targets/``, so a rerun skips
finished samples; a sample that fails is recorded with its error and the batch goes
on; ``OUT/summary.json`` gives counts, failures, mean residuals and time.
"""

from __future__ import annotations

import json
import time
import traceback
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from d3dmm.config import RegistrationConfig
from d3dmm.fileio import NpzReader, write_json
from d3dmm.model_io import cached_model, load_model
from d3dmm.sample import load_sample
from d3dmm.targets import Target, save_target

from .register import register

def read_manifest(data_dir):
    """The data set's manifest; a missing or malformed one is a ``ValueError`` naming it."""
    path = Path(data_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (is {data_dir} a d3dmm data set?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable manifest ({exc})") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("samples"), list):
        raise ValueError(f"{path}: expected an object with a 'samples' list")
    return manifest


def target_path(out, sample_file):
    return Path(out) / "targets" / Path(sample_file).name


def register_one(model_path, sample_path, out_path, config_dict, single_thread=False):
    """Register one sample file and write its target; returns a result record (never raises)."""
    start = time.perf_counter()
    try:
        with threadpool_limits(limits=1) if single_thread else nullcontext():
            model = cached_model(model_path)
            sample = load_sample(sample_path)
            result = register(model, sample.points, sample.landmarks, sample.pixels_per_mm,
                              RegistrationConfig(**config_dict))
        meta = {
            "sample": str(sample_path), "identity": sample.identity,
            "scan_residual_mm": result.scan_residual_mm, "target_rms_mm": result.target_rms_mm,
            "observed_fraction": float(result.observed.mean()), "landmarks_used": result.landmarks_used,
            "factorisations": result.factorisations, "cg_iterations": result.cg_iterations,
            "diagnostics": result.diagnostics, "seconds": result.seconds,
        }
        save_target(Target(result.vertices, result.observed, result.alpha, result.pose, meta), out_path)
        return {"sample": str(sample_path), "ok": True, "scan_residual_mm": result.scan_residual_mm,
                "target_rms_mm": result.target_rms_mm, "seconds": result.seconds}
    except Exception as exc:  # one bad sample must not stop the batch
        return {"sample": str(sample_path), "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "trace": traceback.format_exc(limit=3), "seconds": time.perf_counter() - start}


def register_dataset(data_dir, out_dir, model_path=None, config=None, n_jobs=1, scheduler=None, progress=True):
    """Register every sample of a data set.

    Parameters
    ----------
    data_dir : str or Path
        A data set (``manifest.json``, ``samples/``).
    out_dir : str or Path
    model_path : str or Path, optional
        Default: the model the data set was made with (its ``model.npz``).
    config : RegistrationConfig, optional
    n_jobs : int
    scheduler : str, optional
        Address of a Dask scheduler; the same joblib code then runs on that cluster.

    Returns
    -------
    dict
        The summary, also written to ``OUT/summary.json``.
    """
    from joblib import Parallel, delayed, parallel_config
    from tqdm import tqdm

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    manifest = read_manifest(data_dir)
    if model_path is None:
        model_path = data_dir / manifest.get("model", {}).get("file", "model.npz")
    load_model(model_path)  # fail early, before any work, on an unreadable model
    config = config or RegistrationConfig()
    config_dict = asdict(config)
    settings_path = out_dir / "settings.json"
    settings = {"data": str(data_dir.resolve()), "model": str(Path(model_path).resolve()), "registration": config_dict}
    if settings_path.is_file():
        old = json.loads(settings_path.read_text())
        if old != settings:
            raise ValueError(f"{settings_path}: {out_dir} holds targets made from other data, model or settings; "
                             "use a new --out directory")
    else:
        write_json(settings_path, settings)
    samples = [data_dir / s["file"] for s in manifest["samples"]]
    todo = [s for s in samples if not target_path(out_dir, s).is_file()]
    start = time.perf_counter()
    records = []
    single = n_jobs != 1 or scheduler is not None
    calls = (delayed(register_one)(str(model_path), str(s), str(target_path(out_dir, s)), config_dict, single)
             for s in todo)
    context = nullcontext()
    client = None
    if scheduler is not None:
        from dask.distributed import Client

        client = Client(scheduler)
        context = parallel_config(backend="dask")
    try:
        with context:
            jobs = Parallel(n_jobs=-1 if scheduler else n_jobs, return_as="generator_unordered")(calls)
            for record in tqdm(jobs, total=len(todo), desc="register", unit="scan", disable=not progress):
                records.append(record)
    finally:
        if client is not None:
            client.close()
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
        "mean_scan_residual_mm": float(np.mean([r["scan_residual_mm"] for r in every])) if every else None,
        "mean_target_rms_mm": float(np.mean([r["target_rms_mm"] for r in every])) if every else None,
        "mean_seconds_per_scan": float(np.mean([r["seconds"] for r in every])) if every else None,
        "wall_seconds": elapsed,
    }
    write_json(out_dir / "summary.json", summary)
    return summary
