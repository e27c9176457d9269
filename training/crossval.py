"""Identity-disjoint cross-validation of the fitter against the baselines (``d3dmm crossval``).

Per fold, everything learned (landmark detector, cascade, the baseline's lambda) sees
only the training identities; every sample is tested exactly once, from landmarks the
fold's own detector finds in a disturbed face box, the same landmarks for every
method. Each fold's results are written atomically as it finishes, so a crashed run
resumes with the folds still missing.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from d3dmm.canonical import landmark_box
from d3dmm.fileio import save_npz, write_json, write_text
from d3dmm.model_io import load_model_npz
from d3dmm.pose import WeakPerspectivePose
from d3dmm.protocol import SampleScorer
from d3dmm.sample import load_image_and_landmarks, load_sample
from d3dmm.targets import load_target

from .baselines import landmark_linear_fit, mean_shape_fit
from .detector import disturb_box
from .train import TrainingImage, train_fitter

METHODS = ("ours", "landmark", "eos", "mean_shape", "targets")
FIGURE_METHODS = ("ours", "landmark")  # whose fits are kept for the Figure-8 panel
SPLIT_METHODS = ("ours", "landmark")  # whose error is split into shape and pose (two more renders each)
REGIONS = ("face", "facial_component")


def identity_folds(identities, n_folds, seed):
    """Fold index per sample: identities shuffled with ``seed`` and dealt round the folds.

    Raises
    ------
    ValueError
        When there are fewer identities than folds.
    """
    identities = np.asarray(identities)
    unique = np.unique(identities)
    if len(unique) < n_folds:
        raise ValueError(f"cross-validation: {len(unique)} identities cannot fill {n_folds} folds without overlap")
    order = np.random.default_rng(seed).permutation(unique)
    fold_of = {ident: i % n_folds for i, ident in enumerate(order)}
    return np.array([fold_of[i] for i in identities])


def _posed(model, sample, alpha, pose):
    """A fit's vertices ``(n, 3)`` in the sample's camera frame, mm."""
    return pose.to_camera(model.instance(alpha), sample.pixels_per_mm)


def _score(model, scorer, alpha, pose):
    return scorer.score(_posed(model, scorer.sample, alpha, pose))


def _pose_errors(pose, truth):
    yaw, pitch, roll = np.subtract(pose.euler, truth.euler)
    return {"yaw_deg": float(abs(yaw)), "pitch_deg": float(abs(pitch)), "roll_deg": float(abs(roll)),
            "scale_rel": float(abs(pose.scale / truth.scale - 1))}


def run_fold(model, files, targets, fold_of, fold, config, seed, fits_path=None):
    """Train on the other folds, test on this one; returns a JSON-serialisable record.

    Samples whose ``fold_of`` is negative are neither trained on nor tested. With
    ``fits_path``, the test samples' fits by the methods in ``FIGURE_METHODS``
    (shape coefficients ``(m, k)`` mm, full pose vectors ``(m, 7)``) go to that ``.npz``.
    """
    train_idx = np.flatnonzero((fold_of != fold) & (fold_of >= 0))  # a negative fold: left out
    test_idx = np.flatnonzero(fold_of == fold)
    # The image and landmarks only, not the 7 MB of depth: thousands of samples, read fast.
    images = [TrainingImage(*load_image_and_landmarks(files[i])) for i in train_idx]
    fitter, report = train_fitter(model, images, [targets[i] for i in train_idx], config.cascade, progress=False)
    rng = np.random.default_rng([seed, fold])
    c = config.cascade
    # The baseline's lambda: the lowest face RMSE on some training samples, from the detector's landmarks.
    pick = rng.choice(len(images), min(config.evaluation.lambda_samples, len(images)), replace=False)
    chosen = []
    for i in pick:
        s = load_sample(files[train_idx[i]])
        lm = fitter.detector.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
        chosen.append((SampleScorer(model, s), lm))
    lam_scores = [float(np.mean([_score(model, sc, *landmark_linear_fit(model, lm, lam=lam)).face for sc, lm in chosen]))
                  for lam in config.evaluation.landmark_lambdas]
    lam = float(config.evaluation.landmark_lambdas[int(np.argmin(lam_scores))])
    eos, eos_lam, eos_scores = _eos(model, fitter.cascade.n_shape), None, None
    if eos is not None:
        size = images[0].image.shape[:2]
        eos_scores = [float(np.mean([_score(model, sc, *eos.fit(lm, size, lambda_identity=v)).face for sc, lm in chosen]))
                      for v in config.evaluation.eos_lambdas]
        eos_lam = float(config.evaluation.eos_lambdas[int(np.argmin(eos_scores))])
    del images
    rows, kept = [], {m: ([], []) for m in FIGURE_METHODS}
    for i in test_idx:
        s = load_sample(files[i])
        lm = fitter.detector.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
        fits = {}
        row = score_sample(model, fitter, s, lm, lam, eos, eos_lam, targets[i], fits_out=fits)
        row.update(sample=str(files[i]), fold=int(fold), landmarks=np.round(lm, 2).tolist())
        rows.append(row)
        for m in FIGURE_METHODS:
            alpha = np.zeros(model.n_components)
            alpha[: len(fits[m][0])] = fits[m][0]
            kept[m][0].append(alpha)
            kept[m][1].append(fits[m][1].full_vector)
    if fits_path is not None:
        save_npz(fits_path, {f"{m}/{k}": np.asarray(v) for m, (a, p) in kept.items() for k, v in (("alpha", a), ("pose", p))})
    return {"fold": int(fold), "train_samples": int(len(train_idx)), "test_samples": int(len(test_idx)),
            "landmark_lambda": lam, "landmark_lambda_scores": lam_scores,
            "eos_lambda": eos_lam, "eos_lambda_scores": eos_scores,
            "cascade_stage_errors": report["cascade_stage_errors"], "samples": rows}


def _eos(model, n_components):
    """The eos baseline, or None when eos-py is not installed (the ``evaluation`` extra)."""
    try:
        from .eos_baseline import EosFitter
    except ImportError:
        return None
    try:
        return EosFitter(model, n_components)
    except ImportError:
        return None


def bootstrap_ratio(rows, method, region, n, seed):
    """95% interval of ``mean(method) / mean(landmark)`` over resampled test identities."""
    idents = np.array([r["identity"] for r in rows])
    unique = np.unique(idents)
    a = np.array([r[method][region] for r in rows])
    b = np.array([r["landmark"][region] for r in rows])
    groups = [np.flatnonzero(idents == u) for u in unique]
    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(n):
        pick = np.concatenate([groups[k] for k in rng.integers(len(groups), size=len(groups))])
        ratios.append(a[pick].mean() / b[pick].mean())
    return [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]


def score_sample(model, fitter, sample, landmarks, lam, eos=None, eos_lam=None, target=None, fits_out=None):
    """Every method's fit of one sample from the same initial landmarks, scored by the protocol.

    Parameters
    ----------
    fits_out : dict, optional
        Receives each method's ``(alpha, pose)`` (for figures).

    Returns
    -------
    dict
        Per method: RMSE per region (against the scan and the complete depth), the same
        after a rigid alignment (``*_rigid``), coverage, and pose errors when the sample
        has a true pose.
    """
    t0 = time.perf_counter()
    ours = fitter.fit(sample.image, landmarks=landmarks)
    seconds = time.perf_counter() - t0
    fits = {"ours": (ours.alpha, ours.pose), "landmark": landmark_linear_fit(model, landmarks, lam=lam),
            "mean_shape": mean_shape_fit(model, landmarks)}
    if target is not None:
        fits["targets"] = target
    if eos is not None:
        fits["eos"] = eos.fit(landmarks, sample.image.shape[:2], lambda_identity=eos_lam)
    if fits_out is not None:
        fits_out.update(fits)
    truth = WeakPerspectivePose.from_vector(sample.pose) if sample.pose is not None else None
    row = {"identity": sample.identity, "ours_seconds": seconds}
    scorer = SampleScorer(model, sample)
    for name, (alpha, pose) in fits.items():
        vertices = _posed(model, sample, alpha, pose)
        e, rigid = scorer.score(vertices), scorer.score_rigid(vertices)
        row[name] = {"face": e.face, "facial_component": e.facial_component, "face_complete": e.face_complete,
                     "facial_component_complete": e.facial_component_complete, "coverage": e.coverage,
                     "face_rigid": rigid.face, "facial_component_rigid": rigid.facial_component}
        if truth is not None:
            row[name].update(_pose_errors(pose, truth))
        if truth is not None and sample.alpha is not None and name in SPLIT_METHODS:
            # Where the error comes from: the fitted shape under the true pose, and the
            # true shape under the fitted pose (synthetic data only).
            row[name]["face_true_pose"] = _score(model, scorer, alpha, truth).face
            row[name]["face_true_shape"] = _score(model, scorer, sample.alpha, pose).face
    return row


def evaluate(fitter, data_dir, out, config, targets_dir=None, progress=True):
    """Score one trained fitter on a data set with the same protocol (``d3dmm evaluate``).

    The landmark fit uses the lambda the fitter's training chose, when it recorded one,
    else the middle of ``config.evaluation.landmark_lambdas``; eos likewise.

    Returns
    -------
    dict
        The summary written to ``OUT/results.json``.
    """
    from registration.batch import read_manifest

    out = Path(out)
    manifest = read_manifest(data_dir)
    model = fitter.model
    grid, eos_grid = config.evaluation.landmark_lambdas, config.evaluation.eos_lambdas
    lam = fitter.meta.get("landmark_lambda", grid[len(grid) // 2])
    eos = _eos(model, fitter.cascade.n_shape)
    eos_lam = fitter.meta.get("eos_lambda", eos_grid[len(eos_grid) // 2])
    rng = np.random.default_rng(config.evaluation.seed)
    c = config.cascade
    rows, failures = [], []
    for entry in tqdm(manifest["samples"], desc="evaluate", unit="sample", disable=not progress):
        path = Path(data_dir) / entry["file"]
        try:
            s = load_sample(path)
            target = None
            if targets_dir is not None:
                tpath = Path(targets_dir) / "targets" / path.name
                if tpath.is_file():
                    t = load_target(tpath)
                    target = (t.alpha, t.pose)
            lm = fitter.detector.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
            row = score_sample(model, fitter, s, lm, lam, eos, eos_lam, target)
            row["sample"] = str(path)
            rows.append(row)
        except ValueError as exc:
            failures.append({"sample": str(path), "error": str(exc)})
    if not rows:
        raise ValueError(f"{data_dir}: no sample could be scored ({failures[:3]})")
    if targets_dir is not None and any("targets" not in r for r in rows):
        rows = [r for r in rows if "targets" in r]
    result = summarise(rows, config.evaluation.bootstrap, config.evaluation.seed)
    write_json(out / "results.json", {"summary": result, "samples": rows, "failures": failures,
                                      "n_samples": len(rows), "landmark_lambda": lam, "eos_lambda": eos_lam})
    write_text(out / "report.md", report_markdown(result, f"Evaluation of one fitter: {len(rows)} samples"))
    return result


def summarise(rows, bootstrap=1000, seed=0):
    """Mean RMSE per method and region, and each method's ratio to the landmark-based fit
    with a bootstrap interval over test identities."""
    summary = {}
    methods = [m for m in METHODS if m in rows[0]]
    for m in methods:
        summary[m] = {r: float(np.mean([row[m][r] for row in rows])) for r in REGIONS}
        for key in ("face_rigid", "facial_component_rigid", "yaw_deg", "pitch_deg", "roll_deg", "scale_rel",
                    "face_true_pose", "face_true_shape"):
            if key in rows[0][m]:
                summary[m][key] = float(np.mean([row[m][key] for row in rows]))
    for m in methods:
        summary[m]["ratio_to_landmark"] = {r: summary[m][r] / summary["landmark"][r] for r in REGIONS}
        summary[m]["ratio_to_landmark_ci95"] = {r: bootstrap_ratio(rows, m, r, bootstrap, seed) for r in REGIONS}
    return summary


def report_markdown(summary, title, figures=()):
    """A table like the paper's Table II, as Markdown, then the rigidly aligned errors and the figures."""
    lines = [f"# {title}", "",
             "Mean depth RMSE (mm) against the scan, offset removed; ratio to the landmark-based fit.", "",
             "| method | facial component | full face | ratio (component) [95% CI] | ratio (face) [95% CI] "
             "| yaw err (deg) | pitch err (deg) |",
             "|---|---|---|---|---|---|---|"]
    for m in METHODS:
        if m not in summary:
            continue
        s = summary[m]
        ratio, ci = s["ratio_to_landmark"], s["ratio_to_landmark_ci95"]
        lines.append(f"| {m} | {s['facial_component']:.3f} | {s['face']:.3f} | "
                     f"{ratio['facial_component']:.3f} [{ci['facial_component'][0]:.2f}, {ci['facial_component'][1]:.2f}] | "
                     f"{ratio['face']:.3f} [{ci['face'][0]:.2f}, {ci['face'][1]:.2f}] | "
                     f"{s.get('yaw_deg', float('nan')):.2f} | {s.get('pitch_deg', float('nan')):.2f} |")
    if all("face_rigid" in summary[m] for m in METHODS if m in summary):
        lines += ["", "After a rigid ICP alignment of each fit to the scan (no scale), which isolates the shape:", "",
                  "| method | facial component | full face |", "|---|---|---|"]
        lines += [f"| {m} | {summary[m]['facial_component_rigid']:.3f} | {summary[m]['face_rigid']:.3f} |"
                  for m in METHODS if m in summary]
    split = [m for m in METHODS if m in summary and "face_true_pose" in summary[m]]
    if split:
        lines += ["", "Full face, the error split (synthetic ground truth): each method's shape under the "
                  "true pose, and the true shape under each method's pose. The two do not add up: a fit's "
                  "shape and pose are estimated together and make up for each other, so a fitted shape "
                  "under the true pose can be worse than the mean shape.", "",
                  "| method | its shape, true pose | true shape, its pose |", "|---|---|---|"]
        lines += [f"| {m} | {summary[m]['face_true_pose']:.3f} | {summary[m]['face_true_shape']:.3f} |" for m in split]
    for f in figures:
        lines += ["", f"![{Path(f).stem}]({Path(f).name})"]
    return "\n".join(lines) + "\n"


def crossval(config, out, progress=True):
    """Run the cross-validation of ``config`` into ``out`` (data, targets, folds, results).

    Returns
    -------
    dict
        The ``summary`` written to ``results.json``.
    """
    from registration.batch import register_dataset, read_manifest

    from .synth import synthesize

    out = Path(out)
    settings = {"config": asdict(config)}
    settings_path = out / "settings.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != json.loads(json.dumps(settings)):
            raise ValueError(f"{settings_path}: {out} holds a run with other settings; use a new --out directory")
    else:
        write_json(settings_path, settings)
    synthesize(config, out / "data", n_jobs=config.evaluation.register_jobs, progress=progress)
    summary = register_dataset(out / "data", out / "targets", config=config.registration,
                               n_jobs=config.evaluation.register_jobs, progress=progress)
    manifest = read_manifest(out / "data")
    model = load_model_npz(out / "data" / "model.npz")
    files, targets, idents = [], [], []
    for entry in manifest["samples"]:
        path = out / "targets" / "targets" / Path(entry["file"]).name
        if path.is_file():
            t = load_target(path)
            files.append(out / "data" / entry["file"])
            targets.append((t.alpha, t.pose))
            idents.append(entry["identity"])
    fold_of = identity_folds(idents, config.evaluation.folds, config.evaluation.seed)
    rows = []
    for fold in tqdm(range(config.evaluation.folds), desc="folds", disable=not progress):
        path = out / "folds" / f"fold{fold:02d}.json"
        if not path.is_file():
            # The fits first: a fold counts as done only once its JSON exists.
            write_json(path, run_fold(model, files, targets, fold_of, fold, config, config.evaluation.seed,
                                      fits_path=out / "folds" / f"fold{fold:02d}_fits.npz"))
        rows.extend(json.loads(path.read_text())["samples"])
    result = summarise(rows, config.evaluation.bootstrap, config.evaluation.seed)
    from .plots import ced_plots, sample_figure

    figures = ced_plots(rows, out)
    figures.append(sample_figure(model, rows, out / "folds", out / "samples.png"))
    write_json(out / "results.json", {"summary": result, "samples": rows, "registration": summary,
                                      "n_samples": len(rows), "folds": config.evaluation.folds})
    write_text(out / "report.md", report_markdown(
        result, f"Cross-validation: {len(rows)} samples, {config.evaluation.folds} identity-disjoint folds", figures))
    return result
