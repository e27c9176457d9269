"""The fitting methods by name: what ``[evaluation] methods`` chooses from.

Adding a method is one module with a :class:`~d3dmm.training.methods.base.FittingMethod`
subclass and one entry in ``REGISTRY``; the evaluation, its report, the CED plots, the
sample panel and the bootstrap intervals take it from here. The default is every
registered method that can run here.
"""

from __future__ import annotations

from .base import RegularisedMethod
from .eos import EosMethod
from .joint import CascadeJointMethod, LandmarkJointMethod
from .landmark import LandmarkMethod
from .landmark_contour import LandmarkContourMethod
from .mean_shape import MeanShapeMethod
from .mff import CascadeMffMethod, MffJointMethod, MffMethod
from .ours import CascadeMethod
from .targets import TargetsMethod

# The regions every method is scored on (the model's region names).
REGIONS = ("face", "facial_component")
# What the ratios in the report are relative to.
REFERENCE = "landmark"

REGISTRY = {cls.name: cls for cls in (CascadeMethod, CascadeMffMethod, LandmarkMethod, LandmarkContourMethod,
                                      MffMethod, EosMethod, MeanShapeMethod, TargetsMethod, CascadeJointMethod,
                                      LandmarkJointMethod, MffJointMethod)}


def label(name):
    """A method's label for figures (its name when it is not registered)."""
    cls = REGISTRY.get(name)
    return cls.label if cls is not None and cls.label else name


def ordered(names):
    """``names`` in registry order, unregistered ones after, sorted."""
    names = set(names)
    return [n for n in REGISTRY if n in names] + sorted(names - set(REGISTRY))


def methods_of(rows):
    """The method names scored in per-sample records (``results.json`` ``samples``; a slow
    method in some of them only), in registry order."""
    return ordered({k for row in rows for k, v in row.items() if isinstance(v, dict) and "face" in v})


def regularised_methods(names):
    """The classes of ``names`` (every registered method when empty) that choose a
    regularisation weight (:class:`~d3dmm.training.methods.base.RegularisedMethod`) and can
    run here; unknown names are left out (:func:`resolve` checks them)."""
    return [REGISTRY[n] for n in (names or REGISTRY) if n in REGISTRY and issubclass(REGISTRY[n], RegularisedMethod)
            and REGISTRY[n].unavailable() is None]


def resolve(names, have_targets=True, where="[evaluation] methods", joint_views=1):
    """The method classes to score, and those skipped with why.

    Parameters
    ----------
    names : list of str
        Empty: every registered method that can run here (the joint ones only with
        ``joint_views`` >= 2, and then not listed as skipped without: the runs of before).
    have_targets : bool
        Whether registration targets exist (a method with ``needs_target`` needs them).
    joint_views : int
        ``[evaluation] joint_views``: the views a joint method (``joint``) fits together.

    Returns
    -------
    classes : list of type
    skipped : dict of str to str
        Methods of the default left out, with the reason.

    Raises
    ------
    ValueError
        For an unknown or repeated name, or a named method that cannot run here (a joint
        one with ``joint_views`` 1).
    """
    skipped = {}

    def reason(cls):
        if cls.needs_target and not have_targets:
            return "no registration targets were given"
        if cls.joint and joint_views < 2:
            return ("it fits several views of one face together: set [evaluation] joint_views to 2 or more "
                    f"(it is {joint_views})")
        return cls.unavailable()

    if not names:
        classes = []
        for name, cls in REGISTRY.items():
            if cls.joint and joint_views < 2:
                continue
            why = reason(cls)
            if why is None:
                classes.append(cls)
            else:
                skipped[name] = why
        return classes, skipped
    classes = []
    for name in names:
        if name not in REGISTRY:
            raise ValueError(f"{where}: unknown method {name!r} (known: {', '.join(REGISTRY)})")
        if names.count(name) > 1:
            raise ValueError(f"{where}: method {name!r} is listed twice")
        why = reason(REGISTRY[name])
        if why is not None:
            raise ValueError(f"{where}: method {name!r} cannot run here: {why}")
        classes.append(REGISTRY[name])
    return classes, skipped
