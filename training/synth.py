"""Synthetic depth/image data sets: ``d3dmm synth``.

A data set directory holds ``manifest.json``, ``model.npz`` (the model the faces
were drawn for), ``samples/NNNNNN.npz`` (the sample schema of ``d3dmm.io.sample``) and,
on request, ``previews/NNNNNN.png``. Sample ``i`` shows identity
``i // samples_per_identity``; its randomness comes from its own seed, derived from
(data-set seed, sample index), so the files are byte-identical whatever ``-j`` is,
and a rerun keeps what is already written (resume after a kill).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from d3dmm.io.fileio import read_json, write_json
from d3dmm.io.model_io import model_fingerprint, save_model_npz
from d3dmm.io.models import cached_model, load_model
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.render.renderer import MeshRenderer
from d3dmm.io.sample import Sample, load_sample, save_sample
from d3dmm.workers import worker_task

from .annotation import annotate, annotator_offsets
from .config import DataConfig, data_settings
from .defects import add_depth_noise, defect_flags
from .faces import IdentitySource
from .scene import clutter, compose, random_light

DATASET_FORMAT_VERSION = 1
SAMPLE_STREAM = 2
EFFECTS_STREAM = 3
DEPTH_OFFSET_MM = 1000.0


def sample_rng(seed, index):
    return np.random.default_rng(np.random.SeedSequence([int(seed), SAMPLE_STREAM, int(index)]))


def identity_name(index):
    return f"id{index:05d}"


def make_sample(model, identities, data, index, view=None):
    """Generate sample ``index`` of a data set.

    Parameters
    ----------
    model : MorphableModel
    identities : IdentitySource
    data : DataConfig
    index : int
    view : (yaw_deg, pitch_deg), optional
        The head's yaw and pitch instead of random ones (roll 0): a view plan's (every other
        draw of the sample is as without it). Default: ``data.views``' view of the sample
        (the identity's sample ``j`` takes view ``j % V``), or random without a plan.

    Returns
    -------
    Sample
    """
    rng = sample_rng(data.seed, index)
    identity_index = index // data.samples_per_identity
    face = identities.identity(identity_index)
    h, w = data.height, data.width
    ppm = data.pixels_per_mm * (1.0 + data.scale_jitter * rng.uniform(-1, 1))
    angles = [rng.uniform(-data.yaw_deg, data.yaw_deg), rng.uniform(-data.pitch_deg, data.pitch_deg),
              rng.uniform(-data.roll_deg, data.roll_deg)]
    if view is None and data.views:
        view = data.views[index % data.samples_per_identity % len(data.views)]
    if view is not None:
        angles = [float(view[0]), float(view[1]), 0.0]
    pose = WeakPerspectivePose.from_euler(
        ppm,
        yaw=angles[0],
        pitch=angles[1],
        roll=angles[2],
        tx=w / 2 + rng.uniform(-0.06, 0.06) * w,
        ty=h / 2 + rng.uniform(-0.06, 0.06) * h,
        depth_offset=DEPTH_OFFSET_MM + rng.uniform(-50, 50),
    )
    camera_vertices = pose.to_camera(face.vertices, ppm)
    renderer = MeshRenderer(camera_vertices, model.triangles)
    light = random_light(rng)
    if data.specular > 0:
        # Its own stream, so switching highlights on or off changes no other draw of the sample.
        effects = np.random.default_rng(np.random.SeedSequence([int(data.seed), EFFECTS_STREAM, int(index)]))
        light = replace(light, specular=data.specular * effects.uniform(0.5, 1.5), shininess=effects.uniform(8.0, 32.0))
    rendering = renderer.render(h, w, ppm, albedo=face.albedo, light=light, shadows=data.shadows)
    face_pixels = len(rendering.pixels)
    if face_pixels == 0:
        raise ValueError(f"sample {index}: the face falls outside the {w}x{h} image")
    image = compose(rendering, clutter(h, w, rng), rng)
    keep = ~defect_flags(model, rendering, rng, data.defects)
    valid_px = rendering.pixels[keep]
    points = np.full((h * w, 3), np.nan, dtype=np.float32)
    points[valid_px, 0] = (valid_px % w) / ppm
    points[valid_px, 1] = (valid_px // w) / ppm
    points[valid_px, 2] = add_depth_noise(rendering.hit_depth[keep], rng, data.depth_noise_mm)
    points = points.reshape(h, w, 3)
    visible_vertices = renderer.visible()
    landmarks_vertices = np.full((68, 2), np.nan)
    defined = model.defined_landmarks
    landmarks_vertices[defined] = pose.project(face.vertices[model.landmark_ids[defined]])
    landmarks = landmarks_vertices
    if data.landmarks == "annotated":
        landmarks = annotate(model, face.vertices, face.albedo, pose, landmarks_vertices,
                             annotator_offsets(data.seed, data.annotator_bias), data.annotator_jitter, rng)
    visible = np.zeros(68, dtype=bool)
    visible[defined] = visible_vertices[model.landmark_ids[defined]]
    invalid_fraction = float(1.0 - keep.mean())
    return Sample(
        image=image,
        points=points,
        landmarks=landmarks.astype(np.float32),
        landmarks_visible=visible,
        identity=identity_name(identity_index),
        pixels_per_mm=ppm,
        depth_complete=rendering.depth.astype(np.float32),
        pose=pose.full_vector,
        alpha=face.alpha,
        vertices=camera_vertices,
        landmarks_vertices=landmarks_vertices.astype(np.float32),
        landmark_convention=data.landmarks,
        meta={
            "index": index,
            "identity_index": identity_index,
            "invalid_fraction": invalid_fraction,
            "face_pixels": face_pixels,
            "floor_rms_mm": face.floor_rms_mm,
            "yaw_pitch_roll_deg": list(pose.euler),
        },
    )


def _sample_path(out, index):
    return Path(out) / "samples" / f"{index:06d}.npz"


def _complete_meta(path):
    """The meta of a sample file that exists and loads in full, else None."""
    if not path.is_file():
        return None
    try:
        return load_sample(path).meta
    except ValueError:
        return None


def made_with(fingerprint, data_dict):
    """What a sample records of the run that made it (its meta's ``made_with``): the data set
    seed, the model's fingerprint and the ``[data]`` settings. A resumed run keeps a sample
    only when they are its own."""
    return {"seed": data_dict["seed"], "model": fingerprint, "data": data_dict}


def check_kept_samples(out, n_samples, made):
    """Refuse a directory whose samples another run made (another seed, model or ``[data]``),
    before any work: resuming must not mix two data sets. Samples that record no run (an
    older d3dmm) or do not load are made again."""
    from d3dmm.io.fileio import NpzReader

    for index in range(n_samples):
        path = _sample_path(out, index)
        if not path.exists():
            continue
        try:
            meta = NpzReader(path, fields=("meta",)).json("meta", optional=True)
        except ValueError:
            continue  # unreadable: made again
        recorded = meta.get("made_with") if isinstance(meta, dict) else None
        if recorded is None or recorded == made:
            if isinstance(meta, dict) and meta.get("index", index) != index:
                raise ValueError(f"{path}: sample {meta.get('index')!r} of its data set, at the place of sample "
                                 f"{index}; use a new --out directory")
            continue
        recorded = recorded if isinstance(recorded, dict) else {}
        if recorded.get("seed") != made["seed"]:
            what = f"seed {recorded.get('seed')!r}, this run's is {made['seed']!r}"
        elif recorded.get("model") != made["model"]:
            what = f"the model of fingerprint {recorded.get('model')}, this run's is {made['model']}"
        else:
            data = recorded.get("data") if isinstance(recorded.get("data"), dict) else {}
            keys = sorted(k for k in made["data"] if data.get(k) != made["data"][k])
            what = f"other [data] settings ({', '.join(keys) or 'unknown'})"
        raise ValueError(f"{path}: made by an earlier run with {what}; use a new --out directory")


def _generate(out, model_path, data_dict, indices, previews, single_thread, made=None):
    data = DataConfig(**data_dict)
    model = cached_model(model_path)
    # One BLAS thread everywhere: a matrix product's bits must not depend on -j.
    with worker_task(single_thread, one_blas_thread=True):  # single_thread: in a pool's worker process
        return _generate_chunk(out, model, data, indices, previews, made)


def _generate_chunk(out, model, data, indices, previews, made=None):
    identities = IdentitySource(model, data.seed, data.detail_mm, data.albedo_detail)
    results = []
    for index in indices:
        path = _sample_path(out, index)
        try:
            meta = _complete_meta(path)  # a sample left corrupt by an earlier crash is made again
            if meta is not None and made is not None and meta.get("made_with") != made:
                meta = None  # made by an older d3dmm, which recorded no run (check_kept_samples refuses others')
            if meta is None:
                sample = make_sample(model, identities, data, index)
                if made is not None:
                    sample.meta["made_with"] = made
                save_sample(sample, path, compress=data.compress)
                meta = sample.meta
                if previews:
                    write_preview(sample, Path(out) / "previews" / f"{index:06d}.png")
            results.append({"index": index, "ok": True, "meta": meta})
        except Exception as exc:  # one bad sample must not stop the batch
            results.append({"index": index, "ok": False, "error": f"{type(exc).__name__}: {exc}"})
    return results


def write_preview(sample, path):
    """A PNG of the image with its landmarks beside the depth (grey, black = invalid)."""
    import cv2

    from d3dmm.io.fileio import atomic_path

    image = sample.image if sample.image.ndim == 3 else np.repeat(sample.image[..., None], 3, axis=2)
    image = np.ascontiguousarray(image[..., ::-1])
    for (x, y), vis in zip(sample.landmarks, sample.landmarks_visible):
        if np.isfinite(x):
            cv2.circle(image, (int(round(x)), int(round(y))), 2, (0, 255, 0) if vis else (0, 0, 255), -1)
    depth = sample.depth
    valid = np.isfinite(depth)
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        grey[valid] = np.clip(255 - (depth[valid] - lo) / max(hi - lo, 1e-6) * 215, 40, 255).astype(np.uint8)
    panel = np.concatenate([image, np.repeat(grey[..., None], 3, axis=2)], axis=1)
    with atomic_path(path, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), panel)


def synthesize(config, out, n_jobs=1, previews=None, model=None, model_source="builtin", progress=True):
    """Write a synthetic data set.

    Parameters
    ----------
    config : Config
        ``config.data`` sets the data set; ``config.model`` the model when ``model`` is None.
    out : str or Path
        Output directory (created; existing samples are kept).
    n_jobs : int
        joblib worker processes.
    previews : bool, optional
        Overrides ``config.data.previews``.
    model : MorphableModel, optional
    model_source : str
        How the model was given, recorded in the manifest.

    Returns
    -------
    dict
        The manifest.
    """
    from joblib import Parallel, delayed
    from tqdm import tqdm

    from d3dmm.io.models import model_from_config

    out = Path(out)
    data = config.data
    previews = data.previews if previews is None else previews
    manifest_path = out / "manifest.json"
    n_samples = data.identities * data.samples_per_identity
    data_dict = data_settings(data)
    if manifest_path.exists():
        old = read_json(manifest_path, "manifest")
        if not isinstance(old, dict) or old.get("data") != data_dict:
            raise ValueError(f"{manifest_path}: this directory holds a data set made with other [data] settings; "
                             "use a new --out directory")
    if model is None:
        model, model_source = model_from_config(config.model)
    fingerprint = model_fingerprint(model)
    model_path = out / "model.npz"
    if model_path.exists():
        kept = model_fingerprint(load_model(model_path))
        if kept != fingerprint:
            raise ValueError(f"{model_path}: this directory holds a data set of another model (fingerprint {kept}) "
                             f"than the one given ({fingerprint}); use a new --out directory")
    made = made_with(fingerprint, data_dict)
    check_kept_samples(out, n_samples, made)
    if not model_path.is_file():
        save_model_npz(model, model_path)
    start = time.perf_counter()
    # Whole identities per chunk, so no identity's face is made twice.
    per = data.samples_per_identity
    chunk = per * max(1, min(max(1, 8 // per), data.identities // (4 * max(n_jobs, 1))))
    chunks = [list(range(i, min(i + chunk, n_samples))) for i in range(0, n_samples, chunk)]
    results = []
    jobs = Parallel(n_jobs=n_jobs, return_as="generator_unordered")(
        delayed(_generate)(str(out), str(model_path), data_dict, c, previews, n_jobs != 1, made) for c in chunks
    )
    with tqdm(total=n_samples, desc="synth", unit="sample", disable=not progress) as bar:
        for part in jobs:
            results.extend(part)
            bar.update(len(part))
    elapsed = time.perf_counter() - start
    results.sort(key=lambda r: r["index"])
    ok = [r for r in results if r["ok"]]
    manifest = {
        "format": "d3dmm-dataset",
        "format_version": DATASET_FORMAT_VERSION,
        "data": data_dict,
        "model": {"file": "model.npz", "source": model_source, "metadata": model.metadata,
                  "n_vertices": model.n_vertices, "n_components": model.n_components, "fingerprint": fingerprint},
        "n_samples": n_samples,
        "n_identities": data.identities,
        "samples": [
            {"file": f"samples/{r['index']:06d}.npz", "identity": identity_name(r["meta"]["identity_index"]),
             "invalid_fraction": r["meta"]["invalid_fraction"], "floor_rms_mm": r["meta"]["floor_rms_mm"]}
            for r in ok
        ],
        "failures": [{"index": r["index"], "error": r["error"]} for r in results if not r["ok"]],
        "invalid_fraction_mean": float(np.mean([r["meta"]["invalid_fraction"] for r in ok])) if ok else None,
        "model_floor_rms_mm": float(np.mean([r["meta"]["floor_rms_mm"] for r in ok])) if ok else None,
        "seconds": elapsed,
    }
    write_json(manifest_path, manifest)
    return manifest
