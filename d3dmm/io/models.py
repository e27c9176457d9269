"""Which model a command or an API call means: the built-in one or a file, with overrides.

Above both the model files (:mod:`d3dmm.io.model_io`) and the built-in model
(:mod:`d3dmm.io.builtin`), so neither imports the other's caller.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from d3dmm.config import ModelConfig
from d3dmm.io.builtin import builtin_model
from d3dmm.io.fileio import check_regular_file
from d3dmm.io.model_io import load_bfm2009, load_bfm2017, load_model_npz, read_landmark_mapping, read_region_file

_PROCESS_MODELS = {}


def cached_model(path):
    """``load_model(path)``, read once per process: batch workers get a path, not the model.

    The file's size and modification time are part of the key, so a rewritten file is read again.
    """
    stat = Path(path).stat()
    key = (str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _PROCESS_MODELS:
        _PROCESS_MODELS.clear()
        _PROCESS_MODELS[key] = load_model(path)
    return _PROCESS_MODELS[key]


def load_model(path=None, landmarks=None, regions=None):
    """Load a model by file type: ``None`` or ``"builtin"``, ``.npz``, ``.mat`` (BFM 2009), ``.h5`` (BFM 2017).

    Parameters
    ----------
    path : str or Path, optional
    landmarks : str or Path, optional
        eos landmark mapping TOML: needed for BFM files; for a ``.npz`` it replaces the
        file's own ``landmark_ids``.
    regions : str or Path, optional
        JSON region file; for a ``.npz`` its regions replace those of the same name.
    """
    if path is None or str(path) == "builtin":
        model = builtin_model()
        return _with_overrides(model, "builtin", landmarks, regions)
    path = Path(path)
    check_regular_file(path, "a model file")  # a FIFO would block the .mat and .h5 readers
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _with_overrides(load_model_npz(path), path, landmarks, regions)
    if suffix == ".mat":
        return load_bfm2009(path, landmarks, regions)
    if suffix in (".h5", ".hdf5"):
        return load_bfm2017(path, landmarks, regions)
    raise ValueError(f"{path}: unknown model file type {suffix!r}; expected .npz, .mat (BFM 2009) or .h5 (BFM 2017)")


def _with_overrides(model, path, landmarks, regions):
    """A loaded model with its landmarks and regions replaced from a mapping and a region file."""
    changes = {}
    if landmarks:
        changes["landmark_ids"] = read_landmark_mapping(landmarks, model.n_vertices)
    if regions:
        changes["regions"] = {**model.regions, **read_region_file(regions, model.n_vertices)}
    if not changes:
        return model
    try:
        return replace(model, **changes)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def model_from_config(model_config=None, path=None, landmarks=None, regions=None, default=None):
    """The one way a command turns options and ``[model]`` into a model.

    Command-line values win over the config's: ``path`` over ``[model] path``,
    ``landmarks`` over ``[model] landmarks``, ``regions`` over ``[model] regions``;
    ``[model] components`` truncates any model. The built-in model is built from
    ``[model] seed``, ``identities`` and ``spacing_mm``.

    Parameters
    ----------
    model_config : d3dmm.config.ModelConfig, optional
    path, landmarks, regions : str or Path, optional
    default : str or Path, optional
        The model to use when neither ``path`` nor ``[model] path`` names a file (a data
        set's own ``model.npz``, for the commands that read a data set).

    Returns
    -------
    model : MorphableModel
    source : str
        ``"builtin"`` or the file path.
    """
    c = model_config or ModelConfig()
    source = str(path) if path else c.path
    if source == "builtin" and default is not None:
        source = str(default)
    landmarks = landmarks or c.landmarks or None
    regions = regions or c.regions or None
    if source == "builtin":
        model = _with_overrides(builtin_model(c.seed, c.identities, c.spacing_mm, c.components or None), source,
                                landmarks, regions)
        return model, source
    model = load_model(source, landmarks=landmarks, regions=regions)
    if c.components:
        model = model.truncated(min(c.components, model.n_components))
    return model, source
