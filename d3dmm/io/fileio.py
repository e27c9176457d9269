"""Safe, atomic file access shared by every format.

Arrays are read with ``allow_pickle=False`` and checked field by field, so a bad
file fails with a ``ValueError`` that names the file and the field. Every JSON or TOML
document is read through :func:`read_json` / :func:`parse_json` (and ``d3dmm.config.read_toml``):
regular files only, a size cap, a depth limit, no key twice.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
import tokenize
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
    # PARTIAL_MARK lets a later run holding the directory's lock remove what a kill -9 left.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{PARTIAL_MARK}", suffix=suffix or path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp makes the file 0600; a written output gets the user's umask like any other file.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        if exc.filename is None:  # a write's error ("No space left on device") names no file: name the output
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    except BaseException:
        _unlink_quietly(tmp)
        raise


# In the name of every temporary file atomic_path makes: ".NAME.partial-XXXXXXXX.SUFFIX".
PARTIAL_MARK = ".partial-"


def _unlink_quietly(path):
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def remove_partial_files(folder, recursive=True, lock_name=None):
    """Remove the temporary files :func:`atomic_path` left in ``folder`` (a killed run's).

    Call it only while holding the folder's lock (:mod:`d3dmm.io.lock`): another run's
    files in progress look the same. A sub-folder holding a file ``lock_name`` is another
    run's (``d3dmm synth --out OUT/data`` beside ``crossval --out OUT``) and is left alone.

    Returns
    -------
    list of Path
        The files removed.
    """
    removed = []
    folders = [Path(folder)]
    while folders:
        try:
            entries = list(os.scandir(folders.pop()))
        except (FileNotFoundError, NotADirectoryError, PermissionError):
            continue
        for entry in entries:
            if entry.is_dir(follow_symlinks=False):
                if recursive and not (lock_name and os.path.lexists(os.path.join(entry.path, lock_name))):
                    folders.append(Path(entry.path))
            elif entry.name.startswith(".") and PARTIAL_MARK in entry.name and entry.is_file(follow_symlinks=False):
                _unlink_quietly(entry.path)
                removed.append(Path(entry.path))
    return removed


# -- bounded reading: every document d3dmm reads whole goes through these -----------------
# The most bytes read of a JSON document (manifest, settings, fold file, region file) and of
# a TOML file (config, landmark mapping), and the deepest nesting either may have.
MAX_JSON_BYTES = 256 * 2**20
MAX_TOML_BYTES = 16 * 2**20
MAX_DEPTH = 64

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def check_regular_file(path, expected="a regular file"):
    """Refuse a path that is missing or not a regular file (after symbolic links), naming what it is.

    A FIFO would block a reader and a device never end, so neither is opened.

    Raises
    ------
    ValueError
        ``"{path}: no such file"`` or ``"{path}: is a FIFO (named pipe), expected {expected}"``.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        what = next((name for test, name in _KINDS if test(mode)), "not a regular file")
        raise ValueError(f"{path}: is {what}, expected {expected}")


def read_bytes(path, max_bytes, what="file"):
    """The bytes of a regular file of at most ``max_bytes``, or a ``ValueError`` naming it."""
    check_regular_file(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise ValueError(f"{path}: larger than {max_bytes} bytes, the most d3dmm reads of a {what}")
    return data


def read_text(path, max_bytes, what="file"):
    """:func:`read_bytes` decoded as UTF-8."""
    try:
        return read_bytes(path, max_bytes, what).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a readable {what} (not UTF-8: {exc})") from None


def check_depth(value, where, what="document", limit=MAX_DEPTH):
    """Refuse lists and objects nested deeper than ``limit`` (iteratively: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > limit:
                    raise ValueError(f"{where}: not a readable {what} (nested deeper than {limit} levels)")
                stack.append((child, depth + 1))
    return value


def _unique_keys(where, what):
    def hook(pairs):
        out = {}
        for key, value in pairs:
            if key in out:
                raise ValueError(f"{where}: not a readable {what} (the key {key!r} appears twice in one object)")
            out[key] = value
        return out

    return hook


def parse_json(text, where, what="JSON document"):
    """Decode JSON ``text``: a syntax error, a key twice in one object or nesting deeper
    than ``MAX_DEPTH`` is a ``ValueError`` naming ``where``."""
    try:
        value = json.loads(text, object_pairs_hook=_unique_keys(where, what))
    except RecursionError:
        raise ValueError(f"{where}: not a readable {what} (nested deeper than {MAX_DEPTH} levels)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not a readable {what} ({exc})") from None
    return check_depth(value, where, what)


def read_json(path, what="JSON document", max_bytes=MAX_JSON_BYTES):
    """A JSON file read whole: a regular file of at most ``max_bytes``, UTF-8, checked by
    :func:`parse_json`; every fault a one-line ``ValueError`` naming the file."""
    return parse_json(read_text(path, max_bytes, what), path, what)


def finite_json(obj):
    """``obj`` with every NaN or infinite float replaced by None: JSON has neither, and a
    value that could not be computed is written as ``null``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        # Plain floats inline: a fit's JSON holds thousands, one call each is most of the time.
        return [(v if math.isfinite(v) else None) if type(v) is float else finite_json(v) for v in obj]
    return obj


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
    if path.is_symlink() and not path.exists():
        raise ValueError(f"{option} {path}: a symbolic link to {os.readlink(path)}, which does not exist")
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
    """Write ``obj`` as indented JSON to ``path`` atomically, NaN and infinity as ``null``
    (:func:`finite_json`: the file stays JSON that any reader takes); keys sorted, a list of
    scalars on one line, a list of such lists a row a line (:func:`json_text`)."""
    text = json_text(finite_json(obj))
    with atomic_path(path, suffix=".json") as tmp:
        tmp.write_text(text + "\n")


def _json_key(key):
    """A dict key as JSON writes it (``json.dumps`` turns numbers, booleans and None into strings)."""
    return json.dumps(key if isinstance(key, str) else json.dumps(key))


def json_text(obj, level=0):
    """``obj`` as JSON text: dicts and lists holding containers indented by two spaces, keys
    sorted, as ``json.dumps(indent=2, sort_keys=True)``; a list of scalars on one line, a list of
    such lists (landmarks) a row a line. ``level``: the indent, in steps, of the line ``obj`` is on.

    Why not ``json.dumps(indent=2)``: with an indent, Python's json encodes in pure Python, one
    call per number and a line each (a fit's JSON, about 4000 numbers, took 25 ms); a list of
    scalars goes to the C encoder here in one call. NaN is refused (see :func:`finite_json`).
    """
    pad, inner = "\n" + "  " * level, "\n" + "  " * (level + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = (_json_key(k) + ": " + json_text(v, level + 1) for k, v in sorted(obj.items()))
        return "{" + inner + ("," + inner).join(items) + pad + "}"
    if isinstance(obj, (list, tuple)) and any(isinstance(v, (dict, list, tuple)) for v in obj):
        if all(isinstance(v, (list, tuple)) and not any(isinstance(x, (str, dict, list, tuple)) for x in v) for v in obj):
            # Rows of numbers (landmarks, a history): one encoder call, a row a line.
            rows = json.dumps(obj, allow_nan=False)[1:-1].replace("], [", "]," + inner + "[")
            return "[" + inner + rows + pad + "]"
        return "[" + inner + ("," + inner).join(json_text(v, level + 1) for v in obj) + pad + "]"
    return json.dumps(obj, allow_nan=False)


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
        check_regular_file(self.path, "a .npz file")
        # np.load takes anything that is not a zip for a pickle, and says so: say what it is.
        if not zipfile.is_zipfile(self.path):
            raise ValueError(f"{self.path}: not a readable .npz file (not a zip archive)")
        try:
            with np.load(self.path, allow_pickle=False) as data:
                names = data.files if fields is None else [f for f in data.files if f in set(fields)]
                _check_declared_sizes(self.path, data.zip, names)
                self.arrays = {name: data[name] for name in names}
        # numpy parses an array's header with ast: a corrupt one is a SyntaxError or TokenError.
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, SyntaxError, tokenize.TokenError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(f"{self.path}: "):
                raise  # ours, naming the field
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
        return parse_json(str(value), f"{self.path}: field {name!r}", "JSON string")


def _check_declared_sizes(path, archive, names):
    """Refuse a field whose ``.npy`` header declares more bytes than its member holds: numpy
    allocates the declared shape before reading a zip member (``(10**10,)`` would fill memory)."""
    for name in names:
        try:
            info = archive.getinfo(name + ".npy")
        except KeyError:
            continue
        with archive.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(fh)
            declared = math.prod(shape) * dtype.itemsize
            held = info.file_size - fh.tell()
        if declared > held:
            raise ValueError(f"{path}: field {name!r} declares shape {shape} of {dtype} ({declared} bytes), the file "
                             f"holds {max(held, 0)}")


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
