"""Reading and writing morphable models.

Formats:

- the project's own ``.npz`` (``MODEL_FORMAT_VERSION``; schema in README.md);
- Basel Face Model 2009 ``01_MorphableModel.mat`` (micrometres, ``shapeEV`` are
  standard deviations, ``tl`` 1-based);
- Basel Face Model 2017 ``.h5`` (``shape/model/mean``, ``pcaBasis``, ``pcaVariance``,
  ``shape/representer/cells``; needs the optional ``h5py``).

The BFM files carry no landmarks: give a mapping file in eos's TOML format
(``[landmark_mappings]``, iBUG index 1-based = vertex id 0-based). A region file
(JSON object: region name to a list of 0-based vertex ids) is optional. BFM's frame
(y up, z toward the viewer) is turned 180 degrees about x into the model frame.
"""

from __future__ import annotations

import json

import numpy as np

from d3dmm.config import read_toml
from d3dmm.io.fileio import NpzReader, read_json, save_npz
from d3dmm.core.landmarks import N_LANDMARKS
from d3dmm.core.model import MorphableModel

MODEL_FORMAT_VERSION = 1
# Turning BFM's frame into ours: (x, y, z) -> (x, -y, -z), a proper rotation.
_BFM_SIGNS = np.array([1.0, -1.0, -1.0])
# A plausible face is this wide (mm) once in millimetres; used to catch unit mistakes.
FACE_EXTENT_RANGE_MM = (50.0, 500.0)


def model_to_arrays(model, prefix=""):
    """The model's ``.npz`` fields, names prefixed (to embed a model in another file)."""
    names = sorted(model.regions)
    arrays = {
        "format_version": np.array(MODEL_FORMAT_VERSION),
        "mean": model.mean,
        "basis": model.basis,
        "variances": model.variances,
        "triangles": model.triangles.astype(np.int32),
        "landmark_ids": model.landmark_ids.astype(np.int64),
        "region_names": np.array(names, dtype=str),
        "region_masks": np.array([model.regions[n] for n in names], dtype=bool),
        "metadata": np.array(json.dumps(model.metadata)),
    }
    if model.albedo_mean is not None:
        arrays["albedo_mean"] = model.albedo_mean
        if model.albedo_basis is not None:
            arrays["albedo_basis"] = model.albedo_basis
            arrays["albedo_variances"] = model.albedo_variances
    return {prefix + k: v for k, v in arrays.items()}


def save_model_npz(model, path):
    """Write ``model`` to ``path`` in the project's ``.npz`` schema, atomically."""
    save_npz(path, model_to_arrays(model))


def load_model_npz(path):
    """Read a model written by :func:`save_model_npz`.

    Raises
    ------
    ValueError
        Naming the file and field, for a missing or malformed field or an unknown
        format version.
    """
    model = model_from_arrays(NpzReader(path))
    _check_extent(path, model.mean)
    return model


def model_from_arrays(r, prefix=""):
    """Build a model from the checked fields of an open ``NpzReader`` (names may be prefixed)."""
    r.version(MODEL_FORMAT_VERSION, "model format", prefix + "format_version", quote=False)
    mean = r.get(prefix + "mean", kind="f", shape=(None, 3), finite=True)
    n = mean.shape[0]
    basis = r.get(prefix + "basis", kind="f", shape=(3 * n, None), finite=True)
    variances = r.get(prefix + "variances", kind="f", shape=(basis.shape[1],), finite=True)
    triangles = r.get(prefix + "triangles", kind="iu", shape=(None, 3))
    landmark_ids = r.get(prefix + "landmark_ids", kind="iu", shape=(N_LANDMARKS,))
    names = r.get(prefix + "region_names", kind="U", shape=(None,))
    masks = r.get(prefix + "region_masks", kind="b", shape=(len(names), n))
    albedo_mean = r.get(prefix + "albedo_mean", kind="f", shape=(n, 3), finite=True, optional=True)
    albedo_basis = r.get(prefix + "albedo_basis", kind="f", shape=(3 * n, None), finite=True, optional=True)
    albedo_var = None
    if albedo_basis is not None:
        albedo_var = r.get(prefix + "albedo_variances", kind="f", shape=(albedo_basis.shape[1],), finite=True)
    metadata = r.json(prefix + "metadata")
    try:
        return MorphableModel(
            mean=mean, basis=basis, variances=variances, triangles=triangles, landmark_ids=landmark_ids,
            regions={str(k): m for k, m in zip(names, masks)}, albedo_mean=albedo_mean,
            albedo_basis=albedo_basis, albedo_variances=albedo_var, metadata=metadata,
        )
    except ValueError as exc:
        raise ValueError(f"{r.path}: {exc}") from exc


def read_landmark_mapping(path, n_vertices):
    """Read an eos landmark mapping file.

    Parameters
    ----------
    path : str or Path
        TOML with a ``[landmark_mappings]`` table: ``"<iBUG index, 1-based>" = <vertex id, 0-based>``.
    n_vertices : int

    Returns
    -------
    (68,) int
        Vertex id per 0-based iBUG index, -1 where unmapped.
    """
    table = read_toml(path).get("landmark_mappings")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: missing table [landmark_mappings]")
    ids = np.full(N_LANDMARKS, -1, dtype=np.int64)
    keys = {}
    for key in table:
        try:
            index = int(key)
        except ValueError:
            raise ValueError(f"{path}: landmark_mappings key {key!r} is not an iBUG index 1..68") from None
        # int() takes "037", "+37", " 37" and "3_7" too: two spellings of one landmark would
        # silently keep the last.
        if index in keys:
            raise ValueError(f"{path}: landmark_mappings keys {keys[index]!r} and {key!r} both name iBUG landmark "
                             f"{index}")
        keys[index] = key
    for index, key in keys.items():
        if key != str(index):
            raise ValueError(f"{path}: landmark_mappings key {key!r} is not written as an iBUG index 1..68 "
                             f"(expected {str(index)!r})")
        if not 1 <= index <= N_LANDMARKS:
            raise ValueError(f"{path}: landmark_mappings key {key!r} is outside the iBUG range 1..68")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{path}: landmark_mappings.{key} is {value!r}, expected an integer vertex id")
        if not 0 <= value < n_vertices:
            raise ValueError(f"{path}: landmark_mappings.{key} = {value} is outside the model's vertex ids 0..{n_vertices - 1}")
        ids[index - 1] = value
    if not np.any(ids >= 0):
        raise ValueError(f"{path}: [landmark_mappings] maps no landmark")
    return ids


def read_region_file(path, n_vertices):
    """Read a region file: a JSON object mapping region names to 0-based vertex id lists.

    Returns
    -------
    dict of str to (n,) bool
    """
    data = read_json(path, "JSON region file")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of region name to vertex ids")
    regions = {}
    for name, ids in data.items():
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise ValueError(f"{path}: region {name!r} must be a list of integer vertex ids")
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= n_vertices):
            raise ValueError(f"{path}: region {name!r} has vertex ids outside 0..{n_vertices - 1}")
        mask = np.zeros(n_vertices, dtype=bool)
        mask[ids] = True
        regions[name] = mask
    return regions


def _to_model_frame(mean, basis):
    n = mean.size // 3
    signs = np.tile(_BFM_SIGNS, n)
    return (mean.reshape(-1) * signs).reshape(n, 3), basis * signs[:, None]


def _orthonormal_basis(path, field, basis, variances):
    """Return unit columns; a basis stored scaled by its standard deviations is normalised."""
    norms = np.linalg.norm(basis, axis=0)
    if np.any(norms == 0):
        raise ValueError(f"{path}: field {field!r} has an all-zero column")
    unit = basis / norms
    gram = unit.T @ unit
    if np.abs(gram - np.eye(len(gram))).max() > 1e-3:
        raise ValueError(f"{path}: field {field!r}: columns are not orthogonal, so this is not a PCA basis")
    return unit


def _check_extent(path, mean):
    extent = float(np.ptp(mean[:, 0]))
    lo, hi = FACE_EXTENT_RANGE_MM
    if not lo <= extent <= hi:
        raise ValueError(
            f"{path}: the mean shape is {extent:g} units wide after conversion to mm; expected {lo:g}-{hi:g} mm "
            "(wrong units?)"
        )


def _bfm_model(path, mean, basis, variances, triangles, landmarks, regions, metadata, albedo=None):
    if landmarks is None:
        raise ValueError(f"{path}: a Basel Face Model needs a landmark mapping file (eos TOML) to define its landmarks")
    for name, value in (("mean", mean), ("basis", basis), ("variances", variances)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{path}: {name} has non-finite values")
    n = mean.size // 3
    if basis.shape[0] != 3 * n or variances.size != basis.shape[1]:
        raise ValueError(f"{path}: basis {basis.shape} and variances {variances.shape} do not fit {n} vertices")
    order = np.argsort(-variances, kind="stable")
    mean, basis = _to_model_frame(mean, basis[:, order])
    _check_extent(path, mean)
    albedo_kw = {}
    if albedo is not None:
        albedo_kw = {"albedo_mean": np.clip(albedo.reshape(-1, 3), 0, 1)}
    try:
        return MorphableModel(
            mean=mean, basis=basis, variances=variances[order], triangles=triangles,
            landmark_ids=read_landmark_mapping(landmarks, n),
            regions=read_region_file(regions, n) if regions is not None else {},
            metadata=metadata, **albedo_kw,
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def load_bfm2009(path, landmarks, regions=None):
    """Read the Basel Face Model 2009 (``01_MorphableModel.mat``).

    Parameters
    ----------
    path : str or Path
    landmarks : str or Path
        eos landmark mapping TOML.
    regions : str or Path, optional
        JSON region file.

    Returns
    -------
    MorphableModel
        In millimetres, model frame; variances = ``(shapeEV / 1000)^2``.
    """
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    try:
        mat = loadmat(str(path))
    except NotImplementedError as exc:  # MATLAB v7.3 files are HDF5
        raise ValueError(f"{path}: MATLAB v7.3 file; save it as -v7 or convert it to the d3dmm .npz format") from exc
    except (OSError, ValueError, TypeError, MatReadError) as exc:
        raise ValueError(f"{path}: not a readable .mat file ({exc})") from exc
    fields = {}
    for name in ("shapeMU", "shapePC", "shapeEV", "tl"):
        if name not in mat:
            raise ValueError(f"{path}: missing field {name!r}")
        value = np.asarray(mat[name])
        if value.dtype.kind not in "fiu":
            raise ValueError(f"{path}: field {name!r} has dtype {value.dtype}, expected numbers")
        fields[name] = value.astype(float)
    mean_um = fields["shapeMU"].reshape(-1)
    if mean_um.size % 3:
        raise ValueError(f"{path}: field 'shapeMU' has {mean_um.size} values, not a multiple of 3")
    basis = fields["shapePC"]
    if basis.ndim != 2 or basis.shape[0] != mean_um.size:
        raise ValueError(f"{path}: field 'shapePC' has shape {basis.shape}, expected ({mean_um.size}, k)")
    sd_um = fields["shapeEV"].reshape(-1)
    if np.any(sd_um <= 0):
        raise ValueError(f"{path}: field 'shapeEV' must hold positive standard deviations")
    tl = fields["tl"]
    if tl.ndim != 2 or tl.shape[1] != 3:
        raise ValueError(f"{path}: field 'tl' has shape {tl.shape}, expected (m, 3)")
    if tl.min() < 1:
        raise ValueError(f"{path}: field 'tl' has ids below 1; BFM 2009 triangles are 1-based")
    basis = _orthonormal_basis(path, "shapePC", basis, sd_um**2)
    albedo = None
    if "texMU" in mat and np.asarray(mat["texMU"]).size == mean_um.size:
        albedo = np.asarray(mat["texMU"], dtype=float).reshape(-1) / 255.0
    return _bfm_model(
        path, mean_um / 1000.0, basis, (sd_um / 1000.0) ** 2, tl.astype(np.int64) - 1, landmarks, regions,
        {"source": "bfm2009", "path": str(path)}, albedo,
    )


def load_bfm2017(path, landmarks, regions=None):
    """Read the Basel Face Model 2017 (``.h5``; needs ``h5py``, the ``bfm2017`` extra).

    Units are detected from the mean's size (mm, micrometres or metres).
    """
    try:
        import h5py
    except ImportError as exc:
        raise ImportError("reading BFM 2017 .h5 files needs h5py: pip install 'd3dmm[bfm2017]'") from exc
    try:
        fh = h5py.File(str(path), "r")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 file ({exc})") from exc
    with fh:
        data = {}
        for name in ("shape/model/mean", "shape/model/pcaBasis", "shape/model/pcaVariance", "shape/representer/cells"):
            if name not in fh:
                raise ValueError(f"{path}: missing dataset {name!r}")
            data[name] = np.asarray(fh[name][()], dtype=float)
    mean = data["shape/model/mean"].reshape(-1)
    basis = data["shape/model/pcaBasis"]
    variances = data["shape/model/pcaVariance"].reshape(-1)
    cells = data["shape/representer/cells"]
    if mean.size % 3:
        raise ValueError(f"{path}: dataset 'shape/model/mean' has {mean.size} values, not a multiple of 3")
    if basis.ndim != 2 or basis.shape[0] != mean.size:
        raise ValueError(f"{path}: dataset 'shape/model/pcaBasis' has shape {basis.shape}, expected ({mean.size}, k)")
    if np.any(variances <= 0):
        raise ValueError(f"{path}: dataset 'shape/model/pcaVariance' must be positive")
    if cells.ndim != 2 or 3 not in cells.shape:
        raise ValueError(f"{path}: dataset 'shape/representer/cells' has shape {cells.shape}, expected (3, m)")
    triangles = (cells.T if cells.shape[0] == 3 else cells).astype(np.int64)
    basis = _orthonormal_basis(path, "shape/model/pcaBasis", basis, variances)
    width = float(np.ptp(mean[0::3]))
    factor = 1.0
    if width > 1e4:
        factor = 1e-3  # micrometres
    elif width < 5.0:
        factor = 1e3  # metres
    return _bfm_model(
        path, mean * factor, basis, variances * factor**2, triangles, landmarks, regions,
        {"source": "bfm2017", "path": str(path), "unit_factor_to_mm": factor},
    )


def model_fingerprint(model):
    """A hex digest of what fitting depends on (shape model, triangles, landmarks, regions):
    equal for the same model however it was loaded, so outputs can record which one made them."""
    import hashlib

    h = hashlib.sha256()
    for a in (model.mean, model.basis, model.variances, model.triangles, model.landmark_ids):
        h.update(np.ascontiguousarray(a).tobytes())
    for name in sorted(model.regions):
        h.update(name.encode())
        h.update(np.packbits(model.regions[name]).tobytes())
    return h.hexdigest()[:16]
