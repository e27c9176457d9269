"""Models from incomplete data: PCA, probabilistic PCA and Bayesian PCA with missing values.

Three settings, each scored with the standard model measures (Styner et al. 2003;
training/model_measures.py), errors as mean per-vertex distances in mm:

1. Simulated holes. Faces from the built-in model's procedural population under a seed the
   model never saw (training.faces.IdentitySource, with the data sets' default 0.45 mm RMS
   of fine detail no PCA of the population expresses); 30% of every face's vertices missing
   in 1-4 contiguous patches (training.model_measures.patch_mask). Models from 200 training
   faces (400 in full mode); generalisation on 50 (100) unseen faces with their own 30%
   holes, reconstructed from their observed vertices, scored on all vertices against the
   truth. ``pca_complete`` learns from the complete faces, ``pca_mean_filled`` from the holed
   ones with the holes filled by the observed mean, ``ppca``/``bppca`` from the holed ones.
   With nothing missing, ``ppca`` by its EM against the SVD: ``principal_angle_max_rad``,
   ``variance_rel_err_max`` (K = 20).
2. Registration holes. Synthetic scans (typical and hard defects, annotated landmarks)
   registered by ``d3dmm register``'s code; the targets' ``observed`` masks are the holes;
   the truth is each sample's true shape, moved by its registered template's alignment.
3. Appearance: per-vertex colours read from the renders (shape-free: indexed by vertex, as
   an AAM's shape-normalised texture), self-occluded vertices missing and 20% more hidden
   by random patches; reconstruction RMSE (8-bit levels) of the occluded colours.
4. The loop closed (full mode only; training.model_loop): a model learnt by ``ppca`` (40
   components) from 400 registered scans (typical defects, annotated landmarks), then
   configs/quick.toml's cross-validation once with the built-in model and once with the
   learnt one (same identity indices and folds): target floor and ours / landmark of each.

Prints one JSON line (keys in README.md); ``--plots DIR`` also draws the figures.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from d3dmm.core.similarity import similarity
from d3dmm.io.builtin import builtin_model
from d3dmm.io.sample import load_sample
from d3dmm.io.targets import load_target
from d3dmm.optim.ppca import PPCA
from d3dmm.registration.batch import register_dataset
from d3dmm.training.config import Config
from d3dmm.training.faces import IdentitySource
from d3dmm.training.model_building import FILL_WEIGHT, align_rigidly, learnable
from d3dmm.training.model_measures import compactness, generalisation, patch_mask, specificity
from d3dmm.training.synth import synthesize

COMPONENTS = (10, 20, 40)
CURVE = (1, 2, 5, 10, 15, 20, 25, 30, 35, 40)
MISSING_FRACTION = 0.3
OCCLUDED_FRACTION = 0.2
DETAIL_MM = 0.45
# EM settings of the missing-value fits: the generalisation moved by under 0.01 mm beyond them here.
EM = {"max_iter": 60, "tol": 1e-3}
ROOT = Path(__file__).resolve().parents[1]
LOOP_SCANS = 400
LOOP_COMPONENTS = 40


def pca_fit(data, k, seed=0):
    """PCA (complete data: the EM converges at once from its exact start), one model for every k."""
    model = PPCA(max(k), method="pca", group=3, random_state=seed, **EM).fit(data)
    return {kk: model for kk in k}


def mean_filled(train, observed):
    """``train`` (m, 3n) with its unobserved vertices ((m, n) False) set to the mean of their observations."""
    filled = train.copy()
    full = np.repeat(observed, 3, axis=1)
    mean = np.where(full, train, 0.0).sum(axis=0) / full.sum(axis=0)
    filled[~full] = np.broadcast_to(mean, train.shape)[~full]
    return filled


def fit_all(train, observed, ks, seed=0, observed_at=None):
    """Per method, per number of components, the fitted model: PCA's first k components are
    its k-component model; a probabilistic model is fitted for each k, on ``observed_at(k)``
    (default ``observed``)."""
    models = {"pca_mean_filled": pca_fit(mean_filled(train, observed), ks, seed)}
    for method in ("ppca", "bppca"):
        models[method] = {k: PPCA(k, method=method, group=3, random_state=seed, progress=True, **EM).fit(
            train, observed if observed_at is None else observed_at(k)) for k in ks}
    return models


def measures(models, test, test_observed, training_truth, rng, inputs=None, curve=CURVE):
    """Generalisation (against ``test``, from ``inputs`` at the observed vertices), specificity, compactness."""
    out = {"generalisation_mm": {}, "specificity_mm": {}, "compactness_20": {}, "curve": {}, "variances": {},
           "total_variance": {}}
    for name, per_k in models.items():
        ks = sorted(per_k)
        largest = per_k[ks[-1]]
        if all(m is largest for m in per_k.values()):  # PCA: truncations of one model
            points = {k: largest for k in curve if k <= largest.n_components_}
        else:
            points = {k: m for k, m in per_k.items()}
        out["curve"][name] = {k: generalisation(m, test, test_observed, min(k, m.n_components_), inputs)
                              for k, m in points.items()}
        out["generalisation_mm"][name] = {str(k): generalisation(m, test, test_observed, min(k, m.n_components_),
                                                                 inputs) for k, m in per_k.items()}
        out["specificity_mm"][name] = {str(k): specificity(m, training_truth, min(k, m.n_components_), 100, rng)
                                       for k, m in per_k.items()}
        signal = largest.explained_variance_ - largest.noise_variance_
        out["variances"][name] = signal.tolist()
        out["total_variance"][name] = float(signal.sum() + largest.mean_.size * largest.noise_variance_)
        out["compactness_20"][name] = compactness(largest, min(20, largest.n_components_))
    return out


def iterations(models):
    return {f"{name}_{k}": int(m.n_iter_) for name, per_k in models.items() for k, m in per_k.items()
            if name in ("ppca", "bppca")}


def kept(models):
    return {str(k): int(m.n_components_) for k, m in models["bppca"].items()}


def simulated(model, n_train, n_test, seed):
    source = IdentitySource(model, seed, DETAIL_MM)
    faces = np.array([source.identity(i).vertices.reshape(-1) for i in range(n_train + n_test)])
    rng = np.random.default_rng(seed)
    observed = np.array([patch_mask(model.mean, MISSING_FRACTION, rng) for _ in faces])
    train, test = faces[:n_train], faces[n_train:]
    # Nothing missing: ppca's EM against the SVD of the same faces.
    _, s, vt = np.linalg.svd(train - train.mean(axis=0), full_matrices=False)
    from scipy.linalg import subspace_angles

    em = PPCA(20, method="ppca", group=3, tol=1e-10, max_iter=500).fit(train)
    complete_check = {
        "principal_angle_max_rad": float(subspace_angles(em.components_.T, vt[:20].T).max()),
        "variance_rel_err_max": float(np.max(np.abs(em.explained_variance_ / (s[:20] ** 2 / n_train) - 1))),
        "em_iterations_complete": int(em.n_iter_),
    }
    models = {"pca_complete": pca_fit(train, COMPONENTS)}
    models.update(fit_all(train, observed[:n_train], COMPONENTS, seed))
    result = measures(models, test, observed[n_train:], train, rng)
    result["em_iterations"] = iterations(models)
    result["bppca_components"] = kept(models)
    return result, complete_check


def registered_set(tmp, n_scans, seed):
    """Synthesise (typical and hard, annotated) and register; per scan the registered
    template, its observed mask and the true shape, in the camera frame."""
    rows = []
    for defects, s in (("typical", seed), ("hard", seed + 1)):
        c = Config()
        c.data.identities, c.data.samples_per_identity, c.data.defects, c.data.seed = n_scans // 2, 1, defects, s
        data = tmp / defects
        synthesize(c, data, model=builtin_model(), progress=False)
        register_dataset(data, tmp / f"reg_{defects}", progress=True)
        for f in sorted((data / "samples").glob("*.npz")):
            target_file = tmp / f"reg_{defects}" / "targets" / f.name
            if not target_file.is_file():
                continue
            t, sample = load_target(target_file), load_sample(f)
            rows.append((t.vertices, t.observed, sample))
    return rows


def registered(model, rows, n_train, rng):
    reg = np.array([r[0] for r in rows])
    observed = np.array([r[1] for r in rows])
    weights = np.where(observed, 1.0, FILL_WEIGHT)
    shapes = align_rigidly(reg, weights, model.mean)
    truth = []
    for raw, aligned_shape, w, (_, _, sample) in zip(reg, shapes, weights, rows):
        _, r, t = similarity(raw, aligned_shape, w, allow_scale=False)  # the scan's own alignment
        truth.append((sample.vertices @ r.T + t).reshape(-1))
    truth = np.array(truth)
    X = shapes.reshape(len(shapes), -1)
    ks = tuple(min(k, n_train - 1) for k in COMPONENTS)
    models = {"pca_complete": pca_fit(truth[:n_train], ks),
              "pca_registered_fill": pca_fit(X[:n_train], ks)}
    # As d3dmm model --targets does: a vertex seen in fewer than max(3, K + 1) training scans keeps its
    # registered positions. The mean-filled baseline fills every hole of a vertex seen in 3 or more by
    # the mean; its twin "_rare_registered" keeps the registered positions where ppca does.
    train_observed = learnable(observed[:n_train])[0]
    models.update(fit_all(X[:n_train], train_observed, ks, observed_at=lambda k: learnable(observed[:n_train], k)[0]))
    models["pca_mean_filled_rare_registered"] = {
        k: pca_fit(mean_filled(X[:n_train], learnable(observed[:n_train], k)[0]), (k,))[k] for k in ks}
    # Reconstructed from the registered templates' observed vertices, scored against the truth.
    result = measures(models, truth[n_train:], observed[n_train:], truth[:n_train], rng, inputs=X[n_train:])
    result["observed_fraction"] = float(observed.mean())
    result["vertices_kept_registered"] = {str(k): int(learnable(observed[:n_train], k)[1].sum()) for k in ks}
    # Why the registration's holes are harder than simulated patches: the registration's own error
    # at the vertices it observed and at those it filled, and how concentrated the holes are.
    error = np.linalg.norm((X - truth).reshape(len(X), -1, 3), axis=2)
    result["registration_error_observed_mm"] = float(error[observed].mean())
    result["registration_error_filled_mm"] = float(error[~observed].mean())
    # Vertices seen in fewer training scans than a 20-component row has parameters (K + 1): maximum
    # likelihood cannot determine their rows; only a prior (bppca) or their registered fill can.
    result["vertices_underdetermined_at_20"] = int(np.count_nonzero(observed[:n_train].sum(axis=0) <= ks[1]))
    result["em_iterations"] = iterations(models)
    result["bppca_components"] = kept(models)
    return result


def appearance(model, rows, n_train, rng):
    """Per-vertex colours of the renders, self-occluded and patch-occluded vertices missing."""
    colours, visible = [], []
    for _, _, sample in rows:
        v = sample.vertices
        ppm = sample.pixels_per_mm
        px = np.round(v[:, :2] * ppm).astype(int)
        h, w = sample.image.shape[:2]
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        pxc = np.clip(px, 0, [w - 1, h - 1])
        depth = sample.depth_complete[pxc[:, 1], pxc[:, 0]]
        seen = inside & np.isfinite(depth) & (np.abs(depth - v[:, 2]) < 1.5)
        image = sample.image if sample.image.ndim == 3 else np.repeat(sample.image[..., None], 3, axis=2)
        colours.append(image[pxc[:, 1], pxc[:, 0]].astype(float).reshape(-1))
        visible.append(seen)
    colours, visible = np.array(colours), np.array(visible)
    occluded = np.array([~patch_mask(model.mean, OCCLUDED_FRACTION, rng) for _ in colours])
    observed = visible & ~occluded
    # A vertex the training renders (almost) never show has no colour to learn: left out.
    keep = observed[:n_train].sum(axis=0) >= 3
    colours = colours.reshape(len(colours), -1, 3)[:, keep].reshape(len(colours), -1)
    visible, occluded, observed = visible[:, keep], occluded[:, keep], observed[:, keep]
    k = min(20, n_train - 1)
    models = fit_all(colours[:n_train], observed[:n_train], (k,))
    out = {}
    test, test_obs = colours[n_train:], observed[n_train:]
    scored = np.repeat(visible[n_train:] & occluded[n_train:], 3, axis=1)  # hidden, yet seen in the render
    shown = int(np.argmax(scored.sum(axis=1)))  # the figure's face: the most hidden yet seen
    figure = {"xy": model.mean[keep, :2], "truth": test[shown], "visible": visible[n_train + shown],
              "observed": test_obs[shown], "reconstructions": {}}
    for name, per_k in models.items():
        rec = per_k[k].reconstruct(test, test_obs)
        out[name] = float(np.sqrt(np.mean((rec - test)[scored] ** 2)))
        figure["reconstructions"][name] = rec[shown]
    return out, figure


def appearance_figure(figure, rmse, path):
    """The related text's Figure 4: an occluded face's colours and their reconstructions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy, seen = figure["xy"], figure["visible"]
    panels = [("render", figure["truth"], seen), ("input (occluded)", figure["truth"], figure["observed"])]
    panels += [(f"{name}: {rmse[name]:.1f}", rec, seen) for name, rec in figure["reconstructions"].items()]
    fig, axes = plt.subplots(1, len(panels), figsize=(3 * len(panels), 3.6))
    for ax, (title, colours, show) in zip(axes, panels):
        rgb = np.clip(colours.reshape(-1, 3) / 255.0, 0, 1)
        ax.scatter(xy[show, 0], xy[show, 1], c=rgb[show], s=2, marker="s", linewidths=0)
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.invert_yaxis()  # the model frame's y points down
        ax.axis("off")
    fig.suptitle("per-vertex colour, 20% of the face occluded (title: RMSE of the occluded, 8-bit levels)",
                 fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plots(result, folder):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for key, title, name in (("simulated", "30% of each face missing in patches", "generalisation.png"),
                             ("registered", "holes left by registration", "generalisation_registered.png")):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for method, curve in result[key]["curve"].items():
            ks = sorted(curve)
            ax.plot(ks, [curve[k] for k in ks], marker="o", label=method)
        ax.set(xlabel="components", ylabel="generalisation: mean vertex error (mm)", title=title)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.savefig(folder / name, dpi=110, bbox_inches="tight")
        plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    sim = result["simulated"]
    for method, spec in sim["specificity_mm"].items():
        axes[0].plot([int(k) for k in spec], list(spec.values()), marker="o", label=method)
    axes[0].set(xlabel="components", ylabel="specificity: mm to the nearest training face", title="specificity")
    for method, var in result["variances"].items():
        var = np.asarray(var)
        axes[1].plot(np.arange(1, len(var) + 1), np.cumsum(var) / result["total_variance"][method], label=method)
    axes[1].set(xlabel="components", ylabel="fraction of the total variance", title="compactness")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.savefig(folder / "specificity_compactness.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smaller sets (within 15 minutes)")
    parser.add_argument("--full", action="store_true",
                        help="full mode (the default without --quick): the larger sets, and the loop closed: a model "
                             "by ppca from 400 registered scans used to synthesise, register and cross-validate "
                             "(configs/quick.toml), beside the built-in model; resumes in --work")
    parser.add_argument("--loop-only", dest="loop_only", action="store_true",
                        help="only the closed loop (full mode's last part)")
    parser.add_argument("--loop-scans", dest="loop_scans", type=int, default=LOOP_SCANS, metavar="N",
                        help=f"registered scans the closed loop's model learns from (default {LOOP_SCANS})")
    parser.add_argument("--plots", metavar="DIR", help="write the figures there")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--appearance-only", dest="appearance_only", metavar="SCANS",
                        help="only the appearance part, on the SCANS registered scans kept in --work")
    parser.add_argument("--work", metavar="DIR", help="keep the synthetic and registered scans there (reruns reuse "
                                                     "them; default a temporary directory)")
    parser.add_argument("--sizes", metavar="TRAIN,TEST,SCANS",
                        help="training faces, unseen faces, registered scans (default 200,50,96 quick, 400,100,200)")
    args = parser.parse_args()
    if args.quick and (args.full or args.loop_only):
        sys.exit("bench_model.py: --quick has no closed loop (--full, --loop-only)")
    start = time.perf_counter()
    if args.loop_only:
        loop = closed_loop_part(args.work, args.loop_scans)
        print(json.dumps({"closed_loop": loop, "seconds": time.perf_counter() - start,
                          "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}), flush=True)
        return
    if args.appearance_only:
        n_scans = int(args.appearance_only)
        with threadpool_limits(limits=1):
            rows = registered_set(Path(args.work) / f"scans{n_scans}", n_scans, args.seed + 100)
            app, figure = appearance(builtin_model(), rows, int(round(0.75 * len(rows))),
                                     np.random.default_rng(args.seed + 1))
        if args.plots:
            Path(args.plots).mkdir(parents=True, exist_ok=True)
            appearance_figure(figure, app, Path(args.plots) / "appearance_occluded.png")
        print(json.dumps({"appearance_rmse": app, "seconds": time.perf_counter() - start}))
        return
    # Registered scans: 3/4 train, 1/4 unseen. Quick mode's 96 (72 training scans): with 48, a 20-component
    # model leaves about 1000 vertices seen in fewer than K + 1 scans and even complete-data PCA is
    # data-starved; 128 closed more of the gap (96% against 83%) but took 16.5 minutes on the shared machine.
    n_train, n_test, n_scans = (200, 50, 96) if args.quick else (400, 100, 200)
    if args.sizes:
        n_train, n_test, n_scans = (int(v) for v in args.sizes.split(","))
    model = builtin_model()
    rng = np.random.default_rng(args.seed)
    with threadpool_limits(limits=1):
        sim, complete = simulated(model, n_train, n_test, args.seed)
        print("simulated:", json.dumps(sim["generalisation_mm"]), file=sys.stderr)
        if args.work:
            rows = registered_set(Path(args.work) / f"scans{n_scans}", n_scans, args.seed + 100)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                rows = registered_set(Path(tmp), n_scans, args.seed + 100)
        n_reg_train = int(round(0.75 * len(rows)))
        reg = registered(model, rows, n_reg_train, rng)
        print("registered:", json.dumps(reg["generalisation_mm"]), file=sys.stderr)
        app, app_figure = appearance(model, rows, n_reg_train, np.random.default_rng(args.seed + 1))
    loop = None if args.quick else closed_loop_part(args.work, args.loop_scans)
    out = {
        "generalisation_mm": sim["generalisation_mm"],
        "generalisation_mm_registered": reg["generalisation_mm"],
        "specificity_mm": sim["specificity_mm"],
        "compactness_20": sim["compactness_20"],
        **{k: complete[k] for k in ("principal_angle_max_rad", "variance_rel_err_max")},
        "em_iterations": {"complete_ppca": complete["em_iterations_complete"], **sim["em_iterations"],
                          **{f"registered_{k}": v for k, v in reg["em_iterations"].items()}},
        "bppca_components": {"simulated": sim["bppca_components"], "registered": reg["bppca_components"]},
        "appearance_rmse": app,
        "registered_scans": len(rows), "registered_train": n_reg_train,
        "registered_observed_fraction": reg["observed_fraction"],
        "registered_vertices_kept_registered": reg["vertices_kept_registered"],
        **{f"registered_{k}": reg[k] for k in ("registration_error_observed_mm", "registration_error_filled_mm",
                                               "vertices_underdetermined_at_20")},
        "specificity_mm_registered": reg["specificity_mm"],
        "n_train": n_train, "n_test": n_test,
        "ppca_vs_complete_20": ratio(sim["generalisation_mm"]),
        "ppca_gap_closed_20": gap(sim["generalisation_mm"]),
        "ppca_gap_closed_20_registered": gap(reg["generalisation_mm"]),
        "ppca_gap_closed_20_registered_rare_registered": gap(reg["generalisation_mm"],
                                                             "pca_mean_filled_rare_registered"),
        "bppca_gap_closed_20_registered": gap(reg["generalisation_mm"], method="bppca"),
        "ppca_vs_complete_20_registered": ratio(reg["generalisation_mm"]),
        **({"closed_loop": loop} if loop else {}),
        "seconds": time.perf_counter() - start,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    print(json.dumps(out), flush=True)
    if args.plots:
        plots({"simulated": sim, "registered": reg, "variances": sim["variances"],
               "total_variance": sim["total_variance"]}, args.plots)
        appearance_figure(app_figure, app, Path(args.plots) / "appearance_occluded.png")


def closed_loop_part(work, scans):
    """The loop closed (full mode): configs/quick.toml's cross-validation with the built-in model and with
    a model learnt by ppca (40 components, the ``EM`` settings) from ``scans`` registered scans; resumes in
    ``work/loop``."""
    from d3dmm.training.config import load_config
    from d3dmm.training.model_loop import closed_loop

    config = load_config(ROOT / "configs" / "quick.toml")
    if work:
        return closed_loop(config, Path(work) / "loop", scans=scans, components=LOOP_COMPONENTS, **EM)
    with tempfile.TemporaryDirectory() as tmp:
        return closed_loop(config, Path(tmp) / "loop", scans=scans, components=LOOP_COMPONENTS, **EM)


def ratio(g):
    """ppca's generalisation over that of PCA of the complete faces (20 components)."""
    return g["ppca"].get("20", float("nan")) / g["pca_complete"].get("20", float("nan"))


def gap(g, filled="pca_mean_filled", method="ppca"):
    """The fraction of the mean-filled model's excess over the complete one that ``method`` removes (20 components)."""
    c, f, p = (g[name].get("20", float("nan")) for name in ("pca_complete", filled, method))
    return (f - p) / (f - c) if f != c else float("nan")


if __name__ == "__main__":
    main()
