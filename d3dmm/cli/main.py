"""The ``d3dmm`` command line.

Subcommands that generate or learn live in ``training`` and are imported inside
their handlers, so ``d3dmm`` itself imports neither ``training`` nor ``registration``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from d3dmm._version import __version__


def _int_at_least(minimum):
    """An argparse type: an integer of at least ``minimum`` (argparse names the option in its error)."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected at least {minimum}, got {value}")
        return value

    return parse


def _add_config(p):
    p.add_argument("--config", metavar="FILE", help="TOML config (every key has a default)")


def _add_model(p, default):
    p.add_argument("--model", metavar="PATH",
                   help=f"model file (.npz, BFM 2009 .mat, BFM 2017 .h5; default {default}; overrides [model] path)")
    p.add_argument("--landmarks", metavar="TOML",
                   help="eos landmark mapping (needed for BFM files; replaces a .npz's landmarks; overrides [model] landmarks)")
    p.add_argument("--regions", metavar="JSON", help="region file (optional; overrides [model] regions)")


def _model(args, config, default=None):
    """The model of ``--model``/``--landmarks``/``--regions`` and ``[model]``: ``(model, source)``."""
    from d3dmm.io.models import model_from_config

    return model_from_config(config.model, args.model, args.landmarks, args.regions, default=default)


def _cmd_synth(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    if args.video:
        return _synth_video(args, config)
    data = config.data
    for key in ("identities", "samples_per_identity", "seed"):
        value = getattr(args, key)
        if value is not None:
            setattr(data, key, value)
    data.validate("command line [data]")
    from d3dmm.training.synth import synthesize

    model, source = _model(args, config)
    manifest = synthesize(config, args.out, n_jobs=args.jobs, previews=args.previews or None, model=model,
                          model_source=source)
    summary = {k: manifest[k] for k in ("n_samples", "invalid_fraction_mean", "model_floor_rms_mm", "seconds")}
    summary["failures"] = len(manifest["failures"])
    print(json.dumps(summary))
    return 1 if manifest["failures"] else 0


def _synth_video(args, config):
    """``d3dmm synth --video``: one identity's head moving through a video (training/video.py)."""
    from d3dmm.training.video import synthesize_video

    model, _ = _model(args, config)
    data = config.data
    seed = data.seed if args.seed is None else args.seed
    manifest = synthesize_video(args.out, model, n_frames=args.frames, seed=seed, width=data.width,
                                height=data.height)
    print(json.dumps({"frames": manifest["settings"]["n_frames"], "events": manifest["events"]}))
    return 0


def _cmd_track(args):
    from d3dmm.track.frames import FrameSource
    from d3dmm.track.run import track

    source = FrameSource(args.input)  # bad input is refused before the fitter loads
    if args.method == "aam":
        return _track_aam(args, source)
    from d3dmm.fit.fitter import Fitter
    from d3dmm.track.smoothing import PoseFilter
    from d3dmm.track.tracker import Tracker

    if args.fitter:
        fitter = Fitter.load(args.fitter)
        fitter_path = Path(args.fitter).resolve()
    else:
        from d3dmm.training.default_fitter import default_fitter_path

        fitter = Fitter.default()
        fitter_path = default_fitter_path()
    from d3dmm.training.track_check import default_check  # learned on first use, cached

    check = default_check(fitter_path, fitter)
    smooth = PoseFilter(1.0, 0.0) if args.raw else PoseFilter()
    tracker = Tracker(fitter, check=check, adapt=args.adapt, smooth=smooth)
    summary = track(source, args.out, tracker, focal_px=args.focal_px, overlay=not args.no_overlay)
    print(json.dumps({k: summary[k] for k in ("frames", "lost_frames", "lost_ranges")}
                     | {"redetections": len(summary["redetections"]),
                        "identity_settled": summary["identity"]["settled"]}))
    return 0


def _track_aam(args, source):
    """``d3dmm track --method aam``: the AAM of ``--aam`` from frame to frame (d3dmm/track/aam_path.py)."""
    import importlib.util

    if importlib.util.find_spec("d3dmm.aam.fitters") is None:
        raise ValueError("--method aam needs the AAM (d3dmm aam)")
    if not args.aam:
        raise ValueError("--method aam: give the AAM file with --aam PATH")
    from d3dmm.aam.model import load_aam
    from d3dmm.fit.fitter import Fitter
    from d3dmm.track.aam_path import AAMTracker
    from d3dmm.track.run import track

    aam = load_aam(args.aam)
    fitter = Fitter.load(args.fitter) if args.fitter else Fitter.default()
    summary = track(source, args.out, AAMTracker(fitter, aam, adapt=args.adapt), focal_px=args.focal_px,
                    overlay=not args.no_overlay)
    print(json.dumps({k: summary[k] for k in ("frames", "lost_frames", "lost_ranges")}
                     | {"redetections": len(summary["redetections"])}))
    return 0


def _cmd_model(args):
    from d3dmm.training.config import load_config
    from d3dmm.io.model_io import save_model_npz

    config = load_config(args.config)
    report = None
    if args.targets:
        if not args.out:
            raise ValueError("--targets: give --out MODEL.npz for the model learnt from the targets")
        from d3dmm.training.model_building import build_model

        template = _model(args, config)[0] if args.model else None
        model, report = build_model(args.targets, data_dir=args.data, template=template, method=args.method,
                                    n_components=args.components, missing=args.missing)
    else:
        if args.data:
            raise ValueError("--data: only with --targets (the data set the targets were registered from)")
        model, _ = _model(args, config)
    if args.out:
        save_model_npz(model, args.out)
    info = {
        "n_vertices": model.n_vertices,
        "n_triangles": int(len(model.triangles)),
        "n_components": model.n_components,
        "landmarks_defined": int(len(model.defined_landmarks)),
        "regions": {k: int(v.sum()) for k, v in sorted(model.regions.items())},
        "std_mm_first": [round(float(s), 3) for s in model.std[:5]],
        "metadata": model.metadata,
    }
    print(json.dumps(info, indent=2))
    return 0


def _cmd_register(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    from d3dmm.registration.batch import register_dataset

    if args.landmark_source is not None:
        config.registration.landmark_source = args.landmark_source
    model, source = _model(args, config, default=_dataset_model(args.data))
    summary = register_dataset(args.data, args.out, model=model, config=config.registration, n_jobs=args.jobs,
                               scheduler=args.scheduler, model_source=source)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}))
    for failure in summary["failures"]:
        print(f"failed: {failure['sample']}: {failure['error']}", file=sys.stderr)
    return 1 if summary["failed"] else 0


def _dataset_model(data_dir):
    """A data set's own model file (its manifest may name another than ``model.npz``)."""
    from d3dmm.io.dataset import Dataset

    return Dataset(data_dir).model_path


def _cmd_train(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    import time

    from d3dmm.io.fileio import write_json
    from d3dmm.training.methods.registry import regularised_methods
    from d3dmm.training.train import load_training_set, train_complete_fitter

    start = time.perf_counter()
    model, _ = _model(args, config, default=_dataset_model(args.data))
    # The images stay in their files, read when needed: memory does not grow with the set.
    samples, targets = load_training_set(args.data, args.targets, model=model, hold_images=False)
    # With each face detector's box correction (for photos) and the baselines' lambdas (for evaluate).
    fitter, report = train_complete_fitter(model, samples, targets, config,
                                           baselines=regularised_methods(config.evaluation.methods))
    out, report_path = Path(args.out), train_report_path(args.out)
    fitter.save(out)
    errors = report["cascade_stage_errors"]
    report = {"fitter": str(out), "cascade_stages": len(fitter.cascade.stages), **report,
              "seconds": time.perf_counter() - start}
    write_json(report_path, report)
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(f"wrote {out}: {report['cascade_stages']} of at most {config.cascade.stages} cascade stages kept, "
              f"held-out error {errors[-1]['held_out']:.3f} (start {errors[0]['held_out']:.3f}), "
              f"{report['seconds']:.0f} s; report {report_path}")
    return 0


def train_report_path(fitter_path):
    """Where ``d3dmm train`` writes its report: ``FITTER.json`` beside ``FITTER.npz``."""
    path = Path(fitter_path)
    return path.with_name(path.name + ".json") if path.suffix == ".json" else path.with_suffix(".json")


def _cmd_aam(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    import time

    from d3dmm.aam.model import save_aam
    from d3dmm.training.aam import build_aam, load_aam_images
    from d3dmm.training.aam.appearance import check_method

    if args.appearance is not None:
        config.aam.appearance = args.appearance
    check_method(config.aam.appearance)  # before the images are read
    start = time.perf_counter()
    images, shapes, identities = load_aam_images(args.data)
    aam = build_aam(images, shapes, identities, config.aam, source=args.data, progress=True)
    save_aam(aam, args.out)
    levels = ", ".join(f"{info['pixels']} px" for info in aam.meta["per_level"])
    print(f"wrote {args.out}: {len(images)} images of {len(set(identities))} identities, {aam.shape.n_modes} shape "
          f"modes, {len(aam.levels)} levels ({levels}), {aam.features} features, {time.perf_counter() - start:.0f} s")
    return 0


# Exit codes: 1 some item of a batch failed (the others are done), 2 bad input or a file that
# cannot be read or written (nothing done), 3 no face found in some image (d3dmm fit), 130 interrupted.
EXIT_FAILED, EXIT_BAD_INPUT, EXIT_NO_FACE, EXIT_INTERRUPTED = 1, 2, 3, 130


def _cmd_fit(args):
    from d3dmm.fit.face_detector import make_face_detector
    from d3dmm.fit.fitter import Fitter, NoFaceError
    from d3dmm.io.image_io import check_image_file, read_image
    from d3dmm.fit.landmarker import make_landmarker

    box = None
    if args.box:
        try:
            box = tuple(float(v) for v in args.box.split(","))
        except ValueError:
            box = ()
        if len(box) != 4:
            raise ValueError(f"--box: expected 4 comma-separated numbers X0,Y0,X1,Y1, got {args.box!r}")
    # Every photo's header first: a bad or huge file is reported before a fitter is loaded or built.
    failed, images = 0, []
    for path in dict.fromkeys(args.images):  # the same file given twice is fitted once
        try:
            if not str(path).endswith(".npz"):
                check_image_file(path, args.max_pixels)
            images.append(path)
        except ValueError as exc:
            failed += 1
            print(f"{path}: error: {exc}", file=sys.stderr)
    if not images:
        return EXIT_FAILED
    from d3dmm.fit.face_detector import check_min_face
    from d3dmm.fit.result import check_outputs

    from .fit_outputs import check_earlier, plan_names, write_photo

    outputs = check_outputs(args.outputs.split(",")) if args.outputs else DEFAULT_FIT_OUTPUTS
    if args.min_face is not None:
        check_min_face(args.min_face)
    aam = None
    if args.landmarker == "aam":
        if not args.aam:
            raise ValueError("--landmarker aam: needs --aam AAM.npz (made by d3dmm aam)")
        from d3dmm.aam.model import load_aam

        aam = load_aam(args.aam)  # a bad file is refused before a fitter is loaded or built
    elif args.aam:
        raise ValueError("--aam: only with --landmarker aam")
    # Every file's name before anything is written (fit_outputs: the rule for names that clash).
    names = plan_names(images)
    if args.fitter:
        fitter = Fitter.load(args.fitter)
    else:
        fitter = Fitter.default()
    if args.face_detector or args.min_face is not None:
        fitter.face_detector = make_face_detector(args.face_detector, min_face=args.min_face)
    out = Path(args.out)
    if args.joint:
        return _fit_joint(fitter, images, names, outputs, out, args)
    no_face = 0
    # A sample file's box is the landmark box the fitter's own detector learned; a photo's
    # landmarker is the best installed. Each is made once (dlib's loads a 100 MB model).
    landmarkers = {}

    def landmarker(kind, name):
        if kind not in landmarkers:
            landmarkers[kind] = make_landmarker(name, fitter.detector, aam=aam)
        return landmarkers[kind]

    for path, rel in zip(images, names):
        stem = out / rel
        try:
            check_earlier(stem, path)
            image_box = box
            truth = ""
            if str(path).endswith(".npz"):
                # A sample file: its image, and a face box from its landmarks.
                from d3dmm.fit.canonical import landmark_box
                from d3dmm.io.sample import load_sample

                sample = load_sample(path)
                image = sample.image
                image_box = box or landmark_box(sample.landmarks)
                fitter.landmarker = landmarker("sample", args.landmarker or "ours")
                if sample.pose is not None:
                    from d3dmm.core.pose import WeakPerspectivePose

                    t_yaw, t_pitch, t_roll = WeakPerspectivePose.from_vector(sample.pose).euler
                    truth = f" (true {t_yaw:.1f} {t_pitch:.1f} {t_roll:.1f})"
            else:
                image = read_image(path, args.max_pixels, checked=True)  # its header was checked above
                fitter.landmarker = landmarker("photo", args.landmarker)
            fits = getattr(fitter.landmarker, "results", None)  # an AAM's: one per face, in order
            if fits is not None:
                fits.clear()
            if image_box is not None:
                faces = [(None, fitter.fit(image, box=image_box))]
            else:
                found = fitter.detect_faces(image)
                cap = args.max_faces or MAX_FACES
                if args.face is None and args.max_faces is None and len(found) > cap:
                    print(f"{path}: {len(found)} faces found; the {cap} best-scoring are fitted, {len(found) - cap} "
                          f"left (--max-faces K to choose)", file=sys.stderr)
                faces = fitter.fit_faces(image, max_faces=None if args.face is not None else cap, faces=found)
                if args.face is not None:
                    if args.face >= len(faces):
                        raise ValueError(f"--face {args.face}: the face detector found {len(faces)} face(s)")
                    faces = [faces[args.face]]
            info = {"image": str(path), "image_path": os.path.abspath(path),
                    "landmarker": getattr(fitter.landmarker, "name", "?")}
            face_info = None
            if fits is not None:
                # A diverged AAM fit kept its start shape: said per face, the command still succeeds.
                face_info = [{"landmarker_converged": bool(r.converged)} for r in fits[-len(faces):]]
                for k, r in enumerate(fits[-len(faces):]):
                    if not r.converged:
                        which = "" if len(faces) == 1 else f" face {k}"
                        print(f"{path}{which}: the AAM fit diverged ({r.reason}); its start shape is kept",
                              file=sys.stderr)
            write_photo(stem, image, faces, outputs, info, getattr(fitter.face_detector, "name", "?"), face_info)
            for k, (face, result) in enumerate(faces):
                yaw, pitch, roll = result.yaw_pitch_roll
                which = "" if len(faces) == 1 else f" face {k} (score {face.score:.2f})"
                print(f"{path}{which}: yaw {yaw:.1f} pitch {pitch:.1f} roll {roll:.1f}{truth}")
        except NoFaceError as exc:
            no_face += 1
            print(f"{path}: {exc}", file=sys.stderr)
        except (ValueError, OSError) as exc:  # one bad file must not stop the batch
            failed += 1
            print(f"{path}: error: {exc}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_NO_FACE if no_face else 0


# d3dmm fit's outputs unless --outputs says otherwise, and its cap on faces per photo unless
# --max-faces is given (said when reached: a crowd, or a texture the detector takes for faces).
DEFAULT_FIT_OUTPUTS = frozenset({"overlay", "mesh", "pts", "json"})
MAX_FACES = 100


def _fit_joint(fitter, paths, names, outputs, out, args):
    """``d3dmm fit --joint``: the images as views of one face, one shape for all (Fitter.fit_joint)."""
    from d3dmm.fit.landmarker import make_landmarker
    from d3dmm.io.image_io import read_image

    if len(paths) < 2:
        raise ValueError(f"--joint: expected at least 2 images of one face, got {len(paths)}")
    if any(str(p).endswith(".npz") for p in paths):
        raise ValueError("--joint: expected image files (not sample .npz files)")
    if args.landmarker:
        fitter.landmarker = make_landmarker(args.landmarker, fitter.detector)
    images = [read_image(p, args.max_pixels, checked=True) for p in paths]
    results = fitter.fit_joint(images)
    for path, rel, image, result in zip(paths, names, images, results):
        result.save(out / rel, image, {"image": str(path), "joint_views": [str(p) for p in paths]}, outputs)
        yaw, pitch, roll = result.yaw_pitch_roll
        print(f"{path}: yaw {yaw:.1f} pitch {pitch:.1f} roll {roll:.1f} (shape shared by {len(paths)} views)")
    return 0


def _cmd_crossval(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    from d3dmm.training.crossval import crossval

    crossval(config, args.out, scheduler=args.scheduler)
    print((Path(args.out) / "report.md").read_text())
    return 0


def _cmd_learning_curve(args):
    from d3dmm.training.config import load_config

    config = load_config(args.config)
    try:
        sizes = [int(v) for v in args.sizes.split(",")]
    except ValueError:
        raise ValueError(f"--sizes: expected comma-separated integers, got {args.sizes!r}") from None
    from d3dmm.training.learning_curve import learning_curve

    points = learning_curve(config, args.out, sizes, test_identities=args.test_identities, scheduler=args.scheduler)
    for p in points:
        means = {m: round(v["face"], 3) for m, v in p["summary"].items()}
        print(json.dumps({"identities": p["identities"], "face_rmse_mm": means}))
    return 0


def _cmd_evaluate(args):
    from d3dmm.training.config import load_config
    from d3dmm.fit.fitter import Fitter

    config = load_config(args.config)
    from d3dmm.training.crossval import evaluate

    evaluate(Fitter.load(args.fitter), args.data, args.out, config, targets_dir=args.targets)
    print((Path(args.out) / "report.md").read_text())
    return 0


def build_parser():
    parser = argparse.ArgumentParser(prog="d3dmm", description="Discriminative 3D Morphable Model fitting.")
    parser.add_argument("--version", action="version", version=f"d3dmm {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("synth", help="write a synthetic depth/image data set",
                       description="Write a synthetic data set of depth/image samples with ground truth.")
    _add_config(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (reruns resume)")
    _add_model(p, "the built-in model of [model]")
    p.add_argument("--identities", type=_int_at_least(1), help="number of identities (overrides [data])")
    p.add_argument("--samples-per-identity", type=_int_at_least(1), dest="samples_per_identity",
                   help="samples per identity")
    p.add_argument("--seed", type=_int_at_least(0), help="data set seed")
    p.add_argument("--previews", action="store_true", help="also write preview PNGs")
    p.add_argument("-j", "--jobs", type=_int_at_least(1), default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument("--video", action="store_true",
                   help="a synthetic head-pose video instead: OUT/frames/*.png, OUT/truth.csv (pose per frame), "
                        "OUT/video.json ([data] width, height and seed)")
    p.add_argument("--frames", type=_int_at_least(70), default=300, metavar="N",
                   help="--video: frames (at least 70; default 300)")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("track", help="track the head pose through a video or a directory of frames",
                       description="Writes OUT/track.csv (pose and landmarks per frame), OUT/track.json (where the "
                                   "face was lost, the identity, the perspective pose), OUT/angles.png and an "
                                   "overlay video; a rerun resumes an interrupted one.")
    p.add_argument("input", metavar="VIDEO_OR_FRAMES", help="a video file OpenCV opens, or a directory of images")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--fitter", metavar="PATH", help="a fitter from d3dmm train (default: the built-in model's)")
    p.add_argument("--method", choices=("ours", "aam"), default="ours",
                   help="ours: the fitter's cascade (default); aam: an AAM from d3dmm aam (--aam)")
    p.add_argument("--aam", metavar="PATH", help="--method aam: the AAM file (68 iBUG points)")
    p.add_argument("--adapt", action="store_true",
                   help="adapt to the video as it runs: the cascade's last stage (--method aam: the AAM's update "
                        "matrix)")
    p.add_argument("--raw", action="store_true", help="no temporal smoothing of the pose")
    p.add_argument("--focal-px", type=float, dest="focal_px", metavar="F",
                   help="the camera's focal length for the perspective pose, px (default the frame width)")
    p.add_argument("--no-overlay", action="store_true", dest="no_overlay", help="write no overlay video")
    p.set_defaults(func=_cmd_track)

    p = sub.add_parser("register", help="register the model onto every scan of a data set (regression targets)",
                       description="Non-rigid ICP with a 3DMM prior: one target file per sample, resumable.")
    _add_config(p)
    p.add_argument("--data", required=True, metavar="DIR", help="data set directory (manifest.json, samples/)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (reruns resume)")
    _add_model(p, "the data set's own model.npz")
    p.add_argument("-j", "--jobs", type=_int_at_least(1), default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address: run the batch on that cluster")
    p.add_argument("--landmark-source", choices=("image", "curvature", "both"),
                   help="what places the template: the samples' image landmarks, landmarks found on the scan by "
                        "its curvature, or both (image ones that disagree dropped); default [registration] "
                        "landmark_source (image)")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("train", help="train a fitter (landmark detector and cascade)",
                       description="Train the landmark detector and the discriminative cascade, and choose the "
                                   "baselines' lambdas on the same samples; writes one .npz and its report .json.")
    _add_config(p)
    p.add_argument("--data", required=True, metavar="DIR", help="data set directory")
    p.add_argument("--targets", metavar="DIR", help="registration output (d3dmm register); default the synthetic ground truth")
    _add_model(p, "the data set's own model.npz")
    p.add_argument("--out", required=True, metavar="FITTER.npz",
                   help="the fitter; its training report (stage errors, lambdas, seconds) goes to FITTER.json")
    p.add_argument("--json", action="store_true", help="print the training report (JSON) instead of one line")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("fit", help="fit images with a trained fitter",
                       description="Writes per face (--outputs): the mesh (.ply), the fitted landmarks (.pts), the "
                                   "landmarker's (_detected.pts), _overlay.png and a .json with the pose, box and "
                                   "score, and per photo _faces.png with every face numbered; several faces get "
                                   "STEM_face0..., in score order. Exit 1: a file failed; 3: no face found.")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files, or sample .npz files (their landmarks give the box)")
    p.add_argument("--fitter", metavar="PATH",
                   help="a fitter from d3dmm train (default: the built-in model's, built on first use in about a "
                        "minute and cached)")
    p.add_argument("--box", metavar="X0,Y0,X1,Y1", help="face box (default: every face the face detector finds)")
    p.add_argument("--face", type=_int_at_least(0), metavar="N", help="fit only the N-th face found (0: the best-scoring)")
    p.add_argument("--max-faces", type=_int_at_least(1), dest="max_faces", metavar="K",
                   help="fit at most K faces, best first (default 100, said when reached)")
    p.add_argument("--face-detector", dest="face_detector", choices=("dlib", "dlib-cnn", "haar"),
                   help="default dlib's HOG detector when installed (the photos extra; its marginal detections "
                        "checked by dlib's CNN), else OpenCV's Haar cascade; dlib-cnn: the CNN alone (slow)")
    p.add_argument("--min-face", type=float, dest="min_face", metavar="PX",
                   help="the smallest face width to look for, px (at least 8; default 30 px in photos up to "
                        "640x480, up to 78 px in full-HD ones, so that a photo is searched within 2.2 million pixels)")
    p.add_argument("--outputs", metavar="NAME,...",
                   help="the files to write: overlay (STEM_overlay.png per face, STEM_faces.png), mesh (.ply), "
                        "pts (.pts, _detected.pts), json, depth (_depth.png 16-bit near bright, _depth.json), "
                        "npy (full-frame float depth in mm); default overlay,mesh,pts,json")
    p.add_argument("--landmarker", choices=("dlib", "ours", "aam"),
                   help="2D landmarks for photos: default dlib's 68-point predictor when installed, else the "
                        "fitter's own detector (always for sample .npz files); aam: an active appearance model "
                        "(--aam), started from the face box as the fitter's own detector is")
    p.add_argument("--aam", metavar="AAM.npz",
                   help="the active appearance model of --landmarker aam (made by d3dmm aam); a fit that diverges "
                        "keeps its start shape and STEM.json says \"landmarker_converged\": false")
    p.add_argument("--max-pixels", type=int, dest="max_pixels", default=100_000_000, metavar="N",
                   help="refuse images declaring more pixels than this, read from the header (default 1e8)")
    p.add_argument("--joint", action="store_true",
                   help="the images are views of one face: fit one shape for all and a pose per image")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("aam", help="build an active appearance model (a landmarker: d3dmm fit --landmarker aam)",
                       description="Procrustes shape PCA with the similarity folded in, a Delaunay reference frame "
                                   "per pyramid level, shape-free appearance PCA and the Cootes et al. (1998) "
                                   "update, from images and their 68 iBUG landmarks; writes one .npz.")
    _add_config(p)
    p.add_argument("--data", required=True, metavar="DIR",
                   help="a d3dmm data set (manifest.json), or a folder of images with .pts files beside them "
                        "(NAME.jpg with NAME.pts, 68 points); at least 10 images")
    p.add_argument("--out", required=True, metavar="AAM.npz")
    p.add_argument("--appearance", metavar="METHOD",
                   help="the appearance model: pca (default [aam] appearance), or ppca / bppca (probabilistic PCA with "
                        "the pixels off an image missing)")
    p.set_defaults(func=_cmd_aam)

    p = sub.add_parser("crossval", help="identity-disjoint cross-validation against the baselines",
                       description="Generates and registers the data if needed (reusing what exists), then per fold "
                                   "trains on the other identities and scores every method; resumable.")
    _add_config(p)
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address: register and run the folds on that cluster (shared file system)")
    p.set_defaults(func=_cmd_crossval)

    p = sub.add_parser("learning-curve", help="mean RMSE per method against the number of training identities",
                       description="One sample per identity; a fixed test set; per size, the fitter and the "
                                   "baselines' lambdas learn from the first N identities only. Resumable; writes "
                                   "learning_curve.json and learning_curve.png.")
    _add_config(p)
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--sizes", default="100,200,400,800,1600,2400", metavar="N,N,...",
                   help="training identity counts (default 100,200,400,800,1600,2400)")
    p.add_argument("--test-identities", type=_int_at_least(1), default=100, metavar="N")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler address: register and run the sizes on that cluster (shared file system)")
    p.set_defaults(func=_cmd_learning_curve)

    p = sub.add_parser("evaluate", help="score one trained fitter on a data set with the protocol",
                       description="Depth RMSE per method and region against the scans; results.json and report.md.")
    _add_config(p)
    p.add_argument("--fitter", required=True, metavar="FITTER.npz")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--targets", metavar="DIR", help="registration output, to score the targets too")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("model", help="describe, export or learn a morphable model",
                       description="Build or load a model, print its summary, optionally save it as .npz; with "
                                   "--targets, learn the shape model from registered scans (rigidly aligned, "
                                   "unobserved vertices missing) with the template's triangles, landmarks, "
                                   "regions and albedo.")
    _add_config(p)
    _add_model(p, "the built-in model of [model]; with --targets: the model the targets were registered with")
    p.add_argument("--out", metavar="FILE.npz", help="write the model in the d3dmm .npz format")
    p.add_argument("--targets", metavar="DIR", help="registration output (d3dmm register --out): learn the model "
                                                   "from its registered templates")
    p.add_argument("--data", metavar="DIR", help="with --targets: the registered data set (default the one the "
                                                "registration's settings.json records)")
    p.add_argument("--method", choices=("pca", "ppca", "bppca"), default="ppca",
                   help="with --targets: PCA with missing values by EM, probabilistic PCA (default) or Bayesian "
                        "PCA (ARD may keep fewer components)")
    p.add_argument("--components", type=_int_at_least(1), default=40, metavar="K",
                   help="with --targets: shape components (default 40; needs more than K usable scans)")
    p.add_argument("--missing", choices=("observed", "none"), default="observed",
                   help="with --targets: observed (default): vertices the registration filled from its prior are "
                        "missing (a vertex seen in fewer than max(3, K + 1) scans keeps its registered "
                        "positions); none: every registered vertex counts")
    p.set_defaults(func=_cmd_model)
    return parser


# What each command's --out is.
OUTPUT_KINDS = {"synth": "dir", "model": "file", "register": "dir", "train": "file", "fit": "dir", "track": "dir",
                "crossval": "dir", "learning-curve": "dir", "evaluate": "dir", "aam": "file"}
# The commands that hold their output directory's lock (d3dmm.io.lock) while they run: their
# --out ("out"), or the folder of train's fitter ("folder").
LOCKED_OUTPUTS = {"synth": "out", "register": "out", "train": "folder", "crossval": "out", "learning-curve": "out",
                  "evaluate": "out", "fit": "out", "track": "out", "aam": "folder"}
# 143: ended by SIGTERM (128 + 15), handled like Ctrl-C; 141: stdout closed early (128 + SIGPIPE).
EXIT_TERMINATED, EXIT_BROKEN_PIPE = 143, 141


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so it unwinds as Ctrl-C does (partial files removed)."""


def _terminate(signum, frame):
    raise Terminated()


def _output_lock(args):
    """The lock on the command's output directory (a no-op for commands that take none)."""
    from contextlib import nullcontext

    kind = LOCKED_OUTPUTS.get(args.command)
    if kind is None or not getattr(args, "out", None):
        return nullcontext()
    from d3dmm.io.lock import output_lock

    folder = Path(args.out) if kind == "out" else Path(args.out).parent
    return output_lock(folder, f"d3dmm {args.command}", recursive=kind == "out")


def _shutdown_workers():
    """End joblib's reusable worker pool inside the error boundary: left to the interpreter's
    exit, a Ctrl-C while it ends is a traceback and exit 0."""
    module = sys.modules.get("joblib.externals.loky.reusable_executor")
    executor = getattr(module, "_executor", None)
    if executor is not None:
        executor.shutdown(wait=True)


def _silence_stdout():
    """Point stdout at /dev/null, so the interpreter's last flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # not a real file (a test's capture)
        pass


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    import signal

    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: leave signals alone
        previous = None
    try:
        if getattr(args, "out", None) and args.command in OUTPUT_KINDS:
            from d3dmm.io.fileio import check_writable

            check_writable(args.out, OUTPUT_KINDS[args.command])  # before any long work
        with _output_lock(args):
            code = args.func(args)
        _shutdown_workers()
        sys.stdout.flush()  # inside the boundary: a closed pipe is reported here, not at exit
        return code
    except BrokenPipeError:  # `d3dmm model | head -1`: the reader has what it wanted
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except (ValueError, OSError) as exc:
        if args.debug:
            raise
        # A file-system error names its file: "OUT: Is a directory", say, not a traceback.
        if isinstance(exc, ValueError):
            message = exc
        else:
            message = f"{exc.filename}: {exc.strerror or exc}" if exc.filename else (exc.strerror or exc)
        print(f"d3dmm {args.command}: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        if args.debug:
            raise
        print(f"d3dmm {args.command}: error: out of memory (a count or size too large for this machine?)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print(f"d3dmm {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
