"""Learning curve: mean depth RMSE per method against the number of training identities.

One sample per identity. A fixed set of test identities is scored by fitters trained on
the first n training identities, for each n in ``sizes``; everything learned (detector,
cascade, the baselines' lambdas) sees only those n. Each point is written atomically as
it finishes, so a long run resumes with the sizes still missing (``d3dmm learning-curve``).
"""

from __future__ import annotations

import copy
import resource
import time
from pathlib import Path

import numpy as np
from joblib import Parallel, delayed
from tqdm import tqdm

from d3dmm.io.dataset import Dataset, guard_settings
from d3dmm.io.fileio import read_json, write_json
from d3dmm.io.model_io import load_model_npz
from d3dmm.io.targets import load_target
from d3dmm.workers import task_backend

from .config import MAXIMA, run_settings
from .crossval import run_fold, summarise
from .methods.registry import REGIONS, label, ordered, resolve

TEST_FOLD, TRAIN_FOLD, UNUSED = 0, 1, -1


def check_sizes(sizes, minimum=2):
    """Sizes as a sorted list of distinct ints >= ``minimum``, or a ``ValueError`` naming them
    (one sample per identity: training needs ``[cascade] min_identities`` and ``min_samples``)."""
    sizes = sorted({int(s) for s in sizes})
    if not sizes or sizes[0] < minimum:
        raise ValueError(f"learning curve sizes: expected training identity counts of at least {minimum} "
                         f"([cascade] min_identities, min_samples), got {sizes}")
    most = MAXIMA["data"]["identities"]
    if sizes[-1] > most:
        raise ValueError(f"learning curve sizes: expected training identity counts of at most {most} "
                         f"([data] identities), got {sizes[-1]}")
    return sizes


def learning_curve(config, out, sizes, test_identities=100, progress=True, scheduler=None):
    """Run the learning curve of ``config`` into ``out``.

    Parameters
    ----------
    config : Config
        Its ``data`` section sets the faces (its identity count and samples per identity
        are replaced: ``max(sizes) + test_identities`` identities, one sample each).
    out : path
        Writes ``data/``, ``targets/``, ``points/nNNNNN.json``, ``learning_curve.json``
        and ``learning_curve.png``.
    sizes : list of int
        Training identity counts.
    test_identities : int
    scheduler : str, optional
        A Dask scheduler's address: the registration and the sizes run as tasks on that
        cluster (each size in a worker, one thread); else here, one size after another.

    Returns
    -------
    list of dict
        Per size: ``identities`` and the per-method ``summary`` (as ``results.json``'s).
    """
    from d3dmm.registration.batch import register_dataset

    from .synth import synthesize

    sizes = check_sizes(sizes, max(2, config.cascade.min_identities, config.cascade.min_samples))
    classes, _ = resolve(config.evaluation.methods)  # before any work
    if test_identities < 1:
        raise ValueError(f"learning curve test_identities: expected at least 1, got {test_identities}")
    out = Path(out)
    config = copy.deepcopy(config)
    config.data.identities = sizes[-1] + test_identities
    config.data.samples_per_identity = 1
    config.data.validate("learning curve (--sizes plus --test-identities): [data]")
    # More sizes may be added to a run; other data or test settings may not.
    guard_settings(out / "settings.json", {"config": run_settings(config), "test_identities": test_identities},
                   f"{out} holds a learning curve with other settings (the largest size and the test identities "
                   "fix the data)")
    synthesize(config, out / "data", n_jobs=config.evaluation.register_jobs, progress=progress)
    register_dataset(out / "data", out / "targets", config=config.registration,
                     n_jobs=config.evaluation.register_jobs, scheduler=scheduler, progress=progress)
    data = Dataset(out / "data", out / "targets")
    model = load_model_npz(data.model_path)
    idents = sorted({e["identity"] for e in data.entries})
    test_set = set(idents[-test_identities:])
    files, targets, pool, test = [], [], [], []
    for entry in data.with_targets():  # a failed registration is in the targets summary
        t = load_target(data.target_path(entry))
        (test if entry["identity"] in test_set else pool).append(len(files))
        files.append(data.sample_path(entry))
        targets.append((t.alpha, t.pose))
    todo = [n for n in sizes if not _point_path(out, n).is_file()]
    for n in todo:
        if n > len(pool):
            raise ValueError(f"learning curve: size {n} exceeds the {len(pool)} registered training identities")
    calls = (delayed(_run_size)(model, files, targets, pool, test, n, config, out, scheduler is not None)
             for n in todo)
    with tqdm(total=len(sizes), initial=len(sizes) - len(todo), desc="learning curve", disable=not progress) as bar, \
            task_backend(scheduler):
        for _ in Parallel(n_jobs=-1 if scheduler else 1, return_as="generator_unordered")(calls):
            bar.update(1)
    points = [read_json(_point_path(out, n), "learning curve point") for n in sizes]
    write_json(out / "learning_curve.json", {"points": points, "test_identities": test_identities})
    plot_learning_curve(points, out / "learning_curve.png")
    return points


def _point_path(out, n):
    return Path(out) / "points" / f"n{n:06d}.json"


def _run_size(model, files, targets, pool, test, n, config, out, own_process):
    """One size: a fitter and the baselines from the first ``n`` training identities, scored on the test ones."""
    from d3dmm.workers import worker_task

    classes, _ = resolve(config.evaluation.methods)
    fold_of = np.full(len(files), UNUSED)
    fold_of[pool[:n]] = TRAIN_FOLD
    fold_of[test] = TEST_FOLD
    start = time.perf_counter()
    with worker_task(own_process):
        record = run_fold(model, files, targets, fold_of, TEST_FOLD, config, config.evaluation.seed, methods=classes)
    rows = record["samples"]
    write_json(_point_path(out, n), {"identities": n, "summary": summarise(rows, config.evaluation.bootstrap,
                                                                          config.evaluation.seed, record["methods"]),
                                     "test_samples": len(rows), "cascade_stage_errors": record["cascade_stage_errors"],
                                     # Training and scoring this size; the peak is the process's so far
                                     # (one size a process on a cluster, every size so far in a local run).
                                     "seconds": round(time.perf_counter() - start, 1),
                                     "peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)})
    return n


def plot_learning_curve(points, path):
    """Mean RMSE per method and region against training identities (log x axis), as a PNG."""
    from .plots import _pyplot, _save

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(REGIONS), figsize=(11, 4))
    n = [p["identities"] for p in points]
    methods = ordered(points[0]["summary"])
    for ax, region in zip(axes, REGIONS):
        for m in methods:
            ax.plot(n, [p["summary"][m][region] for p in points], "o-", label=label(m))
        ax.set_xscale("log")
        ax.set_xlabel("training identities (one sample each)")
        ax.set_ylabel(f"mean depth RMSE, {region.replace('_', ' ')} (mm)")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    _save(fig, path, methods)
    plt.close(fig)
    return path

