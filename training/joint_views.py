"""K-view sets of one identity for the joint fit's evaluation: a view plan instead of random poses.

``VIEW_PLAN`` is the yaw and pitch (degrees) of each view, frontal first; a set of K views takes its
first K. Each view is a sample of :func:`training.synth.make_sample` (same renderer, lighting,
clutter, annotator) with the plan's yaw and pitch.
"""

from __future__ import annotations

import numpy as np

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.evaluation.protocol import SampleScorer

from .config import DataConfig
from .faces import IdentitySource
from .synth import make_sample

VIEW_PLAN = ((0.0, 0.0), (-30.0, 0.0), (30.0, 0.0), (-15.0, 10.0), (15.0, -10.0))


def view_sets(model, n_identities, k, seed=0, data=None):
    """Yield ``k``-view lists of Samples, one list per identity (identity ``i`` of the data-set seed)."""
    if not 1 <= k <= len(VIEW_PLAN):
        raise ValueError(f"views: expected 1 to {len(VIEW_PLAN)}, got {k}")
    data = data or DataConfig(seed=seed, samples_per_identity=len(VIEW_PLAN))
    identities = IdentitySource(model, data.seed, data.detail_mm, data.albedo_detail)
    for i in range(n_identities):
        yield [make_sample(model, identities, data, i * data.samples_per_identity + v, view=VIEW_PLAN[v])
               for v in range(k)]


def shape_rmse_mm(model, alpha, sample):
    """Depth RMSE (mm, face region) of the shape ``alpha`` posed by the sample's true pose."""
    pose = WeakPerspectivePose.from_vector(np.asarray(sample.pose, dtype=float))
    return SampleScorer(model, sample).score(pose.to_camera(model.instance(alpha), sample.pixels_per_mm)).face
