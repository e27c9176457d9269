"""The loop closed: a model learnt from registered scans, then used to synthesise, register and cross-validate.

:func:`closed_loop` synthesises scans with the template model (a seed of its own, so no
cross-validation identity is among them), registers them, learns a model from the targets
(:func:`d3dmm.training.model_building.build_model`, ``ppca`` by default) and runs the same
cross-validation once with the template model and once with the learnt one. Both runs share
the configuration (the data seed, so the identity indices and the identity-disjoint folds
are the same; each model draws its own faces for them), so the learnt model's target floor
and ``ours / landmark`` stand beside the template's.

Every step resumes: the synthesis and registration keep what exists, the learnt model is
reused when its file loads, and :func:`d3dmm.training.crossval.crossval` resumes its folds.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

from d3dmm.io.fileio import read_json, write_json
from d3dmm.io.model_io import load_model_npz, save_model_npz
from d3dmm.io.models import model_from_config

from .crossval import crossval
from .model_building import build_model
from .synth import synthesize

# Offset of the scans' data seed from the cross-validation's: other identities.
SCAN_SEED_OFFSET = 1000


def _learnt_model(out, scans, seed, template, config, method, components, em, progress, say):
    """Synthesise and register ``scans`` scans, learn the model; reuse ``out/learnt.npz`` when it loads."""
    from d3dmm.registration.batch import register_dataset

    path = out / "learnt.npz"
    report_path = out / "learnt_report.json"
    if path.is_file() and report_path.is_file():
        try:
            return load_model_npz(path), path, read_json(report_path)
        except ValueError as error:  # a file left bad by a crash: built again
            say(f"{path}: {error}; building it again")
    c = copy.deepcopy(config)
    c.data.identities, c.data.samples_per_identity, c.data.seed = scans, 1, seed
    synthesize(c, out / "scans", model=template, progress=progress)
    register_dataset(out / "scans", out / "scans_registered", config=c.registration, progress=progress)
    model, report = build_model(out / "scans_registered", template=template, method=method,
                                n_components=components, say=say, progress=progress, **em)
    save_model_npz(model, path)
    write_json(report_path, report)
    return model, path, report


def _scores(summary):
    """The cross-validation numbers compared: per method the mean RMSE (mm) and ours / landmark."""
    out = {}
    for m in ("ours", "landmark", "targets"):
        if m in summary:
            out[f"{m}_face_mm"] = summary[m]["face"]
            out[f"{m}_facial_component_mm"] = summary[m]["facial_component"]
    ratio = summary.get("ours", {}).get("ratio_to_landmark")
    if ratio:
        ci = summary["ours"].get("ratio_to_landmark_ci95", {})
        for region in ("face", "facial_component"):
            out[f"ours_over_landmark_{region}"] = ratio[region]
            if region in ci:  # 95% bootstrap interval over test identities
                out[f"ours_over_landmark_{region}_ci95"] = list(ci[region])
    return out


def closed_loop(config, out, scans=400, components=40, method="ppca", max_iter=500, tol=1e-5, progress=True,
                say=None):
    """Learn a model from ``scans`` registered synthetic scans and cross-validate with it and with the template.

    Parameters
    ----------
    config : d3dmm.training.config.Config
        The cross-validation's configuration; ``[model]`` is the template model (the scans
        are drawn from it and registered with it), ``[data]`` the cross-validation's data
        set (its image size and defects also make the scans), ``[registration]`` both
        registrations.
    out : str or Path
        Work directory (``scans/``, ``scans_registered/``, ``learnt.npz``, ``cv_template/``,
        ``cv_learnt/``); a rerun resumes.
    scans : int
        Scans the model is learnt from (one per identity).
    components : int
        Shape components of the learnt model.
    method : {"pca", "ppca", "bppca"}
    max_iter, tol : EM settings of the learnt model (:class:`d3dmm.optim.ppca.PPCA`).
    progress : bool
    say : callable, optional
        Where messages go (default stderr).

    Returns
    -------
    dict
        ``template`` and ``learnt``: :func:`_scores` of their cross-validations (``targets_face_mm``
        is the target floor); ``learnt_model``: the build report (scans, components, EM iterations).
    """
    say = say or (lambda text: print(text, file=sys.stderr))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    template, _ = model_from_config(config.model)
    _, path, report = _learnt_model(out, scans, config.data.seed + SCAN_SEED_OFFSET, template, config, method,
                                    components, {"max_iter": max_iter, "tol": tol}, progress, say)
    result = {"learnt_model": report, "scans": scans, "components": components, "method": method}
    for name, model_path in (("template", config.model.path), ("learnt", str(path.resolve()))):
        c = copy.deepcopy(config)
        if name == "learnt":
            c.model.path, c.model.components = model_path, 0
        result[name] = _scores(crossval(c, out / f"cv_{name}", progress=progress))
    return result
