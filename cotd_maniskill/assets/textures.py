"""Texture library: plain colours and procedural patterns.

Every texture is an image generated with numpy (deterministic: no global RNG, a fixed seed where
noise is used) and rendered through a real ``sapien.render.RenderTexture2D`` bound as the
material's ``base_color_texture`` -- plain colours too, so every object is drawn the same way.

One image is one *tile* covering :data:`TEXTURE_TILE_M` metres of surface (see
``shapes.py``: UVs are metric planar projections divided by the tile size). Patterns are made
periodic over the tile where the pattern allows it (stripes, checkerboard, dots, noise...), so that
large objects (containers) that repeat the tile show no seams. Centred patterns (swirl, rings) are
centred on the object's origin, which is where the UV projection puts the tile centre.

Patterns are coarse on purpose (2-4 features per tile): at VIMA's camera resolution a 5 cm object
covers ~13x13 pixels, and a finer pattern would average to a single colour.

Public API: :data:`COLORS`, :data:`PATTERNS`, :data:`TEXTURE_NAMES`, :func:`check_texture`,
:func:`texture_image`, :func:`texture_mean_color`, :func:`render_material`.
"""

from __future__ import annotations

import colorsys
from typing import Callable

import numpy as np

__all__ = [
    "COLORS",
    "PATTERNS",
    "TEXTURE_NAMES",
    "TEXTURE_TILE_M",
    "check_texture",
    "is_pattern",
    "texture_image",
    "texture_mean_color",
    "render_material",
]

#: Size of one texture tile on an object's surface, in metres (one pickable object ~ one tile).
TEXTURE_TILE_M = 0.05

#: Plain colours, name -> linear-ish RGB in [0, 1] (VIMA-Bench's palette where it has one).
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (255 / 255, 87 / 255, 89 / 255),
    "green": (89 / 255, 169 / 255, 79 / 255),
    "blue": (78 / 255, 121 / 255, 167 / 255),
    "yellow": (237 / 255, 201 / 255, 72 / 255),
    "purple": (176 / 255, 122 / 255, 161 / 255),
    "orange": (242 / 255, 142 / 255, 43 / 255),
    "cyan": (118 / 255, 183 / 255, 178 / 255),
    "pink": (255 / 255, 157 / 255, 167 / 255),
    "olive": (128 / 255, 128 / 255, 0 / 255),
    "brown": (140 / 255, 86 / 255, 55 / 255),
    "gray": (128 / 255, 128 / 255, 128 / 255),
}


def _c(name: str) -> np.ndarray:
    return np.asarray(COLORS[name], dtype=np.float64)


_DARK = np.array([0.12, 0.12, 0.14])
_LIGHT = np.array([0.95, 0.95, 0.92])


# --------------------------------------------------------------------------------------------- #
# pattern generators: f(size) -> float image (H, W, 3) in [0, 1]
# --------------------------------------------------------------------------------------------- #
def _uv(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates in [0, 1): u along columns, v along rows."""
    t = (np.arange(size, dtype=np.float64) + 0.5) / size
    v, u = np.meshgrid(t, t, indexing="ij")
    return u, v


def _two(mask: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Choose colour ``a`` where ``mask`` is true, else ``b`` (mask may be soft in [0, 1])."""
    m = np.asarray(mask, dtype=np.float64)[..., None]
    return m * a + (1.0 - m) * b


def _periodic_noise(size: int, seed: int, max_freq: int) -> np.ndarray:
    """Tileable band-limited noise in [0, 1] from random Fourier phases (fixed seed)."""
    rng = np.random.default_rng(seed)
    spec = np.zeros((size, size), dtype=np.complex128)
    for fy in range(-max_freq, max_freq + 1):
        for fx in range(-max_freq, max_freq + 1):
            if fx == 0 and fy == 0:
                continue
            amp = 1.0 / (fx * fx + fy * fy) ** 0.5
            spec[fy % size, fx % size] = amp * np.exp(1j * rng.uniform(0, 2 * np.pi))
    img = np.real(np.fft.ifft2(spec))
    img -= img.min()
    return img / max(img.max(), 1e-12)


def _stripes(size: int) -> np.ndarray:
    u, _ = _uv(size)
    return _two(np.floor(u * 4) % 2 == 0, _c("red"), _c("yellow"))


def _polka_dots(size: int) -> np.ndarray:
    u, v = _uv(size)
    cu, cv = (u * 2) % 1.0 - 0.5, (v * 2) % 1.0 - 0.5
    return _two(cu**2 + cv**2 < 0.3**2, _c("blue"), _c("pink"))


def _checkerboard(size: int) -> np.ndarray:
    u, v = _uv(size)
    return _two((np.floor(u * 4) + np.floor(v * 4)) % 2 == 0, _DARK, _LIGHT)


def _swirl(size: int) -> np.ndarray:
    u, v = _uv(size)
    x, y = u - 0.5, v - 0.5
    r = np.hypot(x, y)
    a = np.arctan2(y, x)
    return _two(np.sin(3 * a + 18 * r) > 0, _c("purple"), _c("yellow"))


def _chevron(size: int) -> np.ndarray:
    u, v = _uv(size)
    tri = np.abs((u * 2) % 1.0 - 0.5)  # triangle wave, 2 teeth per tile
    return _two(np.floor((v + tri) * 3) % 2 == 0, _c("green"), _c("orange"))


def _tartan(size: int) -> np.ndarray:
    u, v = _uv(size)
    img = np.broadcast_to(_c("red") * 0.85, (size, size, 3)).copy()
    band_u = (u * 2) % 1.0 < 0.3
    band_v = (v * 2) % 1.0 < 0.3
    img[band_u] = 0.5 * img[band_u] + 0.5 * _c("blue")
    img[band_v] = 0.5 * img[band_v] + 0.5 * _c("blue")
    thin = (np.abs((u * 2) % 1.0 - 0.65) < 0.04) | (np.abs((v * 2) % 1.0 - 0.65) < 0.04)
    img[thin] = _c("yellow")
    return img


def _diagonal_stripes(size: int) -> np.ndarray:
    u, v = _uv(size)
    return _two(np.floor((u + v) * 3) % 2 == 0, _c("cyan"), _DARK)


def _gradient(size: int) -> np.ndarray:
    u, _ = _uv(size)
    t = 1.0 - np.abs(2.0 * u - 1.0)  # triangle ramp 0 -> 1 -> 0 : tileable
    return _two(t, _c("blue"), _c("yellow"))


def _rings(size: int) -> np.ndarray:
    u, v = _uv(size)
    r = np.hypot(u - 0.5, v - 0.5)
    return _two(np.floor(r * 8) % 2 == 0, _c("orange"), _c("blue"))


def _granite(size: int) -> np.ndarray:
    n = _periodic_noise(size, seed=1234, max_freq=6)
    img = np.empty((size, size, 3))
    img[:] = np.array([0.78, 0.76, 0.74])
    img[n < 0.45] = np.array([0.45, 0.43, 0.42])
    img[n < 0.3] = np.array([0.15, 0.14, 0.15])
    return img


def _wave(size: int) -> np.ndarray:
    u, v = _uv(size)
    return _two(np.floor((v + 0.12 * np.sin(2 * np.pi * 2 * u)) * 4) % 2 == 0, _c("cyan"), _c("purple"))


def _bricks(size: int) -> np.ndarray:
    u, v = _uv(size)
    rows = 4
    row = np.floor(v * rows)
    bu = (u * 2 + 0.5 * (row % 2)) % 1.0
    bv = (v * rows) % 1.0
    mortar = (bu < 0.08) | (bv < 0.16)
    return _two(mortar, np.array([0.85, 0.83, 0.8]), np.array([0.62, 0.22, 0.15]))


def _tiles(size: int) -> np.ndarray:
    u, v = _uv(size)
    gu, gv = (u * 3) % 1.0, (v * 3) % 1.0
    grout = (gu < 0.1) | (gv < 0.1)
    return _two(grout, _c("gray") * 0.6, _c("cyan") * 0.5 + _LIGHT * 0.5)


def _rainbow(size: int) -> np.ndarray:
    u, v = _uv(size)
    hue = ((u + v) / 2.0 * 2.0) % 1.0  # two hue cycles along the diagonal: tileable
    hue = np.floor(hue * 6) / 6.0  # 6 distinct bands: reads as a pattern even when small
    rgb = np.vectorize(lambda h: colorsys.hsv_to_rgb(h, 0.75, 0.95), otypes=[float, float, float])(hue)
    return np.stack(rgb, axis=-1)


def _tiger(size: int) -> np.ndarray:
    u, v = _uv(size)
    n = _periodic_noise(size, seed=77, max_freq=3)
    return _two(np.sin(2 * np.pi * (3 * u + 0.6 * n)) > 0.35, _DARK, _c("orange"))


#: Procedural patterns, name -> generator ``f(size) -> float RGB image``.
PATTERNS: dict[str, Callable[[int], np.ndarray]] = {
    "stripes": _stripes,
    "polka_dots": _polka_dots,
    "checkerboard": _checkerboard,
    "swirl": _swirl,
    "chevron": _chevron,
    "tartan": _tartan,
    "diagonal_stripes": _diagonal_stripes,
    "gradient": _gradient,
    "rings": _rings,
    "granite": _granite,
    "wave": _wave,
    "bricks": _bricks,
    "tiles": _tiles,
    "rainbow": _rainbow,
    "tiger": _tiger,
}

assert not set(COLORS) & set(PATTERNS), "colour and pattern names must be distinct"

#: Every texture name (plain colours and patterns), sorted.
TEXTURE_NAMES: list[str] = sorted([*COLORS, *PATTERNS])


def check_texture(name: str) -> str:
    """Return ``name`` if it is a known texture, else raise ``ValueError`` listing the valid ones."""
    if not isinstance(name, str) or (name not in COLORS and name not in PATTERNS):
        raise ValueError(f"unknown texture {name!r}; valid textures: {', '.join(TEXTURE_NAMES)}")
    return name


def is_pattern(name: str) -> bool:
    """True for a procedural pattern, False for a plain colour."""
    return check_texture(name) in PATTERNS


_IMAGE_CACHE: dict[tuple[str, int], np.ndarray] = {}


def texture_image(name: str, size: int = 64) -> np.ndarray:
    """The texture's tile as an ``(size, size, 3)`` uint8 RGB image (row 0 = v near 0)."""
    check_texture(name)
    if not isinstance(size, (int, np.integer)) or size < 2:
        raise ValueError(f"size must be an int >= 2, got {size!r}")
    key = (name, int(size))
    if key not in _IMAGE_CACHE:
        if name in COLORS:
            img = np.broadcast_to(_c(name), (size, size, 3))
        else:
            img = PATTERNS[name](int(size))
        img = np.clip(np.round(np.asarray(img) * 255.0), 0, 255).astype(np.uint8)
        img.setflags(write=False)
        _IMAGE_CACHE[key] = img
    return _IMAGE_CACHE[key].copy()


def texture_mean_color(name: str) -> tuple[float, float, float]:
    """Mean RGB of the texture in [0, 1] (useful for naming / nearest-colour lookups)."""
    img = texture_image(name, 64).reshape(-1, 3).astype(np.float64) / 255.0
    return tuple(float(c) for c in img.mean(axis=0))


# --------------------------------------------------------------------------------------------- #
# render materials
# --------------------------------------------------------------------------------------------- #
#: Texture resolution used for render materials (patterns); plain colours use a small image.
RENDER_TEXTURE_SIZE = 64
_MATERIAL_CACHE: dict[str, object] = {}


def render_material(name: str):
    """A cached ``sapien.render.RenderMaterial`` whose ``base_color_texture`` is this texture.

    The texture is an RGBA8 ``RenderTexture2D`` built from :func:`texture_image` with sRGB decoding
    (like SAPIEN's own file-loaded colour textures), linear filtering and repeat addressing (tiles
    are periodic). Base colour is white so the texture alone sets the colour; the surface is matte
    (roughness 0.9, no metal, little specular) so lavapipe's rasteriser shows the pattern evenly.

    Needs a SAPIEN render device (call it only when the scene can render).
    """
    check_texture(name)
    mat = _MATERIAL_CACHE.get(name)
    if mat is None:
        import sapien

        size = RENDER_TEXTURE_SIZE if name in PATTERNS else 4
        rgb = texture_image(name, size)
        rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
        levels = int(np.log2(size)) + 1 if name in PATTERNS else 1
        tex = sapien.render.RenderTexture2D(
            np.ascontiguousarray(rgba),
            "R8G8B8A8Unorm",
            mipmap_levels=levels,
            filter_mode="linear",
            address_mode="repeat",
            srgb=True,
        )
        mat = sapien.render.RenderMaterial(
            base_color=[1.0, 1.0, 1.0, 1.0], specular=0.1, roughness=0.9, metallic=0.0
        )
        mat.base_color_texture = tex
        _MATERIAL_CACHE[name] = mat
    return mat
