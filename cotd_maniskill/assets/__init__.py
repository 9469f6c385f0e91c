"""Object library, texture library and level partitions.

* :mod:`.textures` -- plain colours and procedural patterns rendered as real textures;
* :mod:`.shapes` -- pickable shapes, containers and sweep assets as unions of convex parts,
  built into ManiSkill scenes with :func:`build_object`;
* :mod:`.partitions` -- which shapes and textures each level (train, L1, L2, L3) may use.
"""

from .partitions import LEVELS, ROLES, Partition, check_level, load_partition
from .shapes import (
    ALL_SHAPES,
    CATEGORIES,
    CONTAINERS,
    GRIPPER_MAX_OPENING,
    SHAPES,
    SWEEP_ASSETS,
    ShapeSpec,
    all_shape_names,
    build_object,
    check_shape,
    get_shape,
    mesh_files,
    shape_names,
)
from .textures import (
    COLORS,
    PATTERNS,
    TEXTURE_NAMES,
    TEXTURE_TILE_M,
    check_texture,
    is_pattern,
    render_material,
    texture_image,
    texture_mean_color,
)

__all__ = [
    "ALL_SHAPES",
    "CATEGORIES",
    "COLORS",
    "CONTAINERS",
    "GRIPPER_MAX_OPENING",
    "LEVELS",
    "PATTERNS",
    "Partition",
    "ROLES",
    "SHAPES",
    "SWEEP_ASSETS",
    "ShapeSpec",
    "TEXTURE_NAMES",
    "TEXTURE_TILE_M",
    "all_shape_names",
    "build_object",
    "check_level",
    "check_shape",
    "check_texture",
    "get_shape",
    "is_pattern",
    "load_partition",
    "mesh_files",
    "render_material",
    "shape_names",
    "texture_image",
    "texture_mean_color",
]
