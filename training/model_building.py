"""A morphable model learnt from registered scans: ``d3dmm model --targets DIR``.

The registered templates (one target file per scan, :mod:`d3dmm.io.targets`) are in
correspondence with the model they were registered with. They are aligned rigidly
(rotation and translation, millimetres kept: generalised Procrustes on every
registered vertex, see :func:`align_rigidly`), the vertices the registration filled from its prior are treated as
missing (``observed`` False), and the shape model is fitted by
:class:`d3dmm.optim.ppca.PPCA`. The new model keeps the template's triangles, landmarks
and regions (and its albedo model, which the shapes say nothing about).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from d3dmm.core.model import MorphableModel
from d3dmm.core.similarity import similarity
from d3dmm.io.dataset import Dataset, read_settings
from d3dmm.io.model_io import model_fingerprint
from d3dmm.io.models import load_model
from d3dmm.io.targets import load_target
from d3dmm.optim.ppca import METHODS, PPCA

MISSING = ("observed", "none")
# A vertex observed in fewer scans than this, or than the K + 1 parameters of its row of a
# K-component model ([w_i, m_i] per coordinate), cannot be learnt from its observations: it keeps
# its registered (prior-filled) positions in every scan. Below K + 1 observing scans the row's
# least-squares system is singular but for the latents' posterior covariance, so maximum likelihood
# fits it to noise: 10 registered scans, 4 components, the learnt mean reached 200 mm deep (the
# template's 69 mm); 48 scans, 20 components, the vertices seen in 3-20 scans missed unseen faces
# by 3.3-3.4 mm against 2.6 mm for PCA of the complete shapes.
MIN_OBSERVED_SCANS = 3
ALIGN_ITERATIONS = 5
# Weight in the rigid alignment of a vertex the registration filled from its prior, relative to
# an observed one. Aligning on the observed vertices alone lets each scan's holes turn it: the
# shape's own variation over the observed part reads as a rotation. On a rank-4 test set with
# 25% holes the learnt model missed unseen faces by 0.32 mm so (0.27 mm at weight 0.1) and by
# 0.0003 mm at weight 1: the registration places the whole template, fill included, rigidly.
FILL_WEIGHT = 1.0


def target_files(targets_dir):
    """The target files of a registration output (``DIR/targets/*.npz``) or of a folder of them."""
    targets_dir = Path(targets_dir)
    if not targets_dir.is_dir():
        raise ValueError(f"{targets_dir}: no such directory (expected the output of d3dmm register)")
    folder = targets_dir / "targets" if (targets_dir / "targets").is_dir() else targets_dir
    files = sorted(p for p in folder.glob("*.npz") if not p.name.startswith("."))
    if not files:
        raise ValueError(f"{folder}: no target files (*.npz)")
    return files


def template_model(targets_dir, data_dir=None, model=None):
    """The model the targets were registered with, checked against their ``settings.json``.

    Parameters
    ----------
    targets_dir : str or Path
    data_dir : str or Path, optional
        The registered data set (its model file); default the one ``settings.json`` records.
    model : MorphableModel, optional
        Given explicitly (``--model``).

    Returns
    -------
    MorphableModel
    """
    targets_dir = Path(targets_dir)
    settings_path = targets_dir / "settings.json"
    settings = read_settings(settings_path) if settings_path.is_file() else {}
    if model is None:
        if (targets_dir / "model.npz").is_file():  # register wrote the model it was given here
            model = load_model(targets_dir / "model.npz")
        elif data_dir is not None or settings.get("data"):
            model = load_model(Dataset(data_dir or settings["data"]).model_path)
        else:
            raise ValueError(f"{targets_dir}: cannot tell which model the targets were registered with "
                             "(no settings.json or model.npz); give --data DIR or --model")
    recorded = settings.get("model")
    if recorded is not None and recorded != model_fingerprint(model):
        raise ValueError(f"{settings_path}: the targets were registered with another model (fingerprint "
                         f"{recorded}) than the template given ({model_fingerprint(model)})")
    return model


def read_registered(files, n_vertices, say=print):
    """The registered vertices and observed masks of target files; unusable scans skipped.

    A scan with no observed vertex is skipped (said through ``say``); one of another
    template (another vertex count) or with non-finite vertices is an error naming it.

    Returns
    -------
    names : list of str
    vertices : (m, n, 3) float, camera-frame mm
    observed : (m, n) bool
    """
    names, vertices, observed = [], [], []
    for path in files:
        target = load_target(path)  # non-finite vertices: a ValueError naming the file and field
        if len(target.vertices) != n_vertices:
            raise ValueError(f"{path}: {len(target.vertices)} vertices; the template has {n_vertices} (targets "
                             "registered with another template?)")
        if np.count_nonzero(target.observed) < 3:
            say(f"{path}: skipped: {int(np.count_nonzero(target.observed))} observed vertices (at least 3 needed)")
            continue
        names.append(str(path))
        vertices.append(target.vertices)
        observed.append(target.observed)
    if not names:
        raise ValueError(f"{Path(files[0]).parent}: no usable target file")
    return names, np.array(vertices), np.array(observed)


def align_rigidly(vertices, weights, reference, iterations=ALIGN_ITERATIONS):
    """Generalised Procrustes without scale, weighted per scan and vertex.

    Each scan is moved rigidly onto the current mean (weighted over the scans), and the
    mean is held in ``reference``'s frame, so millimetres and the template's placement
    are kept.

    Parameters
    ----------
    vertices : (m, n, 3) float, mm
    weights : (m, n) float
        Non-negative (see ``FILL_WEIGHT``).
    reference : (n, 3) float, mm
        The starting mean (the template model's mean).
    iterations : int

    Returns
    -------
    (m, n, 3) float
        The aligned shapes.
    """
    out = np.array(vertices, dtype=float)
    weights = np.asarray(weights, dtype=float)
    counts = weights.sum(axis=0)
    target = np.asarray(reference, dtype=float)
    for _ in range(iterations):
        for i in range(len(out)):
            _, r, t = similarity(out[i], target, weights[i], allow_scale=False)
            out[i] = out[i] @ r.T + t
        mean = np.einsum("mn,mnk->nk", weights, out) / np.maximum(counts, 1.0)[:, None]
        mean[counts == 0] = out[:, counts == 0].mean(axis=0)
        # Hold the mean in the reference frame: the gauge of a Procrustes mean is free.
        _, r, t = similarity(mean, reference, np.maximum(counts, 1e-9), allow_scale=False)
        target = mean @ r.T + t
    return out


def min_observing_scans(n_components):
    """The scans a vertex must be observed in to be learnt as missing elsewhere (see ``MIN_OBSERVED_SCANS``)."""
    return max(MIN_OBSERVED_SCANS, int(n_components) + 1)


def learnable(observed, n_components=0):
    """``(observed, rare)``: the mask with the vertices observed in fewer than
    :func:`min_observing_scans` scans counted as observed everywhere, and those vertices.

    Parameters
    ----------
    observed : (m, n) bool
    n_components : int
        K of the model to be fitted.

    Returns
    -------
    observed : (m, n) bool
    rare : (n,) bool
    """
    rare = observed.sum(axis=0) < min_observing_scans(n_components)
    return observed | rare, rare


def build_model(targets_dir, data_dir=None, template=None, method="ppca", n_components=40, missing="observed",
                max_iter=500, tol=1e-5, say=None, progress=True):
    """Learn a morphable model from registered scans.

    Parameters
    ----------
    targets_dir : str or Path
        The output of ``d3dmm register`` (or a folder of target files).
    data_dir : str or Path, optional
        The registered data set, to find the template model.
    template : MorphableModel, optional
        The model the targets were registered with (default: found, see :func:`template_model`).
    method : {"pca", "ppca", "bppca"}
    n_components : int
    missing : {"observed", "none"}
        ``observed``: vertices the registration did not observe are missing; ``none``:
        every registered vertex counts (the prior's fill included).
    max_iter, tol : EM settings of :class:`PPCA`.
    say : callable, optional
        Where messages go (default stderr).
    progress : bool

    Returns
    -------
    model : MorphableModel
    report : dict
        Scans used and skipped, vertices that kept their registered positions, EM
        iterations, noise variance, components kept.
    """
    say = say or (lambda text: print(text, file=sys.stderr))
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if missing not in MISSING:
        raise ValueError(f"missing: expected one of {', '.join(MISSING)}, got {missing!r}")
    files = target_files(targets_dir)
    template = template_model(targets_dir, data_dir, template)
    names, vertices, observed = read_registered(files, template.n_vertices, say)
    if len(names) <= n_components:
        raise ValueError(f"{targets_dir}: {len(names)} usable scans; {n_components} components need at least "
                         f"{n_components + 1} (lower --components)")
    if missing == "none":
        observed = np.ones_like(observed)
    shapes = align_rigidly(vertices, np.where(observed, 1.0, FILL_WEIGHT), template.mean)
    observed, rare = learnable(observed, n_components)
    if rare.any():
        say(f"{targets_dir}: {int(rare.sum())} vertices observed in fewer than {min_observing_scans(n_components)} "
            f"scans (at least 3, and K + 1 = {n_components + 1} to determine their rows) keep their registered "
            "positions")
    ppca = PPCA(n_components, method=method, max_iter=max_iter, tol=tol, group=3, progress=progress)
    ppca.fit(shapes.reshape(len(shapes), -1), observed)
    report = {"scans": len(names), "skipped": len(files) - len(names), "method": method, "missing": missing,
              "observed_fraction": float(observed.mean()), "vertices_kept_registered": int(rare.sum()),
              "components": int(ppca.n_components_), "em_iterations": int(ppca.n_iter_),
              "converged": bool(ppca.converged_), "noise_variance_mm2": ppca.noise_variance_}
    model = MorphableModel(
        mean=ppca.mean_.reshape(-1, 3), basis=ppca.components_.T, variances=ppca.explained_variance_,
        triangles=template.triangles, landmark_ids=template.landmark_ids, regions=dict(template.regions),
        albedo_mean=template.albedo_mean, albedo_basis=template.albedo_basis,
        albedo_variances=template.albedo_variances,
        metadata={"source": "targets", "targets": str(targets_dir), "template": model_fingerprint(template),
                  "albedo": "the template's", **report},
    )
    return model, report
