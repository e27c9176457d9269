"""Strict TOML configuration: ``[model]`` and the machinery every section is read with.

Each section is a dataclass, every key with a default in code, defined beside the code that
reads it: ``[model]`` here, ``[registration]`` in ``d3dmm.registration.config``, and ``[data]``,
``[cascade]``, ``[evaluation]``, ``[mff]`` in ``d3dmm.training.config``, which assembles the
whole file's reader (``load_config``). An unknown section or key, or a value of the wrong type,
is a ``ValueError`` that names the file, the section and the key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_toml(path):
    """Parse a TOML file; a missing, malformed, oversized (``MAX_TOML_BYTES``) or too deeply
    nested file, or one that is no regular file, is a ``ValueError`` naming it."""
    from d3dmm.io.fileio import MAX_DEPTH, MAX_TOML_BYTES, check_depth, read_text

    path = Path(path)
    text = read_text(path, MAX_TOML_BYTES, "TOML file")
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise ValueError(f"{path}: not a readable TOML file (nested deeper than {MAX_DEPTH} levels)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from exc
    return check_depth(data, path, "TOML file")


MAX_MODEL_IDENTITIES = 10_000  # [model] identities: the built-in model's population


@dataclass
class ModelConfig:
    """``[model]``: which morphable model to use."""

    path: str = "builtin"  # "builtin" or a .npz / .mat / .h5 file
    landmarks: str = ""  # eos landmark mapping TOML, needed for BFM files
    regions: str = ""  # optional JSON region file
    seed: int = 0  # built-in model: population seed
    identities: int = 200  # built-in model: population size
    spacing_mm: float = 1.93  # built-in model: vertex spacing (1.93 mm: 6k vertices)
    components: int = 0  # shape components kept; 0 keeps all

    def validate(self, where):
        check_positive(where, "identities", self.identities, minimum=3)
        check_at_most(where, "identities", self.identities, MAX_MODEL_IDENTITIES)
        check_seed(where, "seed", self.seed)
        check_positive(where, "spacing_mm", self.spacing_mm)
        check_within(where, "spacing_mm", self.spacing_mm, 0.5, 20.0)  # 0.5 mm: about 90k vertices
        if self.components < 0:
            raise ValueError(f"{where} components: expected 0 (all) or a positive count, got {self.components}")


# The documented maxima of counts and seeds: far beyond any run this code is for, low enough
# that a typo (``identities = 1e9``) is refused at once instead of filling memory or never ending.
MAX_SEED = 2**63 - 1
MAX_LAMBDA = 1e12


def check_at_most(where, key, value, maximum):
    """Refuse a count above its documented ``maximum``."""
    if value > maximum:
        raise ValueError(f"{where} {key}: expected at most {maximum}, got {value}")


def check_seed(where, key, value):
    """Refuse a seed that is negative or beyond 2**63 - 1 (numpy's seeding takes neither)."""
    if not 0 <= value <= MAX_SEED:
        raise ValueError(f"{where} {key}: expected a seed in 0..2**63-1, got {value}")


def check_lambdas(where, key, values):
    """Refuse an empty lambda grid or one with a value not in (0, ``MAX_LAMBDA``]."""
    if not values or any(not 0 < v <= MAX_LAMBDA for v in values):
        raise ValueError(f"{where} {key}: expected positive values of at most {MAX_LAMBDA:g}, got {values}")


def check_within(where, key, value, low, high):
    """Refuse a number outside [low, high] (the documented range of the key)."""
    if not low <= value <= high:
        raise ValueError(f"{where} {key}: expected a value in [{low:g}, {high:g}], got {value:g}")


def check_positive(where, key, value, minimum=None):
    """Refuse a number that is not > 0 (or below ``minimum``, when given)."""
    if minimum is not None and value < minimum:
        raise ValueError(f"{where} {key}: expected at least {minimum}, got {value}")
    if not value > 0:
        raise ValueError(f"{where} {key}: expected a positive value, got {value}")


def coerce_value(where, key, value, expected, items=None):
    """``value`` as the type of the key's default (``items``: a list's element type), or a ``ValueError``."""
    if expected is bool:
        if isinstance(value, bool):
            return value
    elif expected is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif expected is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ValueError(f"{where} {key}: expected a finite number, got {value!r}")
            return float(value)
    elif expected is str:
        if isinstance(value, str):
            return value
    elif expected is list:
        if items is str:
            if isinstance(value, list) and all(isinstance(v, str) for v in value):
                return list(value)
            raise ValueError(f"{where} {key}: expected a list of strings, got {value!r}")
        if items == "pairs":  # e.g. [data] views: [[yaw, pitch], ...]
            if isinstance(value, list) and all(
                    isinstance(p, list) and len(p) == 2
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p)
                    for p in value):
                return [[float(v) for v in p] for p in value]
            raise ValueError(f"{where} {key}: expected a list of pairs of finite numbers ([[a, b], ...]), got {value!r}")
        if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            if not all(math.isfinite(v) for v in value):
                raise ValueError(f"{where} {key}: expected finite numbers, got {value!r}")
            return [float(v) for v in value]
        raise ValueError(f"{where} {key}: expected a list of numbers, got {value!r}")
    raise ValueError(f"{where} {key}: expected {expected.__name__}, got {type(value).__name__} {value!r}")


def read_sections(config, data, source="config"):
    """Fill ``config`` from a parsed TOML dict, checking every section and key; returns ``config``.

    ``config`` is a dataclass whose fields are the known sections (in the order error messages
    list them), each a dataclass with ``validate(where)``. Every section is validated, given or not.
    """
    sections = {f.name: f for f in dataclasses.fields(config)}
    for name, table in data.items():
        if name not in sections:
            raise ValueError(f"{source}: unknown section [{name}] (known: {', '.join(sections)})")
        if not isinstance(table, dict):
            raise ValueError(f"{source}: [{name}] must be a table")
        section = getattr(config, name)
        keys = {f.name: f for f in dataclasses.fields(section)}
        where = f"{source}: [{name}]"
        for key, value in table.items():
            if key not in keys:
                known = ", ".join(keys) or "none yet"
                raise ValueError(f"{where} unknown key {key!r} (known: {known})")
            expected = type(getattr(section, key))
            setattr(section, key, coerce_value(where, key, value, expected, keys[key].metadata.get("items")))
    for name in sections:
        getattr(config, name).validate(f"{source}: [{name}]")
    return config
