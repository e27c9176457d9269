"""Safe, atomic file access shared by every format.

Arrays are read with ``allow_pickle=False`` and checked field by field, so a bad
file fails with a ``ValueError`` that names the file and the field.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path, suffix=None):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    Readers never see a half-written file, and a crash leaves the old file intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix or path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp makes the file 0600; a written output gets the user's umask like any other file.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_writable(path, kind, option="--out"):
    """Check before long work that ``path`` can be written: a file (``kind="file"``) or a
    directory (``kind="dir"``; a missing one is not made: its nearest existing folder must
    take a new file), with a clear ``ValueError`` otherwise.

    Parameters
    ----------
    path : str or Path
    kind : {"file", "dir"}
    option : str
        Named in the message.
    """
    path = Path(path)
    if kind == "file":
        if path.is_dir():
            raise ValueError(f"{option} {path}: is a directory, expected a file")
        folder = path.parent
    else:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{option} {path}: is a file, expected a directory")
        folder = path
    # Nothing is made here: the nearest existing folder must take a new file.
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        if not existing.is_dir():
            raise NotADirectoryError(20, "not a directory", str(existing))
        fd, probe = tempfile.mkstemp(dir=existing, prefix=".d3dmm-write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot write in {existing} ({exc.strerror or exc})") from None


def save_npz(path, arrays, compress=False):
    """Write a dict of arrays to ``path`` atomically (no pickled objects)."""
    for name, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise ValueError(f"{path}: field {name!r} has dtype object, which cannot be stored without pickle")
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path, suffix=".npz") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for name, value in arrays.items():
                # A fixed timestamp (np.savez stamps the current time) keeps files byte-identical.
                info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = method
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def write_json(path, obj):
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with atomic_path(path, suffix=".json") as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text(path, text):
    """Write text to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def check_format_version(path, found, readable, kind, field="field 'format_version' is", advice=""):
    """Refuse a file written in a format version this d3dmm does not read, naming the file.

    The message is ``"{path}: {field} {found!r}; this d3dmm reads {kind} {readable}{advice}"``,
    several readable versions joined by ``", "``.

    Parameters
    ----------
    path : str or Path
    found : object
        The file's version: an int to be read (a JSON meta may hold anything, or nothing).
    readable : int or tuple of int
        The version(s) this d3dmm reads.
    kind : str
        What is read, e.g. ``"sample format"``.
    field : str
        Where the file's version was found.
    advice : str
        Appended to the message.

    Raises
    ------
    ValueError
    """
    readable = (readable,) if isinstance(readable, int) else tuple(readable)
    # type(): True and 2.0 compare equal to 1 and 2 but are no version number.
    if type(found) is not int or found not in readable:
        raise ValueError(f"{path}: {field} {found!r}; this d3dmm reads {kind} {', '.join(map(str, readable))}{advice}")


class NpzReader:
    """Checked access to the fields of one ``.npz`` file, read on open.

    Parameters
    ----------
    path : str or Path
    fields : iterable of str, optional
        Read only these (those present); the others are never decompressed or copied.
    """

    def __init__(self, path, fields=None):
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: no such file")
        # np.load takes anything that is not a zip for a pickle, and says so: say what it is.
        if not zipfile.is_zipfile(self.path):
            raise ValueError(f"{self.path}: not a readable .npz file (not a zip archive)")
        try:
            with np.load(self.path, allow_pickle=False) as data:
                names = data.files if fields is None else [f for f in data.files if f in set(fields)]
                self.arrays = {name: data[name] for name in names}
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as exc:
            raise ValueError(f"{self.path}: not a readable .npz file ({exc})") from exc

    def __contains__(self, name):
        return name in self.arrays

    def get(self, name, *, kind=None, shape=None, finite=False, optional=False):
        """Return field ``name`` after checking it.

        Parameters
        ----------
        kind : str, optional
            Allowed numpy dtype kinds, e.g. ``"f"``, ``"iu"``, ``"b"``, ``"U"``.
        shape : tuple, optional
            Expected shape; ``None`` entries match any length.
        finite : bool
            Require every value to be finite (NaN allowed nowhere).
        optional : bool
            Return ``None`` when the field is absent instead of raising.
        """
        if name not in self.arrays:
            if optional:
                return None
            raise ValueError(f"{self.path}: missing field {name!r}")
        value = self.arrays[name]
        if kind is not None and value.dtype.kind not in kind:
            raise ValueError(f"{self.path}: field {name!r} has dtype {value.dtype}, expected kind {kind!r}")
        if shape is not None and not shape_matches(value.shape, shape):
            raise ValueError(f"{self.path}: field {name!r} has shape {value.shape}, expected {format_shape(shape)}")
        if finite and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise ValueError(f"{self.path}: field {name!r} has non-finite values")
        return value

    def version(self, readable, kind, name="format_version", *, path=None, quote=True):
        """The 0-d integer field ``name``, checked to be a ``readable`` version (:func:`check_format_version`).

        ``path`` names the file in the message (default this reader's path); ``quote``
        puts the field's name in quotes there.
        """
        found = int(self.get(name, kind="iu", shape=()))
        field = f"field {name!r} is" if quote else f"field {name} is"
        check_format_version(self.path if path is None else path, found, readable, kind, field)
        return found

    def json(self, name, optional=False):
        """Return a JSON object stored as a 0-d string field."""
        value = self.get(name, kind="U", shape=(), optional=optional)
        if value is None:
            return None
        try:
            return json.loads(str(value))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.path}: field {name!r} is not valid JSON ({exc})") from exc


def output_stems(paths):
    """Unique output names for a batch of input files, without suffix.

    Each input's own stem when they are all different (``photos/a.jpg`` -> ``a``); else, for
    the inputs whose stems collide, their path relative to the inputs' common folder
    (``x/0.npz`` and ``y/0.npz`` -> ``x/0``, ``y/0``), with the suffix kept where that still
    collides (``a.jpg``, ``a.png`` -> ``a_jpg``, ``a_png``). The same file given twice is
    one output.

    Parameters
    ----------
    paths : list of str or Path

    Returns
    -------
    list of Path
        Relative, one per input.
    """
    full = [Path(os.path.abspath(p)) for p in paths]
    stems = [Path(p.stem) for p in full]
    if len(set(zip(stems, full))) == len(set(stems)) or len(full) < 2:
        return stems
    root = Path(os.path.commonpath([str(p.parent) for p in full]))
    out = []
    for p, stem in zip(full, stems):
        clash = any(q != p and Path(q.stem) == stem for q in full)
        out.append(p.relative_to(root).with_suffix("") if clash else stem)
    first = list(out)
    for i, (p, name) in enumerate(zip(full, first)):
        if any(q != p and other == name for q, other in zip(full, first)):
            out[i] = name.with_name(f"{name.name}_{p.suffix.lstrip('.') or 'file'}")
    return out


def shape_matches(actual, expected):
    return len(actual) == len(expected) and all(e is None or a == e for a, e in zip(actual, expected))


def format_shape(shape):
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
