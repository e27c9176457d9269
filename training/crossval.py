"""Identity-disjoint cross-validation of the fitter against the baselines (``d3dmm crossval``).

Per fold, everything learned (landmark detector, cascade, the baseline's lambda) sees
only the training identities; every sample is tested exactly once, from landmarks the
fold's own detector finds in a disturbed face box, the same landmarks for every
method. Each fold's results are written atomically as it finishes, so a crashed run
resumes with the folds still missing.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from joblib import Parallel, delayed
from tqdm import tqdm

from d3dmm.fit.canonical import landmark_box
from d3dmm.io.dataset import Dataset, guard_settings
from d3dmm.io.fileio import read_json, save_npz, write_json, write_text
from d3dmm.io.model_io import load_model_npz, model_fingerprint
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.evaluation.protocol import SampleScorer
from d3dmm.io.sample import load_image_and_landmarks, load_sample
from d3dmm.io.targets import load_target
from d3dmm.workers import task_backend

from .config import run_settings
from .detector import disturb_box
from .methods.base import Start, TrainingSet, posed
from .methods.registry import REFERENCE, REGIONS, REGISTRY, methods_of, ordered, resolve
from .train import TrainingImage, check_updater, lambda_selection, train_detector

# Per-sample values a method's summary averages besides the regions.
SUMMARY_KEYS = ("face_rigid", "facial_component_rigid", "yaw_deg", "pitch_deg", "roll_deg", "scale_rel",
                "face_true_pose", "face_true_shape", "seconds")
# The method every other one is compared with, pairwise on the samples both scored.
PRIMARY = "ours"
SLOW_STREAM = 11


def slow_subset(n, size, seed):
    """(n,) bool: the fixed random subset of samples the slow methods are scored on (``size``
    of them; every sample when ``size`` is 0 or at least ``n``)."""
    keep = np.ones(n, bool)
    if 0 < size < n:
        keep[:] = False
        keep[np.random.default_rng([seed, SLOW_STREAM]).choice(n, size, replace=False)] = True
    return keep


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


def _pose_errors(pose, truth):
    yaw, pitch, roll = np.subtract(pose.euler, truth.euler)
    return {"yaw_deg": float(abs(yaw)), "pitch_deg": float(abs(pitch)), "roll_deg": float(abs(roll)),
            "scale_rel": float(abs(pose.scale / truth.scale - 1))}


def run_fold(model, files, targets, fold_of, fold, config, seed, fits_path=None, methods=None, slow=None):
    """Train on the other folds, test on this one; returns a JSON-serialisable record.

    Samples whose ``fold_of`` is negative are neither trained on nor tested. Every method
    of ``methods`` (classes of the registry; default: every one that can run here)
    learns from the training samples; the fold's landmark detector gives every method
    the same start on each test sample. With ``fits_path``, the test samples' fits by the
    methods that go in the figure (shape coefficients ``(m, k)`` mm, full pose vectors
    ``(m, 7)``) go to that ``.npz``. ``slow`` ((n,) bool, default every sample): the samples
    the slow methods (``slow`` class attribute) are scored on. The joint methods (``joint``) fit
    the test samples in sets of ``[evaluation] joint_views`` of one identity (:class:`JointSets`),
    the slow ones the sets whose first sample is in ``slow``, and score each sample of a set into
    its row (:func:`score_joint_set`).
    """
    if methods is None:
        methods, _ = resolve(config.evaluation.methods, joint_views=config.evaluation.joint_views)
    train_idx = np.flatnonzero((fold_of != fold) & (fold_of >= 0))  # a negative fold: left out
    test_idx = np.flatnonzero(fold_of == fold)
    # The image and landmarks only, not the 7 MB of depth: thousands of samples, read fast.
    images = [TrainingImage(*load_image_and_landmarks(files[i])) for i in train_idx]
    c = config.cascade
    detector, detector_report = train_detector(images, c)
    rng = np.random.default_rng([seed, fold])
    # Some training samples, from the detector's landmarks, for the methods that choose
    # their regularisation by the face RMSE they reach; the same rng then disturbs the test boxes.
    selection = lambda_selection(model, [files[i] for i in train_idx], detector, config, rng)
    training = TrainingSet(model, images, [targets[i] for i in train_idx], config, detector, detector_report, selection)
    fitted = [cls(model, config).fit(training) for cls in methods]
    single = [m for m in fitted if not m.joint]
    joint = [m for m in fitted if m.joint]
    quick = [m for m in single if not m.slow]
    landmarker = test_landmarker(config, detector, images)
    del images, training
    rows, kept = [], {m.name: ([], []) for m in single if m.in_figure}
    sets = JointSets(config.evaluation.joint_views if joint else 1)
    for i in test_idx:
        s = load_sample(files[i])
        lm = landmarker.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
        fits = {}
        row = score_sample(model, single if slow is None or slow[i] else quick, s, lm, targets[i], fits_out=fits)
        row.update(sample=str(files[i]), fold=int(fold), landmarks=np.round(lm, 2).tolist())
        if getattr(landmarker, "results", None):
            row["landmarker_converged"] = bool(landmarker.results[-1].converged)
        rows.append(row)
        for name, (alphas, poses) in kept.items():
            alphas.append(fits[name].alpha)
            poses.append(fits[name].pose.full_vector)
        views = sets.add(s, lm, row, slow is None or slow[i])
        if views is not None:
            score_joint_set(model, joint if views[0][3] else [m for m in joint if not m.slow], views)
    if fits_path is not None:
        save_npz(fits_path, {f"{m}/{k}": np.asarray(v) for m, (a, p) in kept.items() for k, v in (("alpha", a), ("pose", p))})
    record = {"fold": int(fold), "train_samples": int(len(train_idx)), "test_samples": int(len(test_idx)),
              "methods": [m.name for m in fitted], "samples": rows}
    for m in fitted:
        # What each method learned (lambda_, ...), by the scikit-learn convention of a trailing _.
        for key, value in vars(m).items():
            if key.endswith("_") and isinstance(value, (int, float, list, type(None))):
                record[f"{m.name}_{key.rstrip('_')}"] = value
        if hasattr(m, "report_"):
            record["cascade_stage_errors"] = m.report_["cascade_stage_errors"]
    return record


def test_landmarker(config, detector, images=None):
    """Where the test samples' landmarks come from (``[evaluation] landmarker``): the fold's
    landmark detector (``ours``, the default), dlib's 68-point predictor in the same disturbed
    landmark box (``dlib``), or an AAM built from the fold's training images (``aam``: ``[aam]``;
    :class:`d3dmm.aam.landmarker.AAMLandmarker`, whose diverged fits keep their start shape)."""
    name = config.evaluation.landmarker
    if name == "ours":
        return detector
    if name == "dlib":
        from d3dmm.fit.landmarker import make_landmarker

        return make_landmarker("dlib", detector)
    if images is None:
        raise ValueError("[evaluation] landmarker = \"aam\": the AAM is built from each fold's training images, "
                         "which d3dmm evaluate has not (use d3dmm crossval)")
    from d3dmm.aam.landmarker import AAMLandmarker

    from .aam import build_aam

    aam = build_aam([s.image for s in images], np.array([s.landmarks for s in images]),
                    [s.identity for s in images], config.aam, source="the fold's training images")
    return AAMLandmarker(aam)


def bootstrap_ratio(rows, method, region, n, seed, reference=REFERENCE):
    """95% interval of ``mean(method) / mean(reference)`` over resampled test identities.

    Parameters
    ----------
    rows : list of dict
        Per-sample records with ``identity`` and, per method, the RMSE per region.
    method, region : str
    n : int
        Resamples: each draws as many identities as there are, with replacement, and
        takes all of their samples.
    seed : int

    Returns
    -------
    [low, high] : list of float
        The 2.5th and 97.5th percentiles of the resampled ratios.
    """
    idents = np.array([r["identity"] for r in rows])
    unique = np.unique(idents)
    a = np.array([r[method][region] for r in rows])
    b = np.array([r[reference][region] for r in rows])
    groups = [np.flatnonzero(idents == u) for u in unique]
    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(n):
        pick = np.concatenate([groups[k] for k in rng.integers(len(groups), size=len(groups))])
        ratios.append(a[pick].mean() / b[pick].mean())
    return [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]


def score_sample(model, methods, sample, landmarks, target=None, fits_out=None):
    """Every method's fit of one sample from the same initial landmarks, scored by the protocol.

    Parameters
    ----------
    model : MorphableModel
    methods : list of FittingMethod
        Fitted already; one with ``needs_target`` is left out when ``target`` is None.
    sample : Sample
    landmarks : (68, 2) float, px
    target : ((k,) float mm, WeakPerspectivePose), optional
        The sample's registration target.
    fits_out : dict, optional
        Receives each method's :class:`d3dmm.fit.result.FitResult` (for figures).

    Returns
    -------
    dict
        Per method: RMSE per region (against the scan and the complete depth), the same
        after a rigid alignment (``*_rigid``), coverage, its seconds, and pose errors when
        the sample has a true pose.
    """
    row = {"identity": sample.identity}
    scorer = SampleScorer(model, sample)
    for method in methods:
        if method.needs_target and target is None:
            continue
        start = Start(landmarks, *target) if method.needs_target else Start(landmarks)
        t0 = time.perf_counter()
        fit = method.fit_image(sample.image, start)
        seconds = time.perf_counter() - t0
        if fits_out is not None:
            fits_out[method.name] = fit
        row[method.name] = fit_scores(model, scorer, fit, seconds, method.split_error)
    return row


def fit_scores(model, scorer, fit, seconds, split_error=False):
    """One fit of a sample scored by the protocol (:func:`score_sample`'s per-method record).

    Parameters
    ----------
    model : MorphableModel
    scorer : SampleScorer
        Of the sample.
    fit : FitResult
    seconds : float
        The fit's time.
    split_error : bool
        Add the error split (``face_true_pose``, ``face_true_shape``) on synthetic ground truth.
    """
    sample = scorer.sample
    truth = WeakPerspectivePose.from_vector(sample.pose) if sample.pose is not None else None
    vertices = posed(model, sample, fit.alpha, fit.pose)
    e, rigid = scorer.score(vertices), scorer.score_rigid(vertices)
    scores = {"face": e.face, "facial_component": e.facial_component, "face_complete": e.face_complete,
              "facial_component_complete": e.facial_component_complete, "coverage": e.coverage,
              "face_rigid": rigid.face, "facial_component_rigid": rigid.facial_component, "seconds": seconds}
    if truth is not None:
        scores.update(_pose_errors(fit.pose, truth))
    if truth is not None and sample.alpha is not None and split_error:
        # Where the error comes from: the fitted shape under the true pose, and the
        # true shape under the fitted pose (synthetic data only).
        scores["face_true_pose"] = scorer.score(posed(model, sample, fit.alpha, truth)).face
        scores["face_true_shape"] = scorer.score(posed(model, sample, sample.alpha, fit.pose)).face
    return scores


class JointSets:
    """Test samples gathered into sets of ``k`` of one identity, in the order they come.

    :meth:`add` takes one scored sample; once its identity has ``k`` waiting, it returns them
    (a list of ``(sample, landmarks, row, slow)``) and starts that identity's next set. An
    identity's last samples short of ``k`` are in no set. ``k`` 1: no sets (``add`` returns None).
    """

    def __init__(self, k):
        self.k = int(k)
        self.waiting = {}

    def add(self, sample, landmarks, row, slow=True):
        if self.k < 2:
            return None
        views = self.waiting.setdefault(sample.identity, [])
        views.append((sample, landmarks, row, bool(slow)))
        if len(views) < self.k:
            return None
        del self.waiting[sample.identity]
        return views


def score_joint_set(model, methods, views):
    """Every joint method's fit of one set of views, each view scored into its own row.

    Parameters
    ----------
    model : MorphableModel
    methods : list of JointMethod
    views : list of (Sample, (68, 2) landmarks px, row dict, slow flag)
        One identity's K views (:class:`JointSets`); each row gets ``row[method.name]``, the
        set's shared shape under that view's pose scored as :func:`fit_scores` (``seconds``: the
        joint fit's over K).
    """
    samples = [v[0] for v in views]
    starts = [Start(v[1]) for v in views]
    for method in methods:
        t0 = time.perf_counter()
        fits = method.fit_images([s.image for s in samples], starts)
        seconds = (time.perf_counter() - t0) / len(views)
        for (sample, _, row, _), fit in zip(views, fits):
            row[method.name] = fit_scores(model, SampleScorer(model, sample), fit, seconds, method.split_error)


def evaluate(fitter, data_dir, out, config, targets_dir=None, progress=True):
    """Score one trained fitter on a data set with the same protocol (``d3dmm evaluate``).

    The methods are those of ``[evaluation] methods`` (default: every one that can run
    here; ``targets`` only with ``targets_dir``). Without a training set, each takes what
    the fitter knows (:meth:`FittingMethod.from_fitter`): ``ours`` is the fitter; the
    landmark fit uses the lambda the fitter's training chose, when it recorded one,
    else the middle of ``config.evaluation.landmark_lambdas``; eos likewise. The slow
    methods score the fixed subset of ``[evaluation] slow_subset`` samples.

    Returns
    -------
    dict
        The summary written to ``OUT/results.json``.
    """
    out = Path(out)
    classes, skipped = resolve(config.evaluation.methods, have_targets=targets_dir is not None,
                               joint_views=config.evaluation.joint_views)
    data = Dataset(data_dir, targets_dir)
    model = fitter.model
    own, fitter_model = data.model_fingerprint(), model_fingerprint(model)
    if own is not None and own != fitter_model:  # its ground truth and regions are of another model
        raise ValueError(f"{data_dir}: a data set made with the model of fingerprint {own}, the fitter's model is "
                         f"{fitter_model}; evaluate the fitter on data of its own model")
    if targets_dir is not None:
        data.check_targets(fitter_model)
    methods = [cls(model, config).from_fitter(fitter) for cls in classes]
    joint = [m for m in methods if m.joint]
    quick = [m for m in methods if not m.slow and not m.joint]
    single = [m for m in methods if not m.joint]
    sets = JointSets(config.evaluation.joint_views if joint else 1)
    slow = slow_subset(len(data.entries), config.evaluation.slow_subset, config.evaluation.seed)
    rng = np.random.default_rng(config.evaluation.seed)
    c = config.cascade
    landmarker = test_landmarker(config, fitter.detector)
    rows, failures = [], []
    for k, entry in enumerate(tqdm(data.entries, desc="evaluate", unit="sample", disable=not progress)):
        path = data.sample_path(entry)
        try:
            s = load_sample(path)
            target = None
            if targets_dir is not None:
                tpath = data.target_path(entry)
                if tpath.is_file():
                    t = load_target(tpath)
                    target = (t.alpha, t.pose)
            lm = landmarker.detect(s.image, disturb_box(landmark_box(s.landmarks), rng, c.box_scale, c.box_shift))
            row = score_sample(model, single if slow[k] else quick, s, lm, target)
            row["sample"] = str(path)
            rows.append(row)
            views = sets.add(s, lm, row, slow[k])
            if views is not None:
                score_joint_set(model, joint if views[0][3] else [m for m in joint if not m.slow], views)
        except ValueError as exc:
            failures.append({"sample": str(path), "error": str(exc)})
    if not rows:
        raise ValueError(f"{data_dir}: no sample could be scored ({failures[:3]})")
    names = [m.name for m in methods]
    needed = [m.name for m in quick]
    if any(not all(n in r for n in needed) for r in rows):
        rows = [r for r in rows if all(n in r for n in needed)]  # the samples every method scored (targets)
    result = summarise(rows, config.evaluation.bootstrap, config.evaluation.seed, names)
    learned = {f"{m.name}_{k.rstrip('_')}": v for m in methods for k, v in vars(m).items()
               if k.endswith("_") and isinstance(v, (int, float))}
    write_json(out / "results.json", {"summary": result, "samples": rows, "failures": failures,
                                      "n_samples": len(rows), "skipped_methods": skipped, **learned})
    write_text(out / "report.md", report_markdown(result, f"Evaluation of one fitter: {len(rows)} samples",
                                                  skipped=skipped))
    return result


def summarise(rows, bootstrap=1000, seed=0, methods=None):
    """Mean RMSE per method and region, and each method's ratio to the landmark-based fit
    with a bootstrap interval over test identities.

    A method scored on part of the samples (a slow one, on ``[evaluation] slow_subset``) is
    averaged over those, and each ratio is taken over the samples both methods scored.

    Parameters
    ----------
    rows : list of dict
        Per-sample records (``results.json`` ``samples``).
    bootstrap : int
    seed : int
    methods : list of str, optional
        Default: every method the rows score (:func:`methods_of`).

    Returns
    -------
    dict
        Per method: ``samples`` scored, the mean ``face`` and ``facial_component`` RMSE (mm),
        the means of the other per-sample values present (rigid, pose errors, error split,
        ``seconds`` per fit) and, when the landmark-based fit is among them,
        ``ratio_to_landmark`` and its 95% interval ``ratio_to_landmark_ci95`` per region;
        for ``ours``, ``ratio_to`` and ``ratio_to_ci95``: ours over each other method.
    """
    methods = methods_of(rows) if methods is None else list(methods)
    methods = [m for m in methods if any(m in row for row in rows)]  # a joint method with no full set: none
    summary = {}
    for m in methods:
        mine = [row for row in rows if m in row]
        summary[m] = {"samples": len(mine), **{r: float(np.mean([row[m][r] for row in mine])) for r in REGIONS}}
        for key in SUMMARY_KEYS:
            if key in mine[0][m]:
                summary[m][key] = float(np.mean([row[m][key] for row in mine]))

    def ratio(a, b):
        both = [row for row in rows if a in row and b in row]
        value = {r: float(np.mean([x[a][r] for x in both]) / np.mean([x[b][r] for x in both])) for r in REGIONS}
        return value, {r: bootstrap_ratio(both, a, r, bootstrap, seed, reference=b) for r in REGIONS}

    if REFERENCE in summary:
        for m in methods:
            summary[m][f"ratio_to_{REFERENCE}"], summary[m][f"ratio_to_{REFERENCE}_ci95"] = ratio(m, REFERENCE)
    if PRIMARY in summary:
        pairs = {m: ratio(PRIMARY, m) for m in methods if m != PRIMARY}
        summary[PRIMARY]["ratio_to"] = {m: v for m, (v, _) in pairs.items()}
        summary[PRIMARY]["ratio_to_ci95"] = {m: ci for m, (_, ci) in pairs.items()}
    return summary


def report_markdown(summary, title, figures=(), skipped=None, notes=()):
    """A table like the paper's Table II, as Markdown, then ours against each method, the
    rigidly aligned errors and the figures.

    ``skipped`` (method name to reason) adds a line per method of the default left out;
    ``notes`` are paragraphs after the first table.
    """
    methods = ordered(summary)
    ratio_key = f"ratio_to_{REFERENCE}"
    n_max = max(summary[m].get("samples", 0) for m in methods)
    lines = [f"# {title}", "",
             f"Mean depth RMSE (mm) against the scan, offset removed; ratio to the {REFERENCE}-based fit "
             "on the samples both scored.", "",
             "| method | facial component | full face | ratio (component) [95% CI] | ratio (face) [95% CI] "
             "| yaw err (deg) | pitch err (deg) | ms per fit | samples |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        s = summary[m]
        if ratio_key in s:
            ratio, ci = s[ratio_key], s[ratio_key + "_ci95"]
            ratios = (f"{ratio['facial_component']:.3f} [{ci['facial_component'][0]:.2f}, {ci['facial_component'][1]:.2f}] | "
                      f"{ratio['face']:.3f} [{ci['face'][0]:.2f}, {ci['face'][1]:.2f}]")
        else:
            ratios = "- | -"
        lines.append(f"| {m} | {s['facial_component']:.3f} | {s['face']:.3f} | {ratios} | "
                     f"{s.get('yaw_deg', float('nan')):.2f} | {s.get('pitch_deg', float('nan')):.2f} | "
                     f"{1000 * s.get('seconds', float('nan')):.1f} | {s.get('samples', '-')} |")
    joint = [m for m in methods if m in REGISTRY and REGISTRY[m].joint]
    partial = [m for m in methods if summary[m].get("samples", n_max) < n_max and m not in joint]
    if joint:
        lines += ["", f"{', '.join(joint)}: each fits sets of `[evaluation] joint_views` test samples of one identity "
                  "together (one shape, a pose per sample), and each sample of a set is scored with the set's shape "
                  "under its own pose; an identity's samples short of a full set are scored by the other methods only."]
    if partial:
        lines += ["", f"{', '.join(partial)}: scored on a fixed random subset of {summary[partial[0]]['samples']} of "
                  f"the {n_max} test samples (`[evaluation] slow_subset`); every ratio with them is over that subset."]
    for name, why in (skipped or {}).items():
        lines += ["", f"Skipped {name}: {why}."]
    for note in notes:
        lines += ["", note]
    if PRIMARY in summary and summary[PRIMARY].get("ratio_to"):
        r, ci = summary[PRIMARY]["ratio_to"], summary[PRIMARY]["ratio_to_ci95"]
        lines += ["", f"{PRIMARY} against each method: mean RMSE ratio on the samples both scored, with the 95% "
                  "bootstrap interval over test identities (below 1: ours is better).", "",
                  "| ours / method | facial component [95% CI] | full face [95% CI] |", "|---|---|---|"]
        for m in methods:
            if m in r:
                lines.append(f"| {m} | {r[m]['facial_component']:.3f} [{ci[m]['facial_component'][0]:.2f}, "
                             f"{ci[m]['facial_component'][1]:.2f}] | {r[m]['face']:.3f} [{ci[m]['face'][0]:.2f}, "
                             f"{ci[m]['face'][1]:.2f}] |")
    if all("face_rigid" in summary[m] for m in methods):
        lines += ["", "After a rigid ICP alignment of each fit to the scan (no scale), which isolates the shape:", "",
                  "| method | facial component | full face |", "|---|---|---|"]
        lines += [f"| {m} | {summary[m]['facial_component_rigid']:.3f} | {summary[m]['face_rigid']:.3f} |"
                  for m in methods]
    split = [m for m in methods if "face_true_pose" in summary[m]]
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


def _fold_rows(path):
    """A finished fold's rows, or None when its file is missing or unreadable (redone)."""
    try:
        rows = read_json(path, "fold file")["samples"]
    except (ValueError, KeyError, TypeError):
        return None
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        return None
    # write_json stores NaN (a region without a complete depth to score) as null: NaN again for the means.
    return [{k: {key: np.nan if value is None else value for key, value in v.items()} if isinstance(v, dict) else v
             for k, v in row.items()} for row in rows]


def crossval(config, out, progress=True, scheduler=None):
    """Run the cross-validation of ``config`` into ``out`` (data, targets, folds, results).

    ``scheduler``: a Dask scheduler's address; the registration and the folds then run as tasks
    on that cluster (each fold in a worker, one thread), the rest here. Its results are the
    same as a local run's with ``fold_jobs`` above 1 (each fold in its own one-thread process).

    Returns
    -------
    dict
        The ``summary`` written to ``results.json``.
    """
    from d3dmm.registration.batch import register_dataset

    from .synth import synthesize

    classes, skipped = resolve(config.evaluation.methods, joint_views=config.evaluation.joint_views)  # before any work
    check_joint_views(config)
    check_updater(config.cascade.updater)
    out = Path(out)
    guard_settings(out / "settings.json", {"config": run_settings(config)}, f"{out} holds a run with other settings")
    synthesize(config, out / "data", n_jobs=config.evaluation.register_jobs, progress=progress)
    summary = register_dataset(out / "data", out / "targets", config=config.registration,
                               n_jobs=config.evaluation.register_jobs, scheduler=scheduler, progress=progress)
    data = Dataset(out / "data", out / "targets")
    model = load_model_npz(data.model_path)
    files, targets, idents = [], [], []
    for entry in data.with_targets():
        t = load_target(data.target_path(entry))
        files.append(data.sample_path(entry))
        targets.append((t.alpha, t.pose))
        idents.append(entry["identity"])
    fold_of = identity_folds(idents, config.evaluation.folds, config.evaluation.seed)
    slow = slow_subset(len(files), config.evaluation.slow_subset, config.evaluation.seed)
    paths = [out / "folds" / f"fold{fold:02d}.json" for fold in range(config.evaluation.folds)]
    todo = [fold for fold, path in enumerate(paths) if _fold_rows(path) is None]
    jobs = -1 if scheduler else min(config.evaluation.fold_jobs, max(len(todo), 1))
    pooled = scheduler is not None or config.evaluation.fold_jobs > 1  # one thread a fold, as in a pool
    calls = (delayed(_run_and_write)(model, files, targets, fold_of, fold, config, out, classes, slow, pooled)
             for fold in todo)
    with tqdm(total=config.evaluation.folds, initial=config.evaluation.folds - len(todo), desc="folds",
              disable=not progress) as bar, task_backend(scheduler):
        for _ in Parallel(n_jobs=jobs, return_as="generator_unordered")(calls):
            bar.update(1)
    rows = []
    for path in paths:
        done = _fold_rows(path)
        if done is None:
            raise ValueError(f"{path}: the fold's results are missing or unreadable after it ran")
        rows.extend(done)
    names = [cls.name for cls in classes]
    result = summarise(rows, config.evaluation.bootstrap, config.evaluation.seed, names)
    from .plots import ced_plots, sample_figure

    write_json(out / "summary.json", result)
    figures = ced_plots(rows, out, [n for n in names if n in result])  # a joint method without a full set: none
    panel = [cls.name for cls in classes if cls.in_figure]
    if panel:
        figures.append(sample_figure(model, rows, out / "folds", out / "samples.png", panel))
    write_json(out / "results.json", {"summary": result, "samples": rows, "registration": summary,
                                      "n_samples": len(rows), "folds": config.evaluation.folds,
                                      "skipped_methods": skipped})
    write_text(out / "report.md", report_markdown(
        result, f"Cross-validation: {len(rows)} samples, {config.evaluation.folds} identity-disjoint folds", figures,
        skipped, _method_notes(model, config, names) + _target_notes(summary)))
    return result


def check_joint_views(config):
    """Refuse ``[evaluation] joint_views`` K above ``[data] samples_per_identity``: a set is K test
    samples of one identity, so no identity would have one."""
    k, per = config.evaluation.joint_views, config.data.samples_per_identity
    if k > per:
        raise ValueError(f"[evaluation] joint_views = {k}: expected at most [data] samples_per_identity ({per}); "
                         "the joint methods fit sets of that many samples of one test identity")


def _target_notes(registration):
    """The registration targets' distance to the synthetic truth, for the report (none for real scans)."""
    if registration.get("mean_target_error_all_mm") is None:
        return []
    return [f"Targets (registration from `{registration.get('landmark_source')}` landmarks, convention "
            f"`{registration.get('landmark_convention')}`): the fitted targets lie "
            f"{registration['mean_target_error_all_mm']:.2f} mm from the synthetic truth on average over every vertex, "
            f"{registration['mean_target_error_all_p95_mm']:.2f} mm at the 95th percentile (mean over scans), "
            f"{registration['worst_target_error_all_mm']:.2f} mm on the worst scan (its mean) "
            f"(`targets/summary.json`)."]


def _method_notes(model, config, names):
    """Lines the report owes its reader about how the data were made and some methods ran."""
    notes = [f"Landmarks: `[data] landmarks = \"{config.data.landmarks}\"`."]
    if config.evaluation.landmarker != "ours":
        notes.append(f"Every method's test landmarks: `[evaluation] landmarker = \"{config.evaluation.landmarker}\"` "
                     "(in the same disturbed landmark boxes as the fold's detector would have had)"
                     + (f"; an AAM per fold, fitter `{config.aam.fitter}`, a diverged fit keeping its start shape."
                        if config.evaluation.landmarker == "aam" else "."))
    if "mff" in names or "ours+mff" in names:
        from .mff import MultiFeatureFitter

        effects = [e for e, on in (("highlights", config.data.specular > 0), ("cast shadows", config.data.shadows),
                                   ("albedo detail outside the albedo model", config.data.albedo_detail > 0)) if on]
        note = (f"mff and ours+mff model the image with {MultiFeatureFitter(model, config.mff).albedo_note}, "
                "times second-order spherical-harmonics shading")
        notes.append(note + (f"; the renders also have {', '.join(effects)}, which they do not model." if effects
                             else ", as the renders are made."))
    return notes


def _run_and_write(model, files, targets, fold_of, fold, config, out, classes, slow, own_process):
    """One fold, its fits first and then its JSON (a fold counts as done once that exists)."""
    from d3dmm.workers import worker_task

    with worker_task(own_process):  # own_process: a pool's worker (one thread, ends with its parent)
        record = run_fold(model, files, targets, fold_of, fold, config, config.evaluation.seed,
                          fits_path=out / "folds" / f"fold{fold:02d}_fits.npz", methods=classes, slow=slow)
    write_json(out / "folds" / f"fold{fold:02d}.json", record)
    return fold
