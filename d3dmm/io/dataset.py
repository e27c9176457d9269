"""The data set object: a directory's manifest, its sample files and their targets, and
the settings guard every resumable output directory uses.

A data set directory holds ``manifest.json`` (its ``samples`` list gives each sample's
``file`` and ``identity``), the model it was made with (``model.npz`` unless the
manifest's ``model.file`` says otherwise) and the sample files. A registration output
directory holds one target per sample under ``targets/``, named as the sample file, and a
``settings.json`` that records the data set (its path and its manifest's fingerprint) and
the model's fingerprint.

Manifest entries are confined to their data set: a ``file`` is a relative path inside it
(no ``..``, not absolute) and no two entries share a file name (their targets are named by
it).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path, PurePosixPath

from d3dmm.io.fileio import write_json


def read_manifest(data_dir):
    """The data set's manifest; a missing or malformed one is a ``ValueError`` naming it."""
    path = Path(data_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (is {data_dir} a d3dmm data set?)") from None
    except (OSError, ValueError) as exc:  # a JSON or UTF-8 decoding error is a ValueError
        raise ValueError(f"{path}: not a readable manifest ({exc})") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("samples"), list):
        raise ValueError(f"{path}: expected an object with a 'samples' list")
    names = {}
    for i, entry in enumerate(manifest["samples"]):
        where = f"{path}: samples[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object with 'file' and 'identity', got {type(entry).__name__}")
        file, identity = entry.get("file"), entry.get("identity")
        if not isinstance(file, str) or not file:
            raise ValueError(f"{where}: 'file' must be a non-empty string, got {file!r}")
        if not isinstance(identity, str) or not identity:
            raise ValueError(f"{where}: 'identity' must be a non-empty string, got {identity!r}")
        parts = PurePosixPath(file.replace("\\", "/"))
        if parts.is_absolute() or ".." in parts.parts or Path(file).is_absolute():
            raise ValueError(f"{where}: 'file' {file!r} must be a relative path inside the data set")
        if parts.name in names:
            raise ValueError(f"{where}: 'file' {file!r} has the same name as samples[{names[parts.name]}] "
                             f"(targets are named by it)")
        names[parts.name] = i
    return manifest


def manifest_fingerprint(manifest):
    """A hex digest of a manifest's samples (each entry, in order: file, identity and the
    per-sample numbers synthesis records) and its ``data`` settings: the same data set
    wherever its directory is, and another one for another seed."""
    content = {"data": manifest.get("data"), "samples": manifest["samples"]}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def target_path(targets_dir, sample_file):
    """Where the registration target of ``sample_file`` lies in a registration output directory."""
    return Path(targets_dir) / "targets" / Path(sample_file).name


class Dataset:
    """A data set directory.

    Parameters
    ----------
    path : str or Path
    targets : str or Path, optional
        A registration output directory of this data set (``d3dmm register --out``).

    Attributes
    ----------
    path : Path
    manifest : dict
    entries : list of dict
        The manifest's samples (``file``, ``identity``, ...).
    """

    def __init__(self, path, targets=None):
        self.path = Path(path)
        self.targets = None if targets is None else Path(targets)
        self.manifest = read_manifest(self.path)
        self.entries = self.manifest["samples"]

    @property
    def model_path(self):
        """The model file the data set was made with."""
        model = self.manifest.get("model")
        return self.path / (model.get("file", "model.npz") if isinstance(model, dict) else "model.npz")

    def sample_path(self, entry):
        return self.path / entry["file"]

    def sample_paths(self):
        return [self.sample_path(e) for e in self.entries]

    def target_path(self, entry):
        """The entry's target file (it may not exist: a failed registration has none)."""
        if self.targets is None:
            raise ValueError(f"{self.path}: no registration output directory given for its targets")
        return target_path(self.targets, entry["file"])

    def with_targets(self):
        """The entries that have a target file."""
        return [e for e in self.entries if self.target_path(e).is_file()]

    def made_from(self, settings):
        """Whether a registration's ``settings`` record this data set: its manifest's
        fingerprint, or (settings from before it was recorded) its path."""
        recorded = settings.get("data_manifest")
        if recorded is not None:
            return recorded == manifest_fingerprint(self.manifest)
        return settings.get("data") == str(self.path.resolve())

    def check_targets(self, model_fingerprint=None):
        """Refuse a registration output directory made from another data set or model.

        Parameters
        ----------
        model_fingerprint : str, optional
            :func:`d3dmm.io.model_io.model_fingerprint` of the model the targets will train.
        """
        path = self.targets / "settings.json"
        if not path.is_file():
            raise ValueError(f"{path}: no such file (is {self.targets} the output of d3dmm register?)")
        settings = read_settings(path)
        if not self.made_from(settings):
            where = settings.get("data")
            what = (f"from the data set that was at {self.path} before its samples changed"
                    if where == str(self.path.resolve()) else f"from the data set {where}, not from {self.path}")
            raise ValueError(f"{self.targets}: targets registered {what} (d3dmm register --data {self.path} makes "
                             f"its own)")
        if model_fingerprint is not None and settings.get("model") != model_fingerprint:
            raise ValueError(f"{self.targets}: targets registered with another model (fingerprint "
                             f"{settings.get('model')}) than the one given ({model_fingerprint})")


def read_settings(path):
    """A ``settings.json`` as a dict; unreadable, not JSON or not an object is a ``ValueError`` naming it."""
    try:
        settings = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:  # a JSON or UTF-8 decoding error is a ValueError
        raise ValueError(f"{path}: not a readable settings file ({exc})") from None
    if not isinstance(settings, dict):
        raise ValueError(f"{path}: not a readable settings file (expected a JSON object)")
    return settings


def guard_settings(path, settings, what, compare=None):
    """Record ``settings`` in ``path`` (JSON), or refuse a directory that holds other ones.

    Parameters
    ----------
    path : Path
        The directory's ``settings.json``.
    settings : dict
        JSON-serialisable.
    what : str
        Finishes the refusal: ``"{path}: {what}; use a new --out directory"``.
    compare : sequence of str, optional
        Only these keys must agree (the others are recorded, not compared).
    """
    path = Path(path)
    expected = json.loads(json.dumps(settings))
    if path.is_file():
        old = read_settings(path)
        keys = expected.keys() if compare is None else compare
        if any(old.get(k) != expected.get(k) for k in keys):
            raise ValueError(f"{path}: {what}; use a new --out directory")
    else:
        write_json(path, expected)
