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
import os
from pathlib import Path, PurePosixPath

from d3dmm.io.fileio import PARTIAL_MARK, read_json, write_json


def read_manifest(data_dir):
    """The data set's manifest; a missing or malformed one is a ``ValueError`` naming it."""
    path = Path(data_dir) / "manifest.json"
    if not path.exists():
        raise ValueError(f"{path}: no such file (is {data_dir} a d3dmm data set?)")
    manifest = read_json(path, "manifest")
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

    def model_fingerprint(self):
        """The fingerprint (:func:`d3dmm.io.model_io.model_fingerprint`) of the model the data
        set was made with: its manifest's record, else its model file's; None with neither."""
        model = self.manifest.get("model")
        recorded = model.get("fingerprint") if isinstance(model, dict) else None
        if isinstance(recorded, str):
            return recorded
        if not self.model_path.is_file():
            return None
        from d3dmm.io.model_io import model_fingerprint
        from d3dmm.io.models import load_model

        return model_fingerprint(load_model(self.model_path))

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
    settings = read_json(path, "settings file")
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
    if not path.exists():
        # Made by a hard link, which fails when the file exists: of two runs starting at once,
        # one records its settings and the other compares with them (never both recording).
        tmp = path.with_name(f".{path.name}{PARTIAL_MARK}{os.getpid()}")
        write_json(tmp, expected)
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        except OSError:  # a file system without hard links: the rename, racy as it is
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                os.unlink(tmp)
    old = read_settings(path)
    keys = expected.keys() if compare is None else compare
    if any(old.get(k) != expected.get(k) for k in keys):
        raise ValueError(f"{path}: {what}; use a new --out directory")
