"""A clear message instead of a SAPIEN stack trace when no Vulkan driver works."""

from __future__ import annotations

import functools

INSTALL_HINT = (
    "SAPIEN could not find a working Vulkan driver, so nothing can be rendered.\n"
    "On a CPU-only Debian bookworm machine install Mesa's lavapipe >= 24.3 from backports:\n"
    "    echo 'deb http://deb.debian.org/debian bookworm-backports main' "
    "> /etc/apt/sources.list.d/bookworm-backports.list\n"
    "    apt-get update && apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1\n"
    "(`make setup` does this.) Mesa 22.x from plain bookworm is refused by SAPIEN. On a GPU\n"
    "machine install the vendor's Vulkan driver; to force lavapipe there, set\n"
    "VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json."
)


class VulkanUnavailableError(RuntimeError):
    pass


@functools.lru_cache(maxsize=1)
def ensure_vulkan() -> None:
    """Raise `VulkanUnavailableError` with install instructions if SAPIEN cannot render."""
    import sapien

    try:
        sapien.render.RenderSystem()
    except RuntimeError as err:
        raise VulkanUnavailableError(f"{INSTALL_HINT}\n(SAPIEN said: {err})") from None
