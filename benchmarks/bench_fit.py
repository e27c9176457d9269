"""The fitter: latency on one core (ours and eos side by side), training time and memory,
per-stage held-out error, and landmark error before and after the cascade.

Prints one JSON object as its last line: ``fit_ms_median`` (5 stages, 68 landmarks,
from initial landmarks on a fresh image: normalisation, gradients and HOG included),
``start_ms_median`` (the landmark-based start alone), ``eos_fit_ms_median`` and
``fit_over_eos``, each fit's time the thread's CPU time on one core (wall-clock medians beside,
suffix ``_wall``), ``train_s`` (cascade: features and lambda selection),
``train_samples``, ``train_peak_mb``, ``stage_val_error``, ``landmark_px_initial``,
``landmark_px_final`` and more.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from d3dmm.io.builtin import builtin_model
from d3dmm.fit.canonical import landmark_box
from d3dmm.training.config import CascadeConfig, Config
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.sample import load_sample
from d3dmm.render.renderer import set_raycast_threads
from d3dmm.training.detector import disturb_box
from d3dmm.training.synth import synthesize
from d3dmm.training.train import load_training_set, train_fitter


def make_data(out, identities, per, seed):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = identities, per, seed
    synthesize(c, out, model=builtin_model(), n_jobs=2, progress=False)
    return out


def peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1000 augmented training samples (under 5 minutes)")
    args = parser.parse_args()
    ids, per, aug = (100, 2, 5) if args.quick else (434, 3, 5)
    model = builtin_model()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        make_data(tmp / "train", ids, per, 21)
        make_data(tmp / "test", 20, 1, 22)
        samples, targets = load_training_set(tmp / "train", progress=False)
        config = CascadeConfig(augmentations=aug)
        before = peak_mb()
        fitter, report = train_fitter(model, samples, targets, config, progress=False)
        out["train_s"] = report["cascade_seconds"]
        out["train_samples"] = report["augmented_samples"]
        out["train_peak_mb"] = peak_mb()
        out["train_peak_mb_before_training"] = before
        out["detector_train_s"] = report["detector_seconds"]
        out["initialisation_s"] = report["initialisation_seconds"]
        out["stage_val_error"] = [e["held_out"] for e in report["cascade_stage_errors"]]
        out["stage_train_error"] = [e["train"] for e in report["cascade_stage_errors"]]
        out["stages_kept"] = len(fitter.cascade.stages)
        out["detector_val_px"] = [e["held_out_px"] for e in report["detector_stage_errors"]]
        rng = np.random.default_rng(7)
        tests = [load_sample(f) for f in sorted((tmp / "test" / "samples").glob("*.npz"))]
        init_err, final_err, yaw0, yaw1, starts = [], [], [], [], []
        for s in tests:
            r = fitter.fit(s.image, box=disturb_box(landmark_box(s.landmarks), rng))
            starts.append(r.initial_landmarks)
            init_err.append(np.nanmean(np.linalg.norm(r.initial_landmarks - s.landmarks, axis=1)))
            final_err.append(np.nanmean(np.linalg.norm(r.landmarks - s.landmarks, axis=1)))
            truth = np.array(WeakPerspectivePose.from_vector(s.pose).euler)
            yaw0.append(np.abs(np.array(r.history[0][1].euler) - truth))
            yaw1.append(np.abs(np.array(r.pose.euler) - truth))
        out["landmark_px_initial"] = float(np.mean(init_err))
        out["landmark_px_final"] = float(np.mean(final_err))
        out["pose_error_deg_initial"] = np.mean(yaw0, axis=0).tolist()
        out["pose_error_deg_final"] = np.mean(yaw1, axis=0).tolist()
        # Latency on one core, with 5 stages (the trained ones, the last repeated if fewer were kept).
        stages = list(fitter.cascade.stages)
        while len(stages) < 5:
            stages.append(stages[-1])
        fitter.cascade.stages = stages[:5]
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        set_raycast_threads(1)
        cv2.setNumThreads(1)  # OpenCV's own pool too: a thread's CPU time would not count its workers
        eos = None
        try:
            from d3dmm.training.eos_baseline import EosFitter

            eos = EosFitter(model, fitter.cascade.n_shape)
        except ImportError:
            pass
        # Each fit timed by the thread's CPU time (time.thread_time), as bench_track: the process is
        # pinned to one core, and on a machine whose cores other jobs share, wall time counts their
        # turns too (the wall-clock medians are reported beside, ``*_wall``).
        clocks = {"cpu": time.thread_time, "wall": time.perf_counter}
        times = {c: {"fit": [], "start": [], "eos": []} for c in clocks}

        def timed(key, call):
            t = {c: clock() for c, clock in clocks.items()}
            call()
            for c, clock in clocks.items():
                times[c][key].append(clock() - t[c])

        with threadpool_limits(limits=1):
            for s, lm in zip(tests, starts):
                fitter.fit(s.image, landmarks=lm)  # warm caches on this image size once
                break
            for _ in range(5):
                for s, lm in zip(tests, starts):
                    timed("fit", lambda: fitter.fit(s.image, landmarks=lm))
                    timed("start", lambda: fitter.initial_estimate(lm))  # the landmark-based start alone
                    if eos is not None:
                        timed("eos", lambda: eos.fit(lm, s.image.shape[:2]))
        for clock, suffix in (("cpu", ""), ("wall", "_wall")):
            t = times[clock]
            out["fit_ms_median" + suffix] = 1000 * float(np.median(t["fit"]))
            out["start_ms_median" + suffix] = 1000 * float(np.median(t["start"]))
            out["eos_fit_ms_median" + suffix] = 1000 * float(np.median(t["eos"])) if t["eos"] else None
        if out["eos_fit_ms_median"]:
            out["fit_over_eos"] = out["fit_ms_median"] / out["eos_fit_ms_median"]
        out["fit_stages_timed"] = 5
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
