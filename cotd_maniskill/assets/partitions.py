"""Level partitions: which shapes and textures each generalization level may use.

The partitions are data, in ``partitions/<level>.json`` beside this file; this module loads and
validates them. Schema (every key required, no others)::

    {
      "level": "L2",                      # must equal the file's level
      "name": "object generalization",    # short human-readable name
      "description": "...",
      "dragged_shapes":   [pickable shape names],   # objects that are picked / moved
      "dragged_textures": [texture names],          # textures those objects may have
      "base_shapes":      [container shape names],  # bases / containers
      "base_textures":    [texture names]           # textures bases may have
    }

Roles: ``"dragged"`` covers everything the robot moves (pickables, and the sweep task's
``small_block`` targets and distractors); ``"base"`` covers what objects are moved onto or into
(containers, and the sweep task's ``three_sided_rectangle`` goal region and ``constraint_line``).

Levels (the method's definitions, after VIMA-Bench's splits):

* ``train`` -- the training split. Textures are split in two disjoint halves, one for dragged
  objects and one for bases, as VIMA-Bench's tasks do by default.
* ``L1`` placement generalization -- same attributes as train; new placements (seeds).
* ``L2`` object generalization -- the same shapes and textures, but the dragged and base texture
  sets are swapped (VIMA's combinatorial split): every (role, texture) pair used at L2 is unseen in
  training, while every texture and shape was seen.
* ``L3`` novel task -- same attributes as train; the novelty is in the prompt.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from .shapes import check_shape
from .textures import check_texture

__all__ = ["LEVELS", "ROLES", "Partition", "check_level", "load_partition", "partition_path"]

#: Valid level names, in order.
LEVELS: tuple[str, ...] = ("train", "L1", "L2", "L3")
#: Object roles a partition assigns shapes and textures to.
ROLES: tuple[str, ...] = ("dragged", "base")

_DIR = Path(__file__).resolve().parent / "partitions"
_KEYS = ("level", "name", "description", "dragged_shapes", "dragged_textures", "base_shapes",
         "base_textures")


@dataclass(frozen=True)
class Partition:
    """Shapes and textures allowed at one level (tuples, in file order)."""

    level: str
    name: str
    description: str
    dragged_shapes: tuple[str, ...]
    dragged_textures: tuple[str, ...]
    base_shapes: tuple[str, ...]
    base_textures: tuple[str, ...]

    def shapes(self, role: str) -> tuple[str, ...]:
        """Shapes allowed for ``role`` ("dragged" or "base")."""
        return getattr(self, f"{_check_role(role)}_shapes")

    def textures(self, role: str) -> tuple[str, ...]:
        """Textures allowed for ``role`` ("dragged" or "base")."""
        return getattr(self, f"{_check_role(role)}_textures")

    def role_texture_pairs(self) -> frozenset[tuple[str, str]]:
        """Every (role, texture) combination this level allows."""
        return frozenset((r, t) for r in ROLES for t in self.textures(r))

    def role_shape_texture_triples(self) -> frozenset[tuple[str, str, str]]:
        """Every (role, shape, texture) combination this level allows."""
        return frozenset((r, s, t) for r in ROLES for s in self.shapes(r) for t in self.textures(r))

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def _check_role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; valid roles: {', '.join(ROLES)}")
    return role


def check_level(level: str) -> str:
    """Return ``level`` if valid, else ``ValueError`` listing the valid levels."""
    if not isinstance(level, str) or level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; valid levels: {', '.join(LEVELS)}")
    return level


def partition_path(level: str) -> Path:
    """Path of the JSON file of ``level``."""
    return _DIR / f"{check_level(level)}.json"


def _names(data: dict, key: str, path: Path) -> tuple[str, ...]:
    vals = data[key]
    if not isinstance(vals, list) or not vals or not all(isinstance(v, str) for v in vals):
        raise ValueError(f"{path}: {key!r} must be a non-empty list of names")
    if len(set(vals)) != len(vals):
        raise ValueError(f"{path}: {key!r} has duplicate names")
    return tuple(vals)


@lru_cache(maxsize=None)
def load_partition(level: str) -> Partition:
    """Load and validate the partition of ``level`` (one of :data:`LEVELS`).

    Raises ``ValueError`` for an unknown level, a malformed file, or a name that is not in the
    shape / texture libraries (dragged shapes must be pickable, base shapes containers).
    """
    path = partition_path(level)
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or set(data) != set(_KEYS):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{path}: keys must be exactly {list(_KEYS)}, got {got}")
    if data["level"] != level:
        raise ValueError(f"{path}: 'level' is {data['level']!r}, expected {level!r}")
    fields = {k: _names(data, k, path) for k in _KEYS[3:]}
    try:
        for s in fields["dragged_shapes"]:
            check_shape(s, "pickable")
        for s in fields["base_shapes"]:
            check_shape(s, "container")
        for t in fields["dragged_textures"] + fields["base_textures"]:
            check_texture(t)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return Partition(level=level, name=str(data["name"]), description=str(data["description"]),
                     **fields)
