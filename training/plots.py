"""Figures of an evaluation: CED curves per region and a panel of samples like the paper's Figure 8."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from d3dmm.io.fileio import NpzReader, atomic_path
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.evaluation.protocol import SampleScorer
from d3dmm.io.sample import load_sample

from .methods.base import posed
from .methods.registry import REGIONS, label, methods_of, ordered


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, methods=()):
    # The methods drawn go in the PNG's text too, so a reader (or a test) can tell.
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", metadata={"Description": "methods: " + ", ".join(methods)})


def ced_plots(rows, out, methods=None):
    """One cumulative error distribution plot per region: the fraction of samples whose
    depth RMSE is at most x, per method.

    Parameters
    ----------
    rows : list of dict
        Per-sample records (``results.json`` ``samples``).
    out : path
        Directory; writes ``ced_face.png`` and ``ced_facial_component.png``.
    methods : list of str, optional
        Default: every method the rows score.

    Returns
    -------
    list of Path
    """
    plt = _pyplot()
    paths = []
    methods = methods_of(rows) if methods is None else ordered(methods)
    for region in REGIONS:
        fig, ax = plt.subplots(figsize=(5.5, 4))
        top = 0.0
        for m in methods:
            e = np.sort([r[m][region] for r in rows if m in r])  # a slow method: its subset
            name = label(m) if len(e) == len(rows) else f"{label(m)} ({len(e)} samples)"
            ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", label=name)
            top = max(top, float(np.percentile(e, 98)))
        ax.set_xlim(0, top * 1.05)
        ax.set_ylim(0, 1)
        ax.set_xlabel(f"depth RMSE, {region.replace('_', ' ')} (mm)")
        ax.set_ylabel("fraction of samples")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        ax.set_title(f"CED, {region.replace('_', ' ')}: {len(rows)} samples")
        path = Path(out) / f"ced_{region}.png"
        _save(fig, path, methods)
        plt.close(fig)
        paths.append(path)
    return paths


def pick_samples(rows, n=3, method="ours"):
    """Rows at evenly spread quantiles of ``method``'s face RMSE (the typical and the harder cases)."""
    order = np.argsort([r[method]["face"] for r in rows])
    at = np.linspace(0.2, 0.8, n) if n > 1 else [0.5]
    return [rows[order[int(round(q * (len(rows) - 1)))]] for q in at]


def _fit_of(folds_dir, rows_of_fold, row, method):
    """``(alpha, pose)`` of ``row`` by ``method`` from its fold's fits file."""
    fold = row["fold"]
    index = [r["sample"] for r in rows_of_fold[fold]].index(row["sample"])
    reader = NpzReader(Path(folds_dir) / f"fold{fold:02d}_fits.npz")
    alpha = reader.get(f"{method}/alpha", kind="f", shape=(None, None))[index]
    pose = reader.get(f"{method}/pose", kind="f", shape=(None, 7))[index]
    return alpha, WeakPerspectivePose.from_vector(pose)


def sample_figure(model, rows, folds_dir, path, methods=("landmark", "ours"), n=3):
    """A panel like the paper's Figure 8: per sample, the image with the initial landmarks,
    the scan's depth, each method's fitted depth, and each method's error map.

    Parameters
    ----------
    model : MorphableModel
    rows : list of dict
        Per-sample records with ``sample``, ``fold`` and ``landmarks``.
    folds_dir : path
        Holds ``foldNN_fits.npz`` (written by :func:`d3dmm.training.crossval.run_fold`).
    path : path
        The PNG to write.
    methods : sequence of str
        Methods whose fits the fits files keep; the samples are picked by the last one's error.

    Returns
    -------
    Path
    """
    plt = _pyplot()
    methods = list(methods)
    by_fold = {}
    for r in rows:
        by_fold.setdefault(r["fold"], []).append(r)
    chosen = pick_samples(rows, n, methods[-1])
    columns = 2 + 2 * len(methods)
    fig, axes = plt.subplots(len(chosen), columns, figsize=(2.5 * columns, 2.8 * len(chosen)), squeeze=False)
    titles = (["image, initial landmarks", "scan depth"] + [label(m) for m in methods]
              + [f"|error| {label(m)}" for m in methods])
    for row_axes, r in zip(axes, chosen):
        s = load_sample(r["sample"])
        scorer = SampleScorer(model, s)
        scan = np.where(scorer.face, scorer.scan, np.nan)
        depths, errors = [], []
        for m in methods:
            alpha, pose = _fit_of(folds_dir, by_fold, r, m)
            depth, offset, _ = scorer.fitted(posed(model, s, alpha, pose))
            depths.append(np.where(scorer.face, depth - offset, np.nan))
            errors.append(np.abs(depths[-1] - scan))
        ys, xs = np.nonzero(scorer.face)
        crop = (slice(max(ys.min() - 10, 0), ys.max() + 10), slice(max(xs.min() - 10, 0), xs.max() + 10))
        lo, hi = np.nanpercentile(scan, [1, 99])
        lm = np.asarray(r["landmarks"], dtype=float)
        row_axes[0].imshow(s.image, cmap="gray")
        row_axes[0].plot(lm[:, 0], lm[:, 1], ".", color="lime", markersize=3)
        row_axes[0].set_xlim(crop[1].start, crop[1].stop)
        row_axes[0].set_ylim(crop[0].stop, crop[0].start)
        for ax, img in zip(row_axes[1 : 2 + len(methods)], (scan, *depths)):
            ax.imshow(img[crop], cmap="viridis_r", vmin=lo, vmax=hi)
        for ax, err, m in zip(row_axes[2 + len(methods) :], errors, methods):
            im = ax.imshow(err[crop], cmap="magma", vmin=0, vmax=8)
            ax.set_xlabel(f"RMSE {r[m]['face']:.2f} mm")
        fig.colorbar(im, ax=row_axes[-1], fraction=0.046, label="mm")
        for ax in row_axes:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax, t in zip(axes[0], titles):
        ax.set_title(t, fontsize=9)
    path = Path(path)
    _save(fig, path, methods)
    plt.close(fig)
    return path
