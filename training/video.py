"""A synthetic head-pose video with ground truth: ``d3dmm synth --video``.

One identity of the synthetic data sets (:mod:`training.faces`) rendered frame by frame by the
same renderer and scene as ``d3dmm synth`` (:mod:`training.synth`), moving smoothly: yaw sweeps
of +-``YAW_SWEEP_DEG``, nods, a little roll, small translations and scale changes, the light
turning and dimming. Into that, as a tracker meets them in a real video: short occlusions (a
hand-sized patch over part of the face), a few motion-blurred frames, and a stretch where the
face slides out of the picture, stays away and comes back.

A video directory holds ``frames/NNNNNN.png`` (RGB), ``truth.csv`` (per frame: ``frame``,
``yaw_deg``, ``pitch_deg``, ``roll_deg``, ``tx``, ``ty``, ``scale``, ``in_frame``, ``occluded``,
``blurred``, then ``x0, y0 ... x67, y67`` the true landmarks, px) and ``video.json`` (the
settings, the events' frame ranges, the identity's shape coefficients). Frame ``i``'s randomness
comes from (seed, i) alone, so a rerun keeps the frames already written (resume after a kill)
and writes the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.fileio import atomic_path, read_json, write_json, write_text
from d3dmm.render.renderer import Light, MeshRenderer

from .faces import IdentitySource
from .scene import clutter, compose
from .synth import DEPTH_OFFSET_MM

VIDEO_FORMAT_VERSION = 1
VIDEO_STREAM = 7  # frame randomness: SeedSequence([seed, VIDEO_STREAM, frame])
BACKGROUND_STREAM = 8
YAW_SWEEP_DEG = 40.0
NOD_DEG = 15.0
ROLL_DEG = 6.0
FPS = 30.0
# Events, as fractions of the video's length: (start, frames).
OCCLUSIONS = ((0.30, 5), (0.86, 5))
BLURRED = (0.18, 0.47, 0.75)
# The face leaves over EXIT_FRAMES (sliding right), stays away AWAY_FRAMES, comes back over EXIT_FRAMES.
LEAVE_AT, EXIT_FRAMES, AWAY_FRAMES = 0.58, 8, 12


@dataclass(frozen=True)
class FrameTruth:
    """One frame's ground truth: pose, where the events are, the true landmarks."""

    pose: WeakPerspectivePose
    occluder: tuple | None  # (x0, y0, x1, y1) px
    blur_px: float  # motion-blur length (0: sharp)
    light: Light


def _ranges(n_frames):
    """Frame ranges ``[a, b)`` of the events for a video of ``n_frames``."""
    occl = [(int(f * n_frames), int(f * n_frames) + k) for f, k in OCCLUSIONS]
    leave = int(LEAVE_AT * n_frames)
    away = (leave + EXIT_FRAMES, leave + EXIT_FRAMES + AWAY_FRAMES)
    return {"occluded": occl, "blurred": [int(f * n_frames) for f in BLURRED],
            "exit": (leave, away[0]), "away": away, "return": (away[1], away[1] + EXIT_FRAMES)}


def frame_truth(i, n_frames, width, height, ppm, seed):
    """The ground truth of frame ``i`` (deterministic in its arguments).

    Returns
    -------
    FrameTruth
    """
    t = i / FPS
    length = n_frames / FPS
    # Sweeps and nods at incommensurate periods, so poses mix.
    yaw = YAW_SWEEP_DEG * np.sin(2 * np.pi * t / min(4.0, length / 2))
    pitch = NOD_DEG * np.sin(2 * np.pi * t / 2.7 + 0.5)
    roll = ROLL_DEG * np.sin(2 * np.pi * t / 3.9 + 1.0)
    tx = width / 2 + 0.05 * width * np.sin(2 * np.pi * t / 5.3)
    ty = height / 2 + 0.04 * height * np.sin(2 * np.pi * t / 4.1 + 2.0)
    scale = ppm * (1.0 + 0.06 * np.sin(2 * np.pi * t / 6.1))
    r = _ranges(n_frames)
    # The face slides right, out of the picture, and back (smooth in and out).
    shift = 0.0
    if r["exit"][0] <= i < r["exit"][1]:
        shift = 0.5 - 0.5 * np.cos(np.pi * (i - r["exit"][0]) / EXIT_FRAMES)
    elif r["away"][0] <= i < r["away"][1]:
        shift = 1.0
    elif r["return"][0] <= i < r["return"][1]:
        shift = 0.5 + 0.5 * np.cos(np.pi * (i - r["return"][0]) / EXIT_FRAMES)
    tx += shift * (0.5 * width + 180.0 * scale)
    pose = WeakPerspectivePose.from_euler(scale, yaw, pitch, roll, tx, ty, DEPTH_OFFSET_MM)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), VIDEO_STREAM, int(i)]))
    occluder = None
    for a, b in r["occluded"]:
        if a <= i < b:
            # A hand-sized patch over the lower or upper half of the face, drifting across it.
            side = 60.0 * scale
            cx = tx + (i - a - (b - a) / 2) * 8.0 * scale
            cy = ty + (25.0 if (a // 7) % 2 else -20.0) * scale
            occluder = (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)
    blur = float(12.0 + 4.0 * rng.uniform()) if i in r["blurred"] else 0.0
    # The light turns slowly round the face and dims and brightens.
    angle = 2 * np.pi * t / 7.0
    direction = np.array([0.6 * np.sin(angle), -0.3 + 0.3 * np.cos(angle), -1.0])
    ambient = 0.3 + 0.12 * np.sin(2 * np.pi * t / 5.0)
    light = Light(direction=tuple(direction / np.linalg.norm(direction)), ambient=float(ambient),
                  diffuse=float(0.75 + 0.2 * np.sin(2 * np.pi * t / 3.3)))
    return FrameTruth(pose, occluder, blur, light)


def _motion_blur(image, length, angle_rad):
    """``image`` blurred along a line of ``length`` px at ``angle_rad`` (a fast head turn)."""
    k = int(np.ceil(length)) | 1
    kernel = np.zeros((k, k), np.float32)
    c = k // 2
    dx, dy = np.cos(angle_rad) * c, np.sin(angle_rad) * c
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REPLICATE)


def render_frame(model, face, truth, background, width, height, ppm, seed, i, shadows=False):
    """Frame ``i`` as ``(H, W, 3)`` uint8 RGB."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), VIDEO_STREAM, int(i), 1]))
    renderer = MeshRenderer(truth.pose.to_camera(face.vertices, ppm), model.triangles)
    rendering = renderer.render(height, width, ppm, albedo=face.albedo, light=truth.light, shadows=shadows)
    image = compose(rendering, background, rng)
    if truth.occluder is not None:
        x0, y0, x1, y1 = (int(round(v)) for v in truth.occluder)
        centre, axes = ((x0 + x1) // 2, (y0 + y1) // 2), ((x1 - x0) // 2, (y1 - y0) // 2)
        cv2.ellipse(image, centre, axes, 20.0, 0, 360, (196, 150, 120), -1)
    if truth.blur_px > 0:
        image = _motion_blur(image, truth.blur_px, 0.0)  # the yaw sweep moves the face sideways
    return image


def truth_landmarks(model, face, pose):
    """(68, 2) float, px: the identity's landmark vertices projected (NaN where the model defines none)."""
    out = np.full((68, 2), np.nan)
    defined = model.defined_landmarks
    out[defined] = pose.project(face.vertices[model.landmark_ids[defined]])
    return out


TRUTH_COLUMNS = ["frame", "yaw_deg", "pitch_deg", "roll_deg", "tx", "ty", "scale", "in_frame", "occluded", "blurred"]


def synthesize_video(out, model, n_frames=300, seed=0, width=640, height=480, pixels_per_mm=1.5, identity=0,
                     detail_mm=0.45, albedo_detail=0.04, shadows=False, progress=True):
    """Write a synthetic video directory (see the module's description).

    Parameters
    ----------
    out : str or Path
        The directory (made; frames already there are kept, so a rerun resumes).
    model : MorphableModel
    n_frames : int
        At least 70 (the events need room: the face is back in the picture from frame 68 of 70).
    seed : int
    width, height : int, px
    pixels_per_mm : float
        The face's mean scale, px/mm.
    identity : int
        Which identity of the data set seed ``seed`` (training.faces).
    shadows : bool
        Cast shadows (a second ray cast per frame).

    Returns
    -------
    dict
        What ``video.json`` holds.

    Raises
    ------
    ValueError
        For fewer than 60 frames, a directory holding a video of other settings.
    """
    if int(n_frames) < 70:
        raise ValueError(f"--frames: expected at least 70 (the occlusions, blur and the face leaving need room), "
                         f"got {n_frames}")
    out = Path(out)
    settings = {"n_frames": int(n_frames), "seed": int(seed), "width": int(width), "height": int(height),
                "pixels_per_mm": float(pixels_per_mm), "identity": int(identity), "detail_mm": float(detail_mm),
                "albedo_detail": float(albedo_detail), "shadows": bool(shadows)}
    manifest_path = out / "video.json"
    if manifest_path.exists():
        old = read_json(manifest_path, "video manifest")
        if not isinstance(old, dict) or old.get("settings") != settings:
            raise ValueError(f"{manifest_path}: this directory holds a video made with other settings; "
                             "use a new --out directory")
    face = IdentitySource(model, seed, detail_mm, albedo_detail).identity(int(identity))
    background = clutter(height, width, np.random.default_rng(np.random.SeedSequence([int(seed), BACKGROUND_STREAM])))
    rows = []
    for i in tqdm(range(n_frames), desc="video", unit="frame", disable=not progress):
        truth = frame_truth(i, n_frames, width, height, pixels_per_mm, seed)
        path = out / "frames" / f"{i:06d}.png"
        if not path.is_file():  # a frame left half-written never has this name (atomic_path)
            image = render_frame(model, face, truth, background, width, height, pixels_per_mm, seed, i, shadows)
            with atomic_path(path) as tmp:
                if not cv2.imwrite(str(tmp), np.ascontiguousarray(image[..., ::-1])):
                    raise OSError(f"{path}: could not be written as a PNG")
        lm = truth_landmarks(model, face, truth.pose)
        known = lm[np.isfinite(lm).all(axis=1)]
        in_frame = bool(np.all((known >= 0) & (known < [width, height])))
        rows.append([i, *truth.pose.euler, truth.pose.tx, truth.pose.ty, truth.pose.scale, int(in_frame),
                     int(truth.occluder is not None), int(truth.blur_px > 0), *lm.reshape(-1)])
    header = TRUTH_COLUMNS + [f"{a}{k}" for k in range(68) for a in "xy"]
    text = ",".join(header) + "\n" + "\n".join(",".join(_cell(v) for v in row) for row in rows) + "\n"
    write_text(out / "truth.csv", text)
    manifest = {"format": "d3dmm-video", "format_version": VIDEO_FORMAT_VERSION, "settings": settings,
                "fps": FPS, "frames": "frames/%06d.png", "events": _ranges(n_frames),
                "alpha_mm": face.alpha.tolist(),
                "camera": "orthographic (weak perspective): scale px/mm per frame in truth.csv"}
    write_json(manifest_path, manifest)
    return manifest


def _cell(v):
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return "nan" if not np.isfinite(v) else f"{float(v):.6g}"


def read_truth(folder):
    """A video directory's ``truth.csv`` as a dict of column name to ``(n_frames,)`` float array,
    plus ``landmarks`` ``(n_frames, 68, 2)``.

    Raises
    ------
    ValueError
        Naming the file, when it is missing or its header is not ``TRUTH_COLUMNS`` and the landmarks.
    """
    path = Path(folder) / "truth.csv"
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    header = lines[0].split(",") if lines else []
    if header[: len(TRUTH_COLUMNS)] != TRUTH_COLUMNS or len(header) != len(TRUTH_COLUMNS) + 136:
        raise ValueError(f"{path}: expected the columns {', '.join(TRUTH_COLUMNS)} then x0, y0 ... x67, y67")
    table = np.array([[float(v) for v in line.split(",")] for line in lines[1:]]).reshape(-1, len(header))
    out = {name: table[:, j] for j, name in enumerate(TRUTH_COLUMNS)}
    out["landmarks"] = table[:, len(TRUTH_COLUMNS) :].reshape(-1, 68, 2)
    return out
