"""The tracker's learned failure check: a logistic classifier on a fit's own features.

It answers, from nothing but the fit (no ground truth), whether a frame's fit found the face:
the features (``FEATURES``) are how far the landmark detector still wanted to move, how far the
fitted model's landmarks lie from the detector's, the cascade's last pose update, and how much
the pose and scale jumped from the previous frame. It is learned (``d3dmm.training.track_check``)
on synthetic tracking fits whose success is known (the fitted landmarks within a tenth of the
face's size of the truth), and stored in a versioned ``.npz``: ``coef``, ``intercept``, the
features' ``mean`` and ``scale`` and a ``meta`` JSON (format version, feature names, training report).
"""

from __future__ import annotations

import json

import numpy as np

from d3dmm.io.fileio import NpzReader, check_format_version, save_npz

CHECK_FORMAT_VERSION = 1
FEATURES = ("detector_step", "model_residual", "cascade_pose_step", "rotation_jump_deg", "scale_jump",
            "detector_first_step", "outside_fraction")


class FailureCheck:
    """``p(failure | features)`` by logistic regression on standardised features.

    Parameters
    ----------
    coef : (len(FEATURES),) float
    intercept : float
    mean, scale : (len(FEATURES),) float
        The standardisation.
    threshold : float
        Re-detect above this failure probability.
    report : dict, optional
    """

    def __init__(self, coef, intercept, mean, scale, threshold=0.5, report=None):
        self.coef = np.asarray(coef, dtype=float).reshape(-1)
        self.intercept = float(intercept)
        self.mean = np.asarray(mean, dtype=float).reshape(-1)
        self.scale = np.asarray(scale, dtype=float).reshape(-1)
        n = len(FEATURES)
        if not (self.coef.shape == self.mean.shape == self.scale.shape == (n,)):
            raise ValueError(f"failure check: expected {n} coefficients, means and scales, got "
                             f"{self.coef.shape}, {self.mean.shape}, {self.scale.shape}")
        self.threshold = float(threshold)
        self.report = dict(report or {})

    def probability(self, features):
        """Failure probability ``(...)`` of features ``(..., len(FEATURES))``."""
        from scipy.special import expit

        z = (np.asarray(features, dtype=float) - self.mean) / self.scale
        return expit(z @ self.coef + self.intercept)

    def failed(self, features):
        return self.refuses(self.probability(features))

    def refuses(self, probability):
        """Whether a fit of failure ``probability`` (:meth:`probability`) is refused: above the threshold."""
        return bool(probability > self.threshold)

    def save(self, path):
        meta = {"format_version": CHECK_FORMAT_VERSION, "features": list(FEATURES), "threshold": self.threshold,
                "report": self.report}
        save_npz(path, {"coef": self.coef, "intercept": np.array(self.intercept), "mean": self.mean,
                        "scale": self.scale, "meta": np.array(json.dumps(meta, sort_keys=True))})

    @classmethod
    def load(cls, path):
        """Read a check file; a ``ValueError`` names the file for another format or feature list."""
        r = NpzReader(path)
        meta = r.json("meta")
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: field 'meta': expected an object")
        check_format_version(path, meta.get("format_version"), (CHECK_FORMAT_VERSION,), "failure check")
        if meta.get("features") != list(FEATURES):
            raise ValueError(f"{path}: features {meta.get('features')!r}, this d3dmm's are {list(FEATURES)}")
        n = len(FEATURES)
        return cls(r.get("coef", kind="f", shape=(n,), finite=True), float(r.get("intercept", kind="f", shape=())),
                   r.get("mean", kind="f", shape=(n,), finite=True), r.get("scale", kind="f", shape=(n,), finite=True),
                   float(meta.get("threshold", 0.5)), meta.get("report"))
