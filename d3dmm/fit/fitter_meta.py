"""The typed metadata of a fitter file: :class:`FitterMeta` and the parts' layouts.

A fitter file's ``meta`` field is one JSON object (:func:`meta_to_json`):

- ``format_version``: ``FITTER_FORMAT_VERSION``;
- ``detector`` and ``cascade``: each part's layout (:class:`DetectorLayout`,
  :class:`CascadeLayout`: stage kinds, canonical frame, feature parameters), which reading
  the part's arrays needs;
- the fields of :class:`FitterMeta`: how the cascade starts (``start``), the face
  detectors' box corrections (``box_corrections``), the baselines' lambdas chosen on the
  fitter's training set (``lambdas``), the training report (``training``), the ``[cascade]``
  config it was trained with (``config``) and, for the built-in model's default fitter,
  its recipe (``default_fitter``).

:func:`meta_from_json` checks every field: one that does not parse is a ``ValueError``
naming the file and the field, e.g. ``fitter.npz: meta field 'start.kind': expected one of
landmark_fit, landmark_contour_fit, mean_shape, got 'middle'``. Files of version 2 (the
same layout without ``lambdas``, its other :class:`FitterMeta` fields optional) are read
too, a missing field taking its default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from d3dmm.fit.features import Features, features_from_params
from d3dmm.fit.landmark_fit import START_KINDS
from d3dmm.io.fileio import check_format_version

__all__ = ["FITTER_FORMAT_VERSION", "BoxCorrection", "CascadeLayout", "CascadeStageErrors", "CascadeStart",
           "DefaultFitterRecipe", "DetectorLayout", "DetectorStageErrors", "FitterMeta", "TrainingReport",
           "meta_from_json", "meta_to_json"]

# The layout of a fitter file this d3dmm writes; it reads this one and ``READABLE_VERSIONS``.
FITTER_FORMAT_VERSION = 3
# Version 2's meta has every field of version 3 but ``lambdas``; its optional fields default.
READABLE_VERSIONS = (2, FITTER_FORMAT_VERSION)
# The largest layout a fitter file may declare (each far beyond any trained one): stages per
# part, a canonical frame's side (px), a feature's cell side (px) and cells per side.
MAX_STAGES, MAX_FRAME_PX, MAX_CELL_PX, MAX_CELLS = 100, 1024, 64, 32


@dataclass(frozen=True)
class CascadeStart:
    """How the cascade starts from 2D landmarks (:func:`d3dmm.fit.landmark_fit.cascade_start`).

    Attributes
    ----------
    kind : {"landmark_fit", "landmark_contour_fit", "mean_shape"}
    sigma_mm : float, mm
        The landmarks' noise on the face that weighs the landmark fit's shape prior
        (positive for the landmark fits; ``mean_shape`` ignores it).
    """

    kind: str = "mean_shape"
    sigma_mm: float = 0.0

    def to_json(self):
        return {"kind": self.kind, "sigma_mm": self.sigma_mm}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("kind", "sigma_mm"))
        kind = r.choice(obj["kind"], f"{name}.kind", START_KINDS)
        sigma = r.number(obj["sigma_mm"], f"{name}.sigma_mm", minimum=0.0)
        if kind != "mean_shape" and not sigma > 0:
            r.fail(f"{name}.sigma_mm", f"expected a value > 0 for the start {kind!r}, got {sigma!r}")
        return cls(kind, sigma)


@dataclass(frozen=True)
class BoxCorrection:
    """How one face detector's box maps onto the landmark box the landmark detector learned
    from (:func:`d3dmm.training.box_correction.learn_box_corrections`).

    Attributes
    ----------
    shift : (2,) float
        The centre's shift, in units of the box's width and height.
    scale : (2,) float
        The landmark box's width and height over the detector box's.
    spread : (4,) float
        The standard deviation of the shift and scale over the matched renders.
    matched, tried : int
        Renders where the detector found the face, of those tried.
    """

    shift: tuple
    scale: tuple
    spread: tuple
    matched: int
    tried: int

    def as_dict(self):
        """The form :func:`d3dmm.fit.face_detector.corrected_box` takes."""
        return {"shift": list(self.shift), "scale": list(self.scale), "spread": list(self.spread),
                "matched": self.matched, "tried": self.tried}

    to_json = as_dict

    @classmethod
    def from_dict(cls, value, name="box correction"):
        """From the dict :func:`d3dmm.training.box_correction.learn_box_corrections` gives per
        detector, checked as a file's is (a ``ValueError`` names ``name``'s field)."""
        return cls.from_json(_Reader("box correction"), value, name)

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("shift", "scale", "spread", "matched", "tried"))
        return cls(r.numbers(obj["shift"], f"{name}.shift", length=2),
                   r.numbers(obj["scale"], f"{name}.scale", length=2, minimum=0.0, positive=True),
                   r.numbers(obj["spread"], f"{name}.spread", length=4, minimum=0.0),
                   r.integer(obj["matched"], f"{name}.matched"), r.integer(obj["tried"], f"{name}.tried"))


@dataclass(frozen=True)
class DetectorStageErrors:
    """The landmark detector's mean landmark error after one stage (the start first), in
    canonical px, on training and on held-out identities."""

    train_px: float
    held_out_px: float

    def to_json(self):
        return {"train_px": self.train_px, "held_out_px": self.held_out_px}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("train_px", "held_out_px"))
        return cls(r.number(obj["train_px"], f"{name}.train_px", finite=False),
                   r.number(obj["held_out_px"], f"{name}.held_out_px", finite=False))


@dataclass(frozen=True)
class CascadeStageErrors:
    """The cascade's parameter errors after one stage (the start first).

    Attributes
    ----------
    train, held_out : float
        Mean squared parameter error, each parameter over its spread at the start, on
        training and on held-out identities (dimensionless).
    held_out_per_parameter : (n_shape + 6,) float
        The same per parameter, held-out identities.
    held_out_rms : (n_shape + 6,) float or None
        Root mean square error per parameter in its own units (shape: standard deviations;
        pose: the canonical frame's), held-out identities: ``ours+mff``'s prior on the
        cascade's shape. None in version 2 files that lack it.
    """

    train: float
    held_out: float
    held_out_per_parameter: tuple
    held_out_rms: tuple | None = None

    def to_json(self):
        return {"train": self.train, "held_out": self.held_out,
                "held_out_per_parameter": list(self.held_out_per_parameter),
                "held_out_rms": None if self.held_out_rms is None else list(self.held_out_rms)}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("train", "held_out", "held_out_per_parameter"), ("held_out_rms",))
        rms = obj.get("held_out_rms")
        return cls(r.number(obj["train"], f"{name}.train", finite=False),
                   r.number(obj["held_out"], f"{name}.held_out", finite=False),
                   r.numbers(obj["held_out_per_parameter"], f"{name}.held_out_per_parameter", finite=False),
                   None if rms is None else r.numbers(rms, f"{name}.held_out_rms", minimum=0.0))


@dataclass(frozen=True)
class TrainingReport:
    """What training the fitter measured (:func:`d3dmm.training.train.train_fitter`'s report).

    Attributes
    ----------
    cascade_stage_errors : tuple of CascadeStageErrors
        The start first, then one per stage kept.
    cascade_lambdas : tuple
        Per stage, the ridge lambda chosen: a float, or a tuple of floats per parameter.
    detector_stage_errors : tuple of DetectorStageErrors
        The start first (empty when the detector was trained elsewhere).
    detector_lambdas : tuple
        Per detector stage, as ``cascade_lambdas``.
    samples, augmented_samples : int
        Training images, and initialisations the cascade learned from.
    detector_seconds, initialisation_seconds, cascade_seconds : float, s
    """

    cascade_stage_errors: tuple
    cascade_lambdas: tuple
    detector_stage_errors: tuple = ()
    detector_lambdas: tuple = ()
    samples: int = 0
    augmented_samples: int = 0
    detector_seconds: float = 0.0
    initialisation_seconds: float = 0.0
    cascade_seconds: float = 0.0

    _SCALARS = ("samples", "augmented_samples", "detector_seconds", "initialisation_seconds", "cascade_seconds")

    def to_json(self):
        return {"cascade_stage_errors": [e.to_json() for e in self.cascade_stage_errors],
                "cascade_lambdas": [_lambda_json(v) for v in self.cascade_lambdas],
                "detector_stage_errors": [e.to_json() for e in self.detector_stage_errors],
                "detector_lambdas": [_lambda_json(v) for v in self.detector_lambdas],
                **{k: getattr(self, k) for k in self._SCALARS}}

    @classmethod
    def from_report(cls, report):
        """The typed report from training's dict (its keys this class does not know are left out)."""
        known = {k: report[k] for k in ("cascade_stage_errors", "detector_stage_errors", *cls._SCALARS)
                 if k in report}
        for k in ("cascade_lambdas", "detector_lambdas"):
            if k in report:
                known[k] = [np.asarray(v).tolist() for v in report[k]]
        stage_keys = {"cascade_stage_errors": ("train", "held_out", "held_out_per_parameter", "held_out_rms"),
                      "detector_stage_errors": ("train_px", "held_out_px")}
        for k, keys in stage_keys.items():
            if k in known:
                known[k] = [{key: e[key] for key in keys if key in e} for e in known[k]]
        return cls.from_json(_Reader("training report"), known, "training")

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("cascade_stage_errors", "cascade_lambdas"),
                       ("detector_stage_errors", "detector_lambdas", *cls._SCALARS))
        out = {"cascade_stage_errors": tuple(CascadeStageErrors.from_json(r, e, f"{name}.cascade_stage_errors[{i}]")
                                             for i, e in enumerate(r.array(obj["cascade_stage_errors"],
                                                                           f"{name}.cascade_stage_errors", 1))),
               "cascade_lambdas": r.lambdas(obj["cascade_lambdas"], f"{name}.cascade_lambdas")}
        if "detector_stage_errors" in obj:
            out["detector_stage_errors"] = tuple(
                DetectorStageErrors.from_json(r, e, f"{name}.detector_stage_errors[{i}]")
                for i, e in enumerate(r.array(obj["detector_stage_errors"], f"{name}.detector_stage_errors")))
        if "detector_lambdas" in obj:
            out["detector_lambdas"] = r.lambdas(obj["detector_lambdas"], f"{name}.detector_lambdas")
        for k in ("samples", "augmented_samples"):
            if k in obj:
                out[k] = r.integer(obj[k], f"{name}.{k}")
        for k in ("detector_seconds", "initialisation_seconds", "cascade_seconds"):
            if k in obj:
                out[k] = r.number(obj[k], f"{name}.{k}", minimum=0.0)
        return cls(**out)


@dataclass(frozen=True)
class DefaultFitterRecipe:
    """How the built-in model's default fitter was made (:mod:`d3dmm.training.default_fitter`):
    ``identities`` times ``samples_per_identity`` synthetic images of data set seed ``seed``,
    trained against ``targets`` (a description)."""

    identities: int
    samples_per_identity: int
    seed: int
    targets: str

    def to_json(self):
        return {"identities": self.identities, "samples_per_identity": self.samples_per_identity, "seed": self.seed,
                "targets": self.targets}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("identities", "samples_per_identity", "seed", "targets"))
        return cls(r.integer(obj["identities"], f"{name}.identities"),
                   r.integer(obj["samples_per_identity"], f"{name}.samples_per_identity"),
                   r.integer(obj["seed"], f"{name}.seed"), r.string(obj["targets"], f"{name}.targets"))


@dataclass(frozen=True)
class FitterMeta:
    """What a fitter does beyond its arrays, and the record of its training.

    Attributes
    ----------
    start : CascadeStart
        How the cascade starts from landmarks, as it was trained (default: the mean shape,
        which needs no training of its own).
    box_corrections : dict of str to BoxCorrection
        Per face detector name, its box's correction onto the landmark detector's box
        (:meth:`d3dmm.fit.fitter.Fitter.fit_faces` applies it).
    lambdas : dict of str to float
        Per baseline method name (``landmark``, ``landmark_contour``, ``eos``), the
        regularisation chosen on the fitter's training set, which ``d3dmm evaluate``
        scores it with (units the method's: px^2 for the landmark fits).
    training : TrainingReport or None
    config : dict or None
        The ``[cascade]`` section the fitter was trained with (a record: nothing reads it).
    default_fitter : DefaultFitterRecipe or None
        Set for the built-in model's default fitter.
    """

    start: CascadeStart = field(default_factory=CascadeStart)
    box_corrections: dict = field(default_factory=dict)
    lambdas: dict = field(default_factory=dict)
    training: TrainingReport | None = None
    config: dict | None = None
    default_fitter: DefaultFitterRecipe | None = None

    def held_out_rms(self):
        """The cascade's held-out RMS error per parameter after its last stage (see
        :class:`CascadeStageErrors`), or None when the report lacks it."""
        if self.training is None or not self.training.cascade_stage_errors:
            return None
        return self.training.cascade_stage_errors[-1].held_out_rms

    def to_json(self):
        return {"start": self.start.to_json(),
                "box_corrections": {k: v.to_json() for k, v in sorted(self.box_corrections.items())},
                "lambdas": {k: float(v) for k, v in sorted(self.lambdas.items())},
                "training": None if self.training is None else self.training.to_json(),
                "config": self.config,
                "default_fitter": None if self.default_fitter is None else self.default_fitter.to_json()}


@dataclass(frozen=True)
class DetectorLayout:
    """The landmark detector's layout: stage kinds (:mod:`d3dmm.fit.regressor`), canonical
    frame (``size`` px square, the box inset by ``margin`` px) and features."""

    stages: tuple
    size: int
    margin: int
    features: Features

    @classmethod
    def of(cls, detector):
        return cls(tuple(s.kind for s in detector.stages), int(detector.size), int(detector.margin), detector.features)

    def to_json(self):
        return {"stages": list(self.stages), "size": self.size, "margin": self.margin,
                "features": self.features.params()}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("stages", "size", "margin", "features"))
        size = r.integer(obj["size"], f"{name}.size", minimum=8, maximum=MAX_FRAME_PX)
        return cls(r.strings(obj["stages"], f"{name}.stages", MAX_STAGES), size,
                   r.integer(obj["margin"], f"{name}.margin", maximum=(size - 1) // 2 - 1),
                   r.features(obj["features"], f"{name}.features"))


@dataclass(frozen=True)
class CascadeLayout:
    """The cascade's layout: stage kinds, shape coefficients regressed, canonical frame
    (``size`` px square, ``canonical_scale`` of it the face) and features."""

    stages: tuple
    n_shape: int
    size: int
    canonical_scale: float
    features: Features

    @classmethod
    def of(cls, cascade):
        return cls(tuple(s.kind for s in cascade.stages), int(cascade.n_shape), int(cascade.size),
                   float(cascade.canonical_scale), cascade.features)

    def to_json(self):
        return {"stages": list(self.stages), "n_shape": self.n_shape, "size": self.size,
                "canonical_scale": self.canonical_scale, "features": self.features.params()}

    @classmethod
    def from_json(cls, r, value, name):
        obj = r.object(value, name, ("stages", "n_shape", "size", "canonical_scale", "features"))
        return cls(r.strings(obj["stages"], f"{name}.stages", MAX_STAGES),
                   r.integer(obj["n_shape"], f"{name}.n_shape", minimum=1),
                   r.integer(obj["size"], f"{name}.size", minimum=8, maximum=MAX_FRAME_PX),
                   r.number(obj["canonical_scale"], f"{name}.canonical_scale", minimum=0.0, positive=True),
                   r.features(obj["features"], f"{name}.features"))


def meta_to_json(meta, detector, cascade):
    """The ``meta`` JSON object of a fitter file.

    Parameters
    ----------
    meta : FitterMeta
    detector : DetectorLayout
    cascade : CascadeLayout

    Returns
    -------
    dict
    """
    return {"format_version": FITTER_FORMAT_VERSION, "detector": detector.to_json(), "cascade": cascade.to_json(),
            **meta.to_json()}


def meta_from_json(obj, where):
    """Parse a fitter file's ``meta`` JSON object.

    Parameters
    ----------
    obj : object
        The decoded JSON.
    where : str
        The file, named in every error.

    Returns
    -------
    meta : FitterMeta
    detector : DetectorLayout
    cascade : CascadeLayout

    Raises
    ------
    ValueError
        ``"{where}: fitter format version ..."`` for a version this d3dmm does not read;
        ``"{where}: meta field '{name}': {problem}"`` for a field that does not parse.
    """
    version = obj.get("format_version") if isinstance(obj, dict) else None
    check_format_version(where, version, READABLE_VERSIONS, "versions", "fitter format version",
                         " (train the fitter again)")
    r = _Reader(where)
    fields = ("start", "box_corrections", "lambdas", "training", "config", "default_fitter")
    if version == FITTER_FORMAT_VERSION:
        obj = r.object(obj, "", ("format_version", "detector", "cascade", *fields))
    else:
        obj = r.object(obj, "", ("format_version", "detector", "cascade"), tuple(f for f in fields if f != "lambdas"))
    detector = DetectorLayout.from_json(r, obj["detector"], "detector")
    cascade = CascadeLayout.from_json(r, obj["cascade"], "cascade")
    meta = {}
    if "start" in obj:
        meta["start"] = CascadeStart.from_json(r, obj["start"], "start")
    if "box_corrections" in obj:
        corrections = r.object(obj["box_corrections"], "box_corrections", any_keys=True)
        meta["box_corrections"] = {k: BoxCorrection.from_json(r, v, f"box_corrections.{k}")
                                   for k, v in corrections.items()}
    if "lambdas" in obj:
        lambdas = r.object(obj["lambdas"], "lambdas", any_keys=True)
        meta["lambdas"] = {k: r.number(v, f"lambdas.{k}", minimum=0.0, positive=True) for k, v in lambdas.items()}
    if obj.get("training") is not None:
        meta["training"] = TrainingReport.from_json(r, obj["training"], "training")
    if obj.get("config") is not None:
        meta["config"] = r.object(obj["config"], "config", any_keys=True)
    if obj.get("default_fitter") is not None:
        meta["default_fitter"] = DefaultFitterRecipe.from_json(r, obj["default_fitter"], "default_fitter")
    return FitterMeta(**meta), detector, cascade


def _lambda_json(value):
    return list(value) if isinstance(value, tuple) else value


class _Reader:
    """Checks the values of one file's meta JSON; each error names the file and the field."""

    def __init__(self, where):
        self.where = where

    def fail(self, name, problem):
        raise ValueError(f"{self.where}: meta field {name!r}: {problem}")

    @staticmethod
    def _got(value):
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."

    def object(self, value, name, required=(), optional=(), any_keys=False):
        """``value`` as a dict with string keys: every ``required`` key present and, unless
        ``any_keys``, no key outside ``required`` and ``optional``."""
        if not isinstance(value, dict):
            self.fail(name or "meta", f"expected an object, got {self._got(value)}")
        prefix = f"{name}." if name else ""
        for key in value:
            if not isinstance(key, str):
                self.fail(name or "meta", f"expected string keys, got {self._got(key)}")
        for key in required:
            if key not in value:
                self.fail(prefix + key, "missing")
        if not any_keys:
            unknown = sorted(set(value) - set(required) - set(optional))
            if unknown:
                self.fail(prefix + unknown[0], "unknown field")
        return value

    def integer(self, value, name, minimum=0, maximum=None):
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            self.fail(name, f"expected an integer >= {minimum}, got {self._got(value)}")
        if maximum is not None and value > maximum:
            self.fail(name, f"expected an integer <= {maximum}, got {self._got(value)}")
        return value

    def number(self, value, name, minimum=None, positive=False, finite=True):
        """A float (an int is taken); with ``finite``, no NaN or infinity."""
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            self.fail(name, f"expected a number, got {self._got(value)}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond any float
            self.fail(name, f"expected a finite number, got {self._got(value)}")
        if finite and not math.isfinite(value):
            self.fail(name, f"expected a finite number, got {value!r}")
        if minimum is not None and not (value > minimum if positive else value >= minimum):
            self.fail(name, f"expected a number {'>' if positive else '>='} {minimum:g}, got {value!r}")
        return value

    def array(self, value, name, min_length=0):
        if not isinstance(value, list) or len(value) < min_length:
            self.fail(name, f"expected a list{f' of at least {min_length}' if min_length else ''}, got "
                            f"{self._got(value)}")
        return value

    def numbers(self, value, name, length=None, **checks):
        self.array(value, name)
        if length is not None and len(value) != length:
            self.fail(name, f"expected {length} numbers, got {len(value)}")
        return tuple(self.number(v, f"{name}[{i}]", **checks) for i, v in enumerate(value))

    def lambdas(self, value, name):
        """Per stage, a positive lambda or a list of them (one per parameter)."""
        out = []
        for i, v in enumerate(self.array(value, name)):
            if isinstance(v, list):
                out.append(self.numbers(v, f"{name}[{i}]", minimum=0.0, positive=True))
            else:
                out.append(self.number(v, f"{name}[{i}]", minimum=0.0, positive=True))
        return tuple(out)

    def string(self, value, name):
        if not isinstance(value, str):
            self.fail(name, f"expected a string, got {self._got(value)}")
        return value

    def strings(self, value, name, max_length=None):
        items = self.array(value, name)
        if max_length is not None and len(items) > max_length:
            self.fail(name, f"expected at most {max_length} items, got {len(items)}")
        return tuple(self.string(v, f"{name}[{i}]") for i, v in enumerate(items))

    def choice(self, value, name, choices):
        if not isinstance(value, str) or value not in choices:
            self.fail(name, f"expected one of {', '.join(choices)}, got {self._got(value)}")
        return value

    def features(self, value, name):
        where = f"{self.where}: meta field {name!r}"
        if isinstance(value, dict):  # int() would take 6.5, "6" or true; and a huge cell would fill memory
            for key, most in (("cell_px", MAX_CELL_PX), ("n_cells", MAX_CELLS)):
                if key in value:
                    self.integer(value[key], f"{name}.{key}", minimum=1, maximum=most)
        try:
            return features_from_params(value, where)
        except (TypeError, ValueError, OverflowError) as exc:  # a parameter the kind does not take, or not a number
            if str(exc).startswith(where):
                raise
            self.fail(name, str(exc))
