"""Video head-pose tracking on the synthetic video (issue 25): accuracy, jitter, re-detections,
recovery and speed of ``d3dmm track`` against fitting every frame alone.

The video is ``d3dmm synth --video`` (training/video.py; seed 0, 640 x 480, 300 frames, 200 with
``--quick``). The per-frame fit is ``Fitter.default().fit(frame)``, what ``d3dmm fit`` does with the
default fitter (the face detector, dlib's landmarks, the contour-aware start); where its face
detector finds no face it gives nothing. The tracker is ``d3dmm track``'s (the default fitter, its
learned failure check, the pose filter). Angles are compared with the truth on the frames where
the face is wholly in the picture and not covered, and where both found it (``common_frames``:
the per-frame fit misses the turned faces, so on every trackable frame the tracker is scored apart,
``track_mae_all_deg``).

Prints one JSON line: ``track_mae_deg``, ``frame_mae_deg``, ``jitter_track_deg``,
``jitter_frame_deg`` (each the mean over yaw, pitch and roll; jitter is the standard deviation of an
angle's second difference over runs of consecutive found frames), ``track_fps`` (frames tracked
without detection, on one core: thread pools limited to 1, the process pinned to one CPU; the
detections' time apart, ``detect_ms``; the tracking thread's CPU time, ``time.thread_time``, as the
machine's cores are shared: wall-clock frames per second beside it, ``track_fps_wall``), ``redetections_per_100`` (on the occlusion-free part: no
occlusion, blur or leaving within 5 frames; the first frame's detection not counted),
``recovery_frames`` (from the first frame the face is back wholly in the picture to the first
frame tracked on it again, landmarks within 0.1 of the face's size), the same with ``_adapt`` for
online adaptation on, the same with ``_aam`` for ``--method aam`` (an AAM built from 40 renders of
other identities, inverse compositional; its MAE on the frames where it and the per-frame fit found
the face, ``frame_mae_deg_aam_frames`` the per-frame fit's there), the same with ``_aam_adapt`` for
it with its update matrix adapted (``--method aam --adapt``, d3dmm/track/aam_adapt.py; scored on the
frames where both AAM runs found the face, ``common_frames_aam_adapt``, the unadapted run's MAE there
``track_mae_deg_aam_on_adapt_frames``); the joint fit's ``joint_k3_rmse_mm``, ``joint_k5_rmse_mm``, ``single_rmse_mm``
(depth RMSE of the shape under the true pose, ``ours``) and the same ``_by_method`` (``ours_joint``,
``landmark_joint`` and ``mff_joint``; single views: ``ours``, ``landmark_contour``, ``mff``) on K-view sets of 8 identities (20 without ``--quick``); and ``bars`` (each
issue bar, met or not).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits


def pin_one_core():
    """Pin the process to one CPU, OpenCV's thread pool to one thread (the tracking thread's CPU
    time would not count the pool's workers); the numpy pools are limited where the runs are."""
    import cv2

    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]})
    cv2.setNumThreads(1)
    return cpus[-1]


def jitter(angles):
    """Std of the second difference per angle over runs of three consecutive found frames: (3,)."""
    d2 = angles[2:] - 2 * angles[1:-1] + angles[:-2]
    d2 = d2[np.isfinite(d2).all(axis=1)]
    return d2.std(axis=0) if len(d2) > 2 else np.full(3, np.nan)


def clean_frames(truth, events, n, margin=5):
    """(n,) bool: frames with no occlusion, blur or the face leaving within ``margin`` frames."""
    bad = np.zeros(n, bool)
    spans = [*events["occluded"], (events["exit"][0], events["return"][1])] + [(b, b + 1) for b in events["blurred"]]
    for a, b in spans:
        bad[max(a - margin, 0): min(b + margin, n)] = True
    return ~bad & (truth["in_frame"] > 0)


def run_tracker(tracker, images):
    """Per frame: (angles (n, 3), statuses, landmarks (n, 68, 2), tracked seconds list, detect seconds list,
    tracked wall seconds list). Seconds are the tracking thread's CPU time (``time.thread_time``): on a
    machine whose cores other processes share, wall time counts their turns too (``track_fps_wall``)."""
    n = len(images)
    angles, lms = np.full((n, 3), np.nan), np.full((n, 68, 2), np.nan)
    statuses, tracked_s, detect_s, wall_s = [], [], [], []
    for i, image in enumerate(images):
        t0, w0 = time.thread_time(), time.perf_counter()
        fit = tracker.step(i, image)
        dt, wall = time.thread_time() - t0, time.perf_counter() - w0
        (tracked_s if fit.status == "tracked" else detect_s).append(dt)
        if fit.status == "tracked":
            wall_s.append(wall)
        statuses.append(fit.status)
        if fit.pose is not None:
            angles[i] = fit.pose.euler
            lms[i] = fit.landmarks
    return angles, statuses, lms, tracked_s, detect_s, wall_s


def scores(angles, statuses, lms, tracked_s, detect_s, wall_s, truth, events, usable, common, prefix=""):
    n = len(statuses)
    true = np.column_stack([truth["yaw_deg"], truth["pitch_deg"], truth["roll_deg"]])
    clean = clean_frames(truth, events, n)
    redetected = np.array([s == "redetected" for s in statuses])
    redetected[0] = False  # the first frame must be detected
    size = np.nanmax(np.ptp(truth["landmarks"], axis=1), axis=1)
    dist = np.linalg.norm(lms - truth["landmarks"], axis=2)
    seen = np.isfinite(dist).any(axis=1)
    nme = np.full(n, np.inf)  # lost frames: no landmarks
    nme[seen] = np.nanmean(dist[seen], axis=1) / size[seen]
    back = events["away"][1] + int(np.argmax(truth["in_frame"][events["away"][1]:] > 0))
    good = [i for i in range(back, n) if statuses[i] != "lost" and nme[i] < 0.1]
    found = np.isfinite(angles[:, 0])
    out = {
        "track_mae_deg": float(np.abs(angles[common] - true[common]).mean()),
        "track_mae_by_angle_deg": np.abs(angles[common] - true[common]).mean(axis=0).round(3).tolist(),
        "track_mae_all_deg": float(np.abs(angles[usable & found] - true[usable & found]).mean()),
        "tracked_fraction": float((usable & found).sum() / usable.sum()),
        "jitter_track_deg": float(np.nanmean(jitter(np.where(clean[:, None], angles, np.nan)))),
        "track_fps": float(len(tracked_s) / sum(tracked_s)),
        "track_fps_wall": float(len(wall_s) / sum(wall_s)),
        "detect_ms": float(1e3 * np.mean(detect_s)) if detect_s else None,
        "redetections_per_100": float(100 * redetected[clean].sum() / clean.sum()),
        "recovery_frames": int(good[0] - back) if good else None,
        "lost_frames": int(sum(s == "lost" for s in statuses)),
    }
    return {k + prefix: v for k, v in out.items()}


def joint_scores(fitter, n_identities):
    """Depth RMSE (mm) of the shape under the true pose: single-view fits against joint fits of
    K = 3 and 5 views of one identity (training/joint_views.py's plan), scored on the same first
    three views, by the evaluation's methods (training/methods: ``ours`` and ``ours_joint``,
    ``landmark_contour`` and ``landmark_joint``, ``mff`` and ``mff_joint``, each from the fitter as
    ``d3dmm evaluate`` takes them), from the renders' landmarks."""
    from d3dmm.training.config import Config, DataConfig
    from d3dmm.training.joint_views import VIEW_PLAN, shape_rmse_mm, view_sets
    from d3dmm.training.methods.base import Start
    from d3dmm.training.methods.registry import REGISTRY

    model = fitter.model
    fitter = _replace_landmarker(fitter)
    config = Config()
    pairs = {"ours": "ours_joint", "landmark_contour": "landmark_joint", "mff": "mff_joint"}  # single: joint
    methods = {name: REGISTRY[name](model, config).from_fitter(fitter) for pair in pairs.items() for name in pair}
    data = DataConfig(seed=5, samples_per_identity=len(VIEW_PLAN), height=240, width=320, pixels_per_mm=0.9)
    rows = {(name, k): [] for name in pairs for k in (1, 3, 5)}
    for views in view_sets(model, n_identities, len(VIEW_PLAN), data=data):
        starts = [Start(v.landmarks.astype(float)) for v in views]
        scored = views[:3]
        for single, joint in pairs.items():
            rows[single, 1].append(np.mean([shape_rmse_mm(model, methods[single].fit_image(v.image, st).alpha, v)
                                            for v, st in zip(scored, starts)]))
            for k in (3, 5):
                shared = methods[joint].fit_images([v.image for v in views[:k]], starts[:k])[0].alpha
                rows[single, k].append(np.mean([shape_rmse_mm(model, shared, v) for v in scored]))
    m = {key: float(np.mean(v)) for key, v in rows.items()}
    return {"joint_identities": n_identities, "joint_k3_rmse_mm": m["ours", 3], "joint_k5_rmse_mm": m["ours", 5],
            "single_rmse_mm": m["ours", 1],
            "joint_k3_rmse_mm_by_method": {joint: m[single, 3] for single, joint in pairs.items()},
            "joint_k5_rmse_mm_by_method": {joint: m[single, 5] for single, joint in pairs.items()},
            "single_rmse_mm_by_method": {single: m[single, 1] for single in pairs}}


def build_test_aam(model, progress=False):
    """An AAM (issue 23's, inverse compositional) from 40 renders of 20 other identities at the
    video's face size (training.aam.build)."""
    from d3dmm.training.aam.build import build_aam
    from d3dmm.training.aam.data import load_aam_images
    from d3dmm.training.config import AAMConfig, Config
    from d3dmm.training.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        c = Config()
        c.data.identities, c.data.samples_per_identity, c.data.seed, c.data.pixels_per_mm = 20, 2, 31, 1.5
        synthesize(c, Path(tmp) / "ds", model=model, progress=progress)
        images, shapes, identities = load_aam_images(Path(tmp) / "ds")
        return build_aam(images, shapes, identities, AAMConfig(cootes=False, fitter="icia"))


def _replace_landmarker(fitter):
    """The fitter with its own landmark detector as landmarker: every cascade stage runs (the
    renders' landmarks are given, as the fitter's own detector's would be)."""
    import copy

    out = copy.copy(fitter)
    out.landmarker = fitter.detector
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="200 frames (about 5 minutes)")
    parser.add_argument("--video", metavar="DIR", help="the synthetic video directory (made there if missing)")
    args = parser.parse_args()
    n_frames = 200 if args.quick else 300
    cpu = pin_one_core()
    import cv2

    from d3dmm.fit.fitter import Fitter
    from d3dmm.io.builtin import builtin_model
    from d3dmm.track.tracker import Tracker
    from d3dmm.training.default_fitter import default_fitter_path
    from d3dmm.training.track_check import default_check
    from d3dmm.training.video import read_truth, synthesize_video

    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        video = Path(args.video) if args.video else Path(tmp) / "video"
        t0 = time.perf_counter()
        manifest = synthesize_video(video, builtin_model(), n_frames=n_frames, seed=0, progress=False)
        synth_s = time.perf_counter() - t0
        truth = read_truth(video)
        events = manifest["events"]
        images = [np.ascontiguousarray(cv2.imread(str(video / "frames" / f"{i:06d}.png"))[..., ::-1])
                  for i in range(n_frames)]
        fitter = Fitter.default(progress=False)
        check = default_check(default_fitter_path(), fitter, progress=False)

        # Every frame alone, as d3dmm fit does.
        frame_angles = np.full((n_frames, 3), np.nan)
        t0 = time.perf_counter()
        for i, image in enumerate(images):
            try:
                frame_angles[i] = fitter.fit(image).pose.euler
            except ValueError:  # NoFaceError: the face detector found none
                pass
        frame_s = time.perf_counter() - t0

        true = np.column_stack([truth["yaw_deg"], truth["pitch_deg"], truth["roll_deg"]])
        usable = (truth["in_frame"] > 0) & (truth["occluded"] == 0)
        out = {"frames": n_frames, "cpu": cpu, "synth_s": round(synth_s, 1), "frame_fit_s": round(frame_s, 1)}
        runs = {}
        for prefix, adapt in (("", False), ("_adapt", True)):
            runs[prefix] = run_tracker(Tracker(fitter, check=check, adapt=adapt), images)
        found_all = usable & np.isfinite(frame_angles[:, 0])
        for r in runs.values():
            found_all &= np.isfinite(r[0][:, 0])
        for prefix, r in runs.items():
            out.update(scores(*r, truth, events, usable, found_all, prefix))
        clean = clean_frames(truth, events, n_frames)
        out.update({
            "frame_mae_deg": float(np.abs(frame_angles[found_all] - true[found_all]).mean()),
            "frame_mae_by_angle_deg": np.abs(frame_angles[found_all] - true[found_all]).mean(axis=0).round(3).tolist(),
            "frame_found_fraction": float((usable & np.isfinite(frame_angles[:, 0])).sum() / usable.sum()),
            "jitter_frame_deg": float(np.nanmean(jitter(np.where(clean[:, None], frame_angles, np.nan)))),
            "common_frames": int(found_all.sum()),
        })
        from d3dmm.track.aam_path import AAMTracker

        t0 = time.perf_counter()
        aam = build_test_aam(fitter.model)
        aam_run = run_tracker(AAMTracker(fitter, aam), images)
        out.update(scores(*aam_run, truth, events, usable, found_all & np.isfinite(aam_run[0][:, 0]), "_aam"))
        out["frame_mae_deg_aam_frames"] = float(np.abs(frame_angles[found_all & np.isfinite(aam_run[0][:, 0])]
                                                       - true[found_all & np.isfinite(aam_run[0][:, 0])]).mean())
        out["aam_s"] = round(time.perf_counter() - t0, 1)
        # The AAM path with its update matrix adapted, scored on the frames both AAM runs found (and the others).
        t0 = time.perf_counter()
        adapted_run = run_tracker(AAMTracker(fitter, aam, adapt=True), images)
        both = found_all & np.isfinite(aam_run[0][:, 0]) & np.isfinite(adapted_run[0][:, 0])
        out.update(scores(*adapted_run, truth, events, usable, both, "_aam_adapt"))
        out["track_mae_deg_aam_on_adapt_frames"] = float(np.abs(aam_run[0][both] - true[both]).mean())
        out["common_frames_aam"] = int((found_all & np.isfinite(aam_run[0][:, 0])).sum())
        out["common_frames_aam_adapt"] = int(both.sum())
        out["aam_adapt_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        out.update(joint_scores(fitter, 8 if args.quick else 20))
        out["joint_s"] = round(time.perf_counter() - t0, 1)
    out["bars"] = {
        "track_mae_le_0.7_frame": out["track_mae_deg"] <= 0.7 * out["frame_mae_deg"],
        "redetections_le_2_per_100": out["redetections_per_100"] <= 2,
        "recovery_le_5_frames": out["recovery_frames"] is not None and out["recovery_frames"] <= 5,
        "jitter_le_0.5_frame": out["jitter_track_deg"] <= 0.5 * out["jitter_frame_deg"],
        "fps_ge_200": out["track_fps"] >= 200,
        "joint_k3_le_0.8_single": out["joint_k3_rmse_mm"] <= 0.8 * out["single_rmse_mm"],
        "joint_k5_le_k3": out["joint_k5_rmse_mm"] <= out["joint_k3_rmse_mm"],
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
