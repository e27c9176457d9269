"""Learning active appearance models (``d3dmm aam``): shape, appearance, the Cootes update."""

from .appearance import fit_appearance
from .build import build_aam
from .data import load_aam_images

__all__ = ["build_aam", "fit_appearance", "load_aam_images"]
