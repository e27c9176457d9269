"""Features sampled at points of a canonical image: one interface, a registry by name.

A feature kind turns a canonical grey image into a source (binned once per image) and
samples a descriptor per point from it. Its own parameters (``cell_px``, ``n_cells``)
travel with it into the fitter file (:meth:`Features.params`). Adding a kind is one class
with ``kind``, ``channels``, ``source`` and ``at``, and one entry in ``FEATURES``; the config and the
fitter file check names against ``FEATURES``.
"""

from __future__ import annotations

from d3dmm.fit.hog import HogImage, PatchImage


class Features:
    """HOG cells round each point (the paper's features).

    Parameters
    ----------
    cell_px : int
        Cell side, canonical pixels.
    n_cells : int
        Cells per side of the square round each point.
    """

    kind = "hog"
    channels = 9  # orientation bins

    def __init__(self, cell_px=6, n_cells=4):
        if int(cell_px) < 1 or int(n_cells) < 1:
            raise ValueError(f"features {self.kind}: cell_px and n_cells must be positive, got {cell_px}, {n_cells}")
        self.cell_px = int(cell_px)
        self.n_cells = int(n_cells)

    def source(self, gray, compact=False):
        """The per-image source (gradients binned once), from a canonical grey image ``(S, S)``."""
        return HogImage(gray, compact)

    def at(self, source, points):
        """(L, d) float: one descriptor per point (canonical px)."""
        return source.descriptors(points, self.cell_px, self.n_cells)

    @property
    def dim(self):
        """Descriptor length per point."""
        return self.n_cells**2 * self.channels

    def params(self):
        """The JSON-serialisable description stored in a fitter file."""
        return {"kind": self.kind, "cell_px": self.cell_px, "n_cells": self.n_cells}

    def __eq__(self, other):
        return type(self) is type(other) and self.params() == other.params()


class PatchFeatures(Features):
    """Raw intensity patches: the mean grey level of the same cells (for comparison)."""

    kind = "patches"
    channels = 1  # the grey level

    def source(self, gray, compact=False):
        return PatchImage(gray, compact)


FEATURES = {cls.kind: cls for cls in (Features, PatchFeatures)}


def make_features(kind, where="features", **params):
    """A feature kind by name; an unknown one is a ``ValueError`` naming ``where`` and the known ones."""
    if kind not in FEATURES:
        raise ValueError(f"{where}: unknown feature kind {kind!r} (known: {', '.join(FEATURES)})")
    try:
        return FEATURES[kind](**params)
    except TypeError as exc:
        raise ValueError(f"{where}: bad parameters {params} for feature kind {kind!r} ({exc})") from None


def features_from_params(params, where="features"):
    """Inverse of :meth:`Features.params`."""
    if not isinstance(params, dict) or "kind" not in params:
        raise ValueError(f"{where}: expected an object with a 'kind', got {params!r}")
    rest = {k: v for k, v in params.items() if k != "kind"}
    return make_features(params["kind"], where, **rest)
