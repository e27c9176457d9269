"""Registration results: the regression targets of one sample (``TARGET_FORMAT_VERSION``).

One ``.npz`` per sample:

- ``format_version`` int
- ``vertices`` (n, 3) float: the registered template, camera-frame mm
- ``observed`` (n,) bool: the vertex's final target was a scan point
- ``alpha`` (k,) float: target shape coefficients, mm
- ``pose`` (7,) float: target weak-perspective pose vector, then the depth offset (mm)
- ``meta`` JSON: sample file, identity, residuals, per-iteration diagnostics, seconds
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from d3dmm.io.fileio import NpzReader, save_npz
from d3dmm.core.pose import WeakPerspectivePose

TARGET_FORMAT_VERSION = 1


@dataclass(eq=False)
class Target:
    """A sample's registration result. Units as in the module docstring."""

    vertices: np.ndarray
    observed: np.ndarray
    alpha: np.ndarray
    pose: WeakPerspectivePose
    meta: dict = field(default_factory=dict)


def save_target(target, path):
    """Write ``target`` to ``path`` atomically."""
    save_npz(path, {
        "format_version": np.array(TARGET_FORMAT_VERSION),
        "vertices": np.asarray(target.vertices, dtype=np.float64),
        "observed": np.asarray(target.observed, dtype=bool),
        "alpha": np.asarray(target.alpha, dtype=np.float64),
        "pose": target.pose.full_vector,
        "meta": np.array(json.dumps(target.meta, sort_keys=True)),
    })


def load_target(path):
    """Read a target file; a bad file is a ``ValueError`` naming it and the field."""
    r = NpzReader(path)
    r.version(TARGET_FORMAT_VERSION, "target format", path=path)
    vertices = r.get("vertices", kind="f", shape=(None, 3), finite=True)
    return Target(
        vertices=vertices,
        observed=r.get("observed", kind="b", shape=(len(vertices),)),
        alpha=r.get("alpha", kind="f", shape=(None,), finite=True),
        pose=WeakPerspectivePose.from_vector(r.get("pose", kind="f", shape=(7,), finite=True)),
        meta=r.json("meta"),
    )
