"""The output plan of a ``d3dmm fit`` batch: every file's name, fixed before anything is written.

Each input gets a name (its stem, made unique by :func:`d3dmm.io.fileio.output_stems`); its
faces are ``NAME.*`` for one face and ``NAME_faceK.*`` for several, with ``NAME_faces.png``, the
picture of every face. The rule that keeps two inputs' files apart: an input whose name is
another's followed by ``_face<K>``, ``_detected``, ``_depth`` or ``_face<K>`` and one of those
two (so that one of its files could be named as one of the other's) takes its file's extension as well (``grid_face1.npz`` beside
``grid.png`` -> ``grid_face1_npz``), as two inputs of one stem do. A rerun leaves in ``OUT`` only
what it writes under an input's names: the files of an earlier run of the same input that this
run does not write (``NAME_face2.*`` after a rerun that finds two faces, or a kind left out of
``--outputs``) are removed; files of those names recorded as another input's are refused.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from d3dmm.io.fileio import output_stems

# What a face's files add to its name, by output kind (FitResult.save; _detected.pts beside .pts).
FACE_SUFFIXES = {"overlay": ("_overlay.png",), "mesh": (".ply",), "pts": (".pts", "_detected.pts"),
                 "json": (".json",), "depth": ("_depth.png", "_depth.json"), "npy": (".npy",)}
PHOTO_SUFFIXES = {"overlay": ("_faces.png",)}  # one per input
# What one name may be followed by for its files to fall on another's (see above).
_CLASH = re.compile(r"(_face\d+)?(_detected|_depth)?")


def _clashes(name, other):
    """Whether files of input name ``name`` can be named as files of ``other``."""
    name, other = str(name), str(other)
    return name == other or (name.startswith(other + "_") and _CLASH.fullmatch(name[len(other):]) is not None)


def plan_names(paths):
    """The output name of each input (relative paths without suffix), by the rule above.

    Raises
    ------
    ValueError
        When the rule still leaves two inputs' files on one name.
    """
    names = output_stems(paths)
    out = [name.with_name(f"{name.name}_{Path(path).suffix.lstrip('.') or 'file'}")
           if any(_clashes(name, other) for other in names if other != name) else name
           for path, name in zip(paths, names)]
    for i, (path, name) in enumerate(zip(paths, out)):
        for j, other in enumerate(out):
            if i != j and (_clashes(name, other) or _clashes(other, name)):
                raise ValueError(f"{path}: its outputs ({name}.*) would share names with those of {paths[j]} "
                                 f"({other}.*); rename one")
    return out


def face_names(stem, n_faces):
    """The names of an input's ``n_faces`` faces' files: ``[STEM]`` or ``[STEM_face0, ...]``."""
    stem = Path(stem)
    return [stem] if n_faces == 1 else [stem.with_name(f"{stem.name}_face{k}") for k in range(n_faces)]


def planned_files(stem, n_faces, outputs):
    """Every file an input with ``n_faces`` faces writes under ``stem`` for ``outputs``, as a set of Paths."""
    stem = Path(stem)
    files = {stem.with_name(stem.name + s) for kind in outputs for s in PHOTO_SUFFIXES.get(kind, ())}
    for name in face_names(stem, n_faces):
        files |= {name.with_name(name.name + s) for kind in outputs for s in FACE_SUFFIXES[kind]}
    return files


def earlier_files(stem):
    """Files in ``stem``'s folder named as ``stem``'s outputs are (any face count, any kind)."""
    stem = Path(stem)
    if not stem.parent.is_dir():
        return set()
    suffixes = sorted({s for v in FACE_SUFFIXES.values() for s in v}, key=len, reverse=True)
    face = re.compile(re.escape(stem.name) + r"(_face\d+)?(" + "|".join(map(re.escape, suffixes)) + r")$")
    photo = {stem.name + s for v in PHOTO_SUFFIXES.values() for s in v}
    return {p for p in stem.parent.iterdir() if p.is_file() and (face.fullmatch(p.name) or p.name in photo)}


def check_earlier(stem, path):
    """Refuse to write over an earlier run's outputs of another input (a rerun of the same input
    replaces its own): any ``STEM.json`` or ``STEM_faceK.json`` recording another ``image_path``."""
    mine = os.path.abspath(path)
    for record in sorted(earlier_files(stem)):
        if record.suffix != ".json" or record.name.endswith("_depth.json"):
            continue
        try:
            earlier = json.loads(record.read_text()).get("image_path")
        except (OSError, ValueError, AttributeError):
            earlier = None
        if earlier is not None and earlier != mine:
            raise ValueError(f"{record}: the output of {earlier} from an earlier run; use another --out")


def remove_stale(stem, written):
    """Remove the earlier files under ``stem``'s names that this run did not write; returns them."""
    stale = sorted(earlier_files(stem) - {Path(p) for p in written})
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def write_photo(stem, image, faces, outputs, info, face_detector="?", face_info=None):
    """Write one input's files: each face's (:meth:`d3dmm.fit.result.FitResult.save`, and the
    landmarker's points as ``_detected.pts`` with ``pts``) and, with ``overlay``, ``STEM_faces.png``
    with every face numbered; then remove what an earlier run left under its names (see above).

    Parameters
    ----------
    stem : Path
    image : (H, W) or (H, W, 3) array
    faces : list of (Face or None, FitResult)
    outputs : collection of str
    info : dict
        Fields of every face's JSON (the image path, the landmarker).
    face_detector : str
        The face detector's name, recorded with each face's box and score.
    face_info : list of dict, optional
        More fields per face (an AAM landmarker's ``landmarker_converged``).

    Returns
    -------
    list of Path
        The files written.
    """
    from d3dmm.fit.result import write_png
    from d3dmm.io.pts import write_pts

    written = []
    for k, ((face, result), name) in enumerate(zip(faces, face_names(stem, len(faces)))):
        record = dict(info)
        if face_info is not None:
            record.update(face_info[k])
        if face is not None:
            record.update(box=list(face.box), score=face.score, face_detector=face_detector)
        written += result.save(name, image, info=record, outputs=outputs)
        if "pts" in outputs:
            written.append(name.with_name(name.name + "_detected.pts"))
            write_pts(written[-1], result.initial_landmarks, allow_nan=True)
    if "overlay" in outputs:
        from d3dmm.render.pictures import faces_picture

        written.append(stem.with_name(stem.name + "_faces.png"))
        write_png(written[-1], faces_picture(image, [r for _, r in faces]))
    remove_stale(stem, written)  # an earlier run's STEM_face2.* after this one found two faces
    return written
