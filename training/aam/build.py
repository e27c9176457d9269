"""Building an active appearance model from images and their landmarks (``d3dmm aam``).

Shape: Procrustes-aligned PCA with the similarity folded in (:mod:`.shape`); the mean shape's
Delaunay triangulation and reference frame per pyramid level (:func:`d3dmm.aam.model.make_levels`).
Appearance per level: each image's texture sampled in its fitting frame (the image cropped and
resized round its true shape, as a fit resizes round its start: :func:`d3dmm.aam.image.fitting_frame`)
at the frame's pixels warped to the true shape, normalised (grey: zero mean, unit variance), and
:func:`.appearance.fit_appearance`. The Cootes et al. (1998) update per level: every image's
true parameters ``[q, p, lambda]`` displaced at random (``[aam] cootes_*``: scale, rotation and
translation of the shape, its modes and the appearance in standard deviations), the residual
``g_image - g_model`` at the displaced parameters regressed onto the displacement by ridge
regression, one stage of the supervised-descent core (:func:`d3dmm.optim.descent.learn`), its
lambda chosen on held-out identities.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from d3dmm.aam.image import fitting_frame, normalise
from d3dmm.aam.model import AAM, AAMLevel, make_levels
from d3dmm.aam.warp import sample_bilinear, triangulate
from d3dmm.optim.descent import learn

from ..regressors import RidgeLearner
from ..ridge import group_split
from .appearance import fit_appearance
from .shape import shape_model

MIN_IMAGES = 10
N_POINTS = 68
COOTES_LAMBDAS = (1.0, 10.0, 100.0, 1e3, 1e4, 1e5)
HELD_OUT_FRACTION = 0.2


def box_shape(shapes):
    """The mean of the shapes (N, n, 2) in their landmark boxes (centre 0, larger side 1)."""
    out = []
    for s in shapes:
        lo, hi = s.min(axis=0), s.max(axis=0)
        out.append((s - (lo + hi) / 2) / np.max(hi - lo))
    return np.mean(out, axis=0)


def build_aam(images, shapes, identities, config, source="", progress=False):
    """An AAM from training images and their landmarks.

    Parameters
    ----------
    images : list of (H, W) or (H, W, 3) uint8 or float in [0, 1]
    shapes : (N, 68, 2) float, px
    identities : sequence of str
        Who each image shows (held-out identities choose the Cootes regression's lambda).
    config : d3dmm.training.config.AAMConfig
    source : str
        Where the images came from (for the messages and the file's meta).

    Returns
    -------
    AAM
    """
    from .appearance import check_method

    check_method(config.appearance)
    shapes = np.asarray(shapes, dtype=float)
    if len(images) < MIN_IMAGES:
        raise ValueError(f"{source or 'AAM'}: {len(images)} images with landmarks; an AAM needs at least {MIN_IMAGES}")
    if shapes.shape != (len(images), N_POINTS, 2) or not np.all(np.isfinite(shapes)):
        raise ValueError(f"{source or 'AAM'}: expected {len(images)} finite ({N_POINTS}, 2) landmark sets, got "
                         f"{shapes.shape}{'' if np.all(np.isfinite(shapes)) else ' with undefined points'}")
    rng = np.random.default_rng(config.seed)
    model, _ = shape_model(shapes, config.reference_size, config.shape_components)
    triangles = triangulate(model.mean)
    geometry = make_levels(model, triangles, config.levels)
    frames = [fitting_frame(img, s, model.mean, config.levels, config.features) for img, s in
              tqdm(zip(images, shapes), total=len(images), desc="AAM frames", disable=not progress)]
    levels = []
    meta_levels = []
    for l, (scale, level_shape, frame) in enumerate(geometry):
        textures, masks, truths = [], [], []
        for f, s in zip(frames, shapes):
            shape_l = f.to_frame(s) * scale
            points = frame.points(shape_l)
            h, w = f.levels[l].shape[1:]
            inside = (points[:, 0] >= 0) & (points[:, 0] <= w - 1) & (points[:, 1] >= 0) & (points[:, 1] <= h - 1)
            texture, _ = normalise(sample_bilinear(f.levels[l], points), config.features)
            textures.append(texture)
            masks.append(np.tile(inside, len(texture) // len(inside)))
            truths.append(level_shape.project(shape_l))
        masks = np.array(masks)
        a0, basis, variances = fit_appearance(np.array(textures), None if masks.all() else masks,
                                              config.appearance, config.appearance_components)
        # The mean as strong as a texture (Cootes et al.: the normalised mean): a fit's linearisation
        # about A0 (the inverse compositional steepest descent) then sees the contrast of a face.
        textures = np.array(textures)
        a0 = a0 * np.sqrt(np.mean(np.sum(textures**2, axis=1)) / max(float(a0 @ a0), 1e-12))
        level = AAMLevel(scale, level_shape, frame, a0, basis, variances)
        info = {"scale": scale, "pixels": frame.n_pixels, "appearance_modes": int(basis.shape[1])}
        if config.cootes:
            level.cootes, info["cootes"] = _learn_cootes(level, [f.levels[l] for f in frames], np.array(truths),
                                                         identities, config, rng, progress)
        levels.append(level)
        meta_levels.append(info)
    meta = {"features": config.features, "levels": config.levels, "reference_size": config.reference_size,
            "appearance": config.appearance, "fitter": config.fitter, "iterations": config.iterations,
            "starts": config.starts,
            "n_images": len(images), "n_identities": len(set(identities)), "shape_modes": model.n_modes,
            "triangles": int(len(triangles)), "source": str(source), "per_level": meta_levels}
    return AAM(model, triangles, levels, config.features, box_shape(shapes), meta)


def _learn_cootes(level, features, truths, identities, config, rng, progress):
    """The level's Cootes update (a LinearRegressor from residual to displacement) and a report."""
    k = level.shape.n_parameters
    basis, a0 = level.basis, level.appearance_mean
    per = config.cootes_perturbations
    n_images = len(truths)

    def texture(i, params):
        points = level.frame.points(level.shape.instance(params))
        return normalise(sample_bilinear(features[i], points), config.features)[0]

    goal, start, rows, groups = [], [], [], []
    sd_p = np.sqrt(np.maximum(level.shape.variances, 0.0))
    lams = np.array([basis.T @ (texture(i, truths[i]) - a0) for i in range(n_images)])
    sd_a = lams.std(axis=0)  # the gain's and each mode's spread over the training images
    size = config.reference_size * level.scale
    for i in range(n_images):
        lam = lams[i]
        true = np.concatenate([truths[i], lam])
        shape = level.shape.instance(truths[i])
        centre = shape.mean(axis=0)
        for _ in range(per):
            ds = rng.uniform(-config.cootes_scale, config.cootes_scale)
            angle = np.radians(rng.uniform(-config.cootes_rotation_deg, config.cootes_rotation_deg))
            shift = rng.uniform(-config.cootes_shift, config.cootes_shift, 2) * size
            turn = (1 + ds) * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            moved = (shape - centre) @ turn.T + centre + shift
            params = level.shape.project(moved)
            params[4:] += rng.normal(0.0, config.cootes_shape_sd, len(sd_p)) * sd_p
            start.append(np.concatenate([params, lam + rng.normal(0.0, config.cootes_appearance_sd, len(sd_a)) * sd_a]))
            goal.append(true)
            rows.append(i)
            groups.append(identities[i])
    start, goal, rows = np.array(start), np.array(goal), np.array(rows)

    def residuals(current):
        out = np.empty((len(current), len(a0)), dtype=np.float32)
        for j, (i, x) in enumerate(zip(rows, current)):
            out[j] = texture(i, x[:k]) - a0 - basis @ x[k:]
        return out

    train, held = group_split(np.array(groups), HELD_OUT_FRACTION, rng)
    learner = RidgeLearner(COOTES_LAMBDAS, seed=config.seed)
    stages, errors, lambdas, _ = learn(residuals, start, goal, train, held, learner, 1, min_improvement=None,
                                       per_parameter=False, progress=progress, desc=f"Cootes level {level.scale:g}")
    return stages[0], {"samples": int(len(start)), "lambda": lambdas[0],
                       "held_out_error": [errors[0]["held_out"], errors[1]["held_out"]]}
