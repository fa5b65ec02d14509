"""The object set (gentlegrasp/data/objects.toml): load, validate, look up.

Validation errors name the object and the field, so a typo in the data file is found at once.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_PATH = Path(__file__).resolve().parent.parent / "data" / "objects.toml"

CATEGORIES: tuple[str, ...] = ("rigid", "household", "soft", "fruit_veg", "irregular")
# shape -> number of size values and what they mean
SHAPES: dict[str, tuple[int, str]] = {
    "sphere": (1, "[diameter]"),
    "cylinder": (2, "[diameter, length]"),
    "box": (3, "[x, y, z]"),
    "ellipsoid": (3, "[x, y, z] diameters"),
    "cluster": (2, "[diameter, count]"),
}
_FIELDS = ("id", "name", "category", "shape", "size", "mass_g", "stiffness_n_per_mm", "friction")


class ObjectSpecError(ValueError):
    """A bad entry in the object file; the message names the object and the field."""


@dataclass(frozen=True)
class ObjectSpec:
    """One test object. Lengths in mm, mass in g, stiffness in N/mm (see objects.toml's header)."""

    id: int
    name: str
    category: str
    shape: str
    size: tuple[float, ...]
    mass_g: float
    stiffness_n_per_mm: float
    friction: float

    @property
    def mass_kg(self) -> float:
        return self.mass_g * 1e-3

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """Bounding extents in the hand frame as placed: x along the fingers, y across, z off the palm."""
        s = self.size
        if self.shape == "sphere":
            return (s[0], s[0], s[0])
        if self.shape == "cylinder":  # axis across the palm
            return (s[0], s[1], s[0])
        if self.shape == "cluster":
            return (s[0], s[0] * s[1], s[0])
        return (s[0], s[1], s[2])

    @property
    def length_mm(self) -> float:
        """Largest extent: how long the object is."""
        return max(self.extent_mm)


def _where(entry: Mapping[str, Any], index: int) -> str:
    ident = entry.get("id", "?")
    name = entry.get("name")
    return f"object #{index + 1} (id {ident}{', ' + repr(name) if name else ''})"


def _number(entry: Mapping[str, Any], key: str, where: str, lo: float, hi: float, lo_open: bool) -> float:
    v = entry[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ObjectSpecError(f"{where}: field {key!r} must be a finite number, got {v!r}")
    if (v <= lo if lo_open else v < lo) or v > hi:
        bound = f"{'>' if lo_open else '>='} {lo} and <= {hi}"
        raise ObjectSpecError(f"{where}: field {key!r} must be {bound}, got {v!r}")
    return float(v)


def spec_from_mapping(entry: Mapping[str, Any], index: int = 0) -> ObjectSpec:
    """Validate one [[object]] table."""
    where = _where(entry, index)
    for key in _FIELDS:
        if key not in entry:
            raise ObjectSpecError(f"{where}: missing field {key!r}")
    unknown = sorted(set(entry) - set(_FIELDS))
    if unknown:
        raise ObjectSpecError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))}")
    oid = entry["id"]
    if isinstance(oid, bool) or not isinstance(oid, int) or oid < 1:
        raise ObjectSpecError(f"{where}: field 'id' must be a positive integer, got {oid!r}")
    name = entry["name"]
    if not isinstance(name, str) or not name.strip():
        raise ObjectSpecError(f"{where}: field 'name' must be a non-empty string, got {name!r}")
    cat = entry["category"]
    if cat not in CATEGORIES:
        raise ObjectSpecError(f"{where}: field 'category' must be one of {', '.join(CATEGORIES)}, got {cat!r}")
    shape = entry["shape"]
    if shape not in SHAPES:
        raise ObjectSpecError(f"{where}: field 'shape' must be one of {', '.join(SHAPES)}, got {shape!r}")
    n, meaning = SHAPES[shape]
    size = entry["size"]
    if not isinstance(size, list) or len(size) != n:
        raise ObjectSpecError(f"{where}: field 'size' for a {shape} must be {n} numbers {meaning}, got {size!r}")
    for v in size:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not 1 <= v <= 400:
            raise ObjectSpecError(f"{where}: field 'size' values must be numbers in 1..400 mm, got {size!r}")
    if shape == "cluster" and (size[1] != int(size[1]) or not 2 <= size[1] <= 6):
        raise ObjectSpecError(f"{where}: field 'size' of a cluster needs a whole count 2..6, got {size[1]!r}")
    return ObjectSpec(
        id=oid,
        name=name.strip(),
        category=cat,
        shape=shape,
        size=tuple(float(v) for v in size),
        mass_g=_number(entry, "mass_g", where, 0.0, 5000.0, lo_open=True),
        stiffness_n_per_mm=_number(entry, "stiffness_n_per_mm", where, 0.0, 1e5, lo_open=True),
        friction=_number(entry, "friction", where, 0.0, 3.0, lo_open=True),
    )


def parse_objects(doc: Mapping[str, Any]) -> list[ObjectSpec]:
    """Validate a parsed objects document ({"object": [...]}) and return the specs sorted by id."""
    entries = doc.get("object")
    if not isinstance(entries, list) or not entries:
        raise ObjectSpecError("object file: needs one or more [[object]] tables")
    specs = [spec_from_mapping(e, i) for i, e in enumerate(entries)]
    seen_id: dict[int, str] = {}
    seen_name: dict[str, int] = {}
    for s in specs:
        if s.id in seen_id:
            raise ObjectSpecError(f"object id {s.id} ({s.name!r}): field 'id' duplicates {seen_id[s.id]!r}")
        if s.name.lower() in seen_name:
            other = seen_name[s.name.lower()]
            raise ObjectSpecError(f"object id {s.id}: field 'name' {s.name!r} duplicates id {other}")
        seen_id[s.id] = s.name
        seen_name[s.name.lower()] = s.id
    return sorted(specs, key=lambda s: s.id)


def load_objects(path: str | Path | None = None) -> list[ObjectSpec]:
    """Read and validate the object file (default: the packaged gentlegrasp/data/objects.toml)."""
    p = Path(path) if path is not None else DEFAULT_PATH
    try:
        with p.open("rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ObjectSpecError(f"object file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ObjectSpecError(f"object file {p}: not valid TOML: {e}") from None
    try:
        return parse_objects(doc)
    except ObjectSpecError as e:
        raise ObjectSpecError(f"{p.name}: {e}") from None


def object_by_id(object_id: int, specs: list[ObjectSpec] | None = None) -> ObjectSpec:
    """The object with this id (from the default file unless specs are given)."""
    for s in specs if specs is not None else load_objects():
        if s.id == object_id:
            return s
    raise KeyError(f"no object with id {object_id}")
