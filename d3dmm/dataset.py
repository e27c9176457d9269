"""The data set object: a directory's manifest, its sample files and their targets, and
the settings guard every resumable output directory uses.

A data set directory holds ``manifest.json`` (its ``samples`` list gives each sample's
``file`` and ``identity``), the model it was made with (``model.npz`` unless the
manifest's ``model.file`` says otherwise) and the sample files. A registration output
directory holds one target per sample under ``targets/``, named as the sample file.
"""

from __future__ import annotations

import json
from pathlib import Path

from .fileio import write_json


def read_manifest(data_dir):
    """The data set's manifest; a missing or malformed one is a ``ValueError`` naming it."""
    path = Path(data_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (is {data_dir} a d3dmm data set?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable manifest ({exc})") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("samples"), list):
        raise ValueError(f"{path}: expected an object with a 'samples' list")
    return manifest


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
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable settings file ({exc})") from None
        keys = expected.keys() if compare is None else compare
        if not isinstance(old, dict) or any(old.get(k) != expected.get(k) for k in keys):
            raise ValueError(f"{path}: {what}; use a new --out directory")
    else:
        write_json(path, expected)
