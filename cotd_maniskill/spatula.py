"""`panda_spatula`: ManiSkill's Panda-with-a-stick plus a flat blade at the tip, for pushing.

A round stick pushes a small block off to one side; VIMA-Bench sweeps with a spatula, so the
blade (6 cm wide, 1 cm thick, 2.5 cm tall) is added at the stick's end. The TCP is the middle
of the blade's lower edge and the blade is wide along the TCP's y axis. The URDF/SRDF pair is
derived from ManiSkill's own panda_stick files into the cache folder.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

from mani_skill import PACKAGE_ASSET_DIR
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.panda.panda_stick import PandaStick

BLADE_SIZE = (0.01, 0.06, 0.025)  # thickness (x), width (y), height (z), metres
STICK_URDF = Path(PACKAGE_ASSET_DIR) / "robots/panda/panda_stick.urdf"
_STICK_BLOCK = re.compile(
    r'\s*<visual>\s*<origin xyz="0 0 0\.1" rpy="0 0 0"/>.*?</collision>', re.S
)


def _blade_xml() -> str:
    x, y, z = BLADE_SIZE
    geom = f'<origin xyz="0 0 {0.15 - z / 2:.4f}" rpy="0 0 0"/><geometry><box size="{x} {y} {z}"/></geometry>'
    rod = '<origin xyz="0 0 0.1" rpy="0 0 0"/><geometry><cylinder radius="0.008" length="0.1"/></geometry>'
    return (
        f"\n    <visual>{rod}</visual>\n    <collision>{rod}</collision>"
        f"\n    <visual>{geom}</visual>\n    <collision>{geom}</collision>"
    )


def spatula_urdf_path() -> str:
    text = STICK_URDF.read_text()
    text, n = _STICK_BLOCK.subn(_blade_xml(), text, count=1)
    if n != 1:
        raise RuntimeError(f"unexpected layout of {STICK_URDF}: cannot find the stick to extend")
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    folder = Path(os.environ.get("COTD_CACHE", Path.home() / ".cache" / "cotd_maniskill")) / "robots"
    folder.mkdir(parents=True, exist_ok=True)
    # mplib resolves mesh paths relative to the URDF: link ManiSkill's mesh folder beside it.
    meshes = folder / "franka_description"
    if not meshes.exists():
        tmp_link = folder / f"franka_description.tmp{os.getpid()}"
        tmp_link.symlink_to(STICK_URDF.parent / "franka_description", target_is_directory=True)
        os.replace(tmp_link, meshes)
    urdf = folder / f"panda_spatula_{digest}.urdf"
    if not urdf.exists():  # the SRDF first: a reader that sees the URDF finds both
        for path, content in ((urdf.with_suffix(".srdf"), STICK_URDF.with_suffix(".srdf").read_text()),
                              (urdf, text)):
            tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
            tmp.write_text(content)
            os.replace(tmp, path)
    return str(urdf)


@register_agent()
class PandaSpatula(PandaStick):
    uid = "panda_spatula"
    urdf_path = spatula_urdf_path()
