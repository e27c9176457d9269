"""``d3dmm track``: a video or frame directory tracked into ``OUT``, resumable.

Outputs: ``OUT/track.csv`` (one row per frame as it is tracked: ``frame``, ``yaw_deg``,
``pitch_deg``, ``roll_deg``, ``tx``, ``ty``, ``scale``, ``redetected``, then ``x0, y0 ... x67,
y67``; empty cells where the face is lost), ``OUT/track.json`` (the summary: where the face was
lost, the re-detections, the identity with its uncertainty, the perspective pose per frame),
``OUT/angles.png`` (the angles over time) and ``OUT/overlay.mp4`` (or ``OUT/overlay/NNNNNN.png``
where OpenCV has no video codec). Rows are appended and flushed frame by frame and the tracker's
state is saved beside them (``OUT/state.json``, atomically) every ``CHECKPOINT_FRAMES``: a rerun
after an interruption keeps every row up to the last checkpoint and goes on from there.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.fileio import read_json, write_json
from d3dmm.track.pnp import camera_matrix, perspective_pose
from d3dmm.track.tracker import FrameFit

CSV_COLUMNS = ["frame", "yaw_deg", "pitch_deg", "roll_deg", "tx", "ty", "scale", "redetected"] + \
    [f"{a}{k}" for k in range(68) for a in "xy"]
CHECKPOINT_FRAMES = 10
STATE_VERSION = 1


def _row(fit):
    if fit.pose is None:
        return [str(fit.index)] + [""] * 6 + ["1"] + [""] * 136
    yaw, pitch, roll = fit.pose.euler
    values = [yaw, pitch, roll, fit.pose.tx, fit.pose.ty, fit.pose.scale]
    # Python floats: numpy's per-element isfinite and formatting cost most of a row's time.
    lm = [f"{v:.3f}" if math.isfinite(v) else "" for v in fit.landmarks.reshape(-1).tolist()]
    return [str(fit.index)] + [f"{v:.4f}" for v in values] + [str(int(fit.status == "redetected"))] + lm


def _state(tracker, index, records):
    p = tracker.previous
    ident = tracker.identity
    return {"version": STATE_VERSION, "frame": index, "records": records,
            "identity": {"n": ident.n, "mean": ident._mean.tolist(), "m2": ident._m2.tolist()},
            "filter": None if tracker.smooth._x is None else [tracker.smooth._x.tolist(), tracker.smooth._v.tolist()],
            "previous": None if p is None else {"index": p.index, "pose": p.raw_pose.full_vector.tolist(),
                                                "landmarks": p.landmarks.tolist(),
                                                "alpha_std": p.alpha_std.tolist()}}


def _restore(tracker, state):
    ident = tracker.identity
    ident.n = int(state["identity"]["n"])
    ident._mean = np.asarray(state["identity"]["mean"], dtype=float)
    ident._m2 = np.asarray(state["identity"]["m2"], dtype=float)
    if state.get("filter") is not None:
        tracker.smooth._x, tracker.smooth._v = (np.asarray(v, dtype=float) for v in state["filter"])
    p = state["previous"]
    if p is not None:
        pose = WeakPerspectivePose.from_vector(np.asarray(p["pose"], dtype=float))
        fit = FrameFit(p["index"], "tracked", pose=pose, raw_pose=pose, alpha_std=np.asarray(p["alpha_std"]),
                       landmarks=np.array(p["landmarks"], dtype=float))  # null (NaN) where the model has none
        tracker.previous = fit


def track(source, out, tracker, focal_px=None, progress=True, overlay=True):
    """Track every frame of ``source`` (a :class:`d3dmm.track.frames.FrameSource`) into ``out``.

    Returns
    -------
    dict
        What ``track.json`` holds.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, state_path = out / "track.csv", out / "state.json"
    header = ",".join(CSV_COLUMNS)
    start, records = 0, []
    if state_path.exists() and csv_path.exists():
        state = read_json(state_path, "track state")
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION or state.get("source") != str(source.path):
            raise ValueError(f"{state_path}: the state of another run (another input or d3dmm); use a new --out")
        lines = csv_path.read_text().splitlines()
        if not lines or lines[0] != header:
            raise ValueError(f"{csv_path}: not a track.csv of this d3dmm (its header differs); use a new --out")
        start = int(state["frame"]) + 1
        kept = [line for line in lines[1:] if line and int(line.split(",")[0]) < start]
        csv_path.write_text("\n".join([header, *kept]) + "\n")  # rows past the checkpoint are tracked again
        records = state["records"]
        _restore(tracker, state)
    else:
        csv_path.write_text(header + "\n")
    camera = camera_matrix(*source.size, focal_px)
    seconds = 0.0
    with open(csv_path, "a") as csv, tqdm(total=len(source) or None, initial=start, desc="track", unit="frame",
                                          disable=not progress) as bar:
        index = start - 1
        try:
            for index, image in source.frames(start):
                t0 = time.perf_counter()
                fit = tracker.step(index, image)
                seconds += time.perf_counter() - t0
                record = {"frame": index, "status": fit.status, "failure_probability": fit.failure_probability,
                          "settled": fit.settled}
                if fit.pose is not None:
                    ok = np.isfinite(fit.landmarks).all(axis=1)
                    shape = tracker._shape(fit.alpha_std)
                    rows = ok[tracker._defined]
                    record["perspective"] = perspective_pose(shape[rows], fit.landmarks[tracker._defined][rows],
                                                             camera, fit.pose)
                records.append(record)
                csv.write(",".join(_row(fit)) + "\n")
                csv.flush()
                bar.update()
                if (index + 1) % CHECKPOINT_FRAMES == 0:
                    write_json(state_path, {**_state(tracker, index, records), "source": str(source.path)})
        finally:
            if index >= start:
                write_json(state_path, {**_state(tracker, index, records), "source": str(source.path)})
    summary = summarise(records, tracker, camera, source)
    summary["seconds_tracking"] = seconds
    write_json(out / "track.json", summary)
    table = read_track_csv(csv_path)
    plot_angles(table, out / "angles.png")
    if overlay:
        summary["overlay"] = write_overlay(source, table, out)
        write_json(out / "track.json", summary)
    return summary


def _ranges(frames):
    """Consecutive runs of frame numbers as ``[first, last]`` pairs."""
    out = []
    for f in frames:
        if out and f == out[-1][1] + 1:
            out[-1][1] = f
        else:
            out.append([f, f])
    return out


def summarise(records, tracker, camera, source):
    lost = [r["frame"] for r in records if r["status"] == "lost"]
    return {"format": "d3dmm-track", "input": str(source.path), "frames": len(records),
            "size": list(source.size), "lost_frames": len(lost), "lost_ranges": _ranges(lost),
            "redetections": [r["frame"] for r in records if r["status"] == "redetected"],
            "identity": tracker.identity.state(), "camera_matrix": camera.tolist(),
            "adaptation": None if tracker.adaptive is None else tracker.adaptive.summary(),
            "per_frame": records}


def read_track_csv(path):
    """``track.csv`` as ``(frames (n,) int, values (n, 7) float, landmarks (n, 68, 2) float)`` (NaN where lost)."""
    lines = Path(path).read_text().splitlines()[1:]
    table = np.array([[float(v) if v else np.nan for v in line.split(",")] for line in lines if line])
    table = table.reshape(-1, len(CSV_COLUMNS))
    return table[:, 0].astype(int), table[:, 1:8], table[:, 8:].reshape(-1, 68, 2)


def plot_angles(table, path):
    """Yaw, pitch and roll against the frame number, re-detections marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from d3dmm.io.fileio import atomic_path

    frames, values, _ = table
    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=100)
    for j, name in enumerate(("yaw", "pitch", "roll")):
        ax.plot(frames, values[:, j], label=name)
    redetected = frames[values[:, 6] == 1]
    for f in redetected:
        ax.axvline(f, color="grey", lw=0.5, alpha=0.5)
    ax.set_xlabel("frame")
    ax.set_ylabel("degrees")
    ax.legend(loc="upper right")
    ax.set_title("head pose (grey: re-detected or lost)")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def _draw(image, landmarks, values):
    import cv2

    picture = np.ascontiguousarray((image if image.ndim == 3 else np.repeat(image[..., None], 3, 2))[..., ::-1])
    for x, y in landmarks:
        if np.isfinite(x):
            cv2.circle(picture, (int(round(x)), int(round(y))), 2, (0, 255, 0), -1)
    text = "yaw %.1f pitch %.1f roll %.1f" % tuple(values[:3]) if np.isfinite(values[0]) else "lost"
    cv2.putText(picture, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
    return picture


def write_overlay(source, table, out, fps=30.0):
    """The frames with the tracked landmarks and angles: ``overlay.mp4`` by OpenCV's ``VideoWriter``,
    or ``overlay/NNNNNN.png`` where it has no codec. Returns the name written."""
    import cv2

    from d3dmm.io.fileio import atomic_path

    _, values, landmarks = table
    with atomic_path(out / "overlay.mp4", suffix=".mp4") as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, source.size)
        if writer.isOpened():
            for index, image in source.frames(0):
                if index >= len(values):
                    break
                writer.write(_draw(image, landmarks[index], values[index]))
            writer.release()
            return "overlay.mp4"
    # No codec: the temporary file is gone with the context; PNG frames instead.
    (out / "overlay.mp4").unlink(missing_ok=True)
    for index, image in source.frames(0):
        if index >= len(values):
            break
        with atomic_path(out / "overlay" / f"{index:06d}.png") as tmp:
            cv2.imwrite(str(tmp), _draw(image, landmarks[index], values[index]))
    return "overlay/"
