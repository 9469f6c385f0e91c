"""The desk of the chain pack: one fixed articulation at the far side of the workspace, built
procedurally, with four moving parts and two indicator lights.

Top view (x away from the robot, +y to its left; metres, world frame):

- **shelf and drawer** (y 0.05 .. 0.29): a slab at z 0.07 .. 0.08 on two side walls, the shelf
  (things can be put on it); under it a tray on a prismatic joint along -x (`drawer`, 0 closed,
  `DRAWER_TRAVEL` open), with a knob in front of it. Closed, the tray lies under the shelf;
  open, it stands in front of it and objects can be put in it.
- **sliding door** (y -0.29 .. -0.05): a panel on a cabinet top, on a prismatic joint along +y
  (`door`, 0 right, `DOOR_TRAVEL` left), with a knob on top.
- **button** (x 0.078, y -0.012): a cap on a prismatic joint along -z held up by a spring drive
  (`button`, 0 up, `BUTTON_TRAVEL` fully pressed); pressing it past `BUTTON_PRESSED` toggles
  the LED beside it (its colour shows the state).
- **switch** (x 0, y -0.03 .. 0.03): a knob sliding along +y on a rail (`switch`, 0 off, `SWITCH_TRAVEL` on);
  the light at the rail's far end is on while the knob is past the middle.

Every joint has friction and damping, so a part stays where the robot leaves it (the button's
spring brings it back up). `Desk.handles()` says where each knob or cap is and how it moves:
what the primitive executor grasps and slides, or presses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sapien
import sapien.physx as physx
from transforms3d.euler import euler2quat

#: Joint travels (metres).
DRAWER_TRAVEL = 0.10
DOOR_TRAVEL = 0.12
BUTTON_TRAVEL = 0.012
SWITCH_TRAVEL = 0.06
#: The button counts as pressed past this depth (the LED toggles on the press).
BUTTON_PRESSED = 0.008

SHELF = dict(x=(0.0, 0.10), y=(0.05, 0.29), z=(0.07, 0.08))
DRAWER_CENTRE = np.array([0.05, 0.17])  # tray centre when closed
TRAY_HALF = np.array([0.045, 0.105])  # tray floor half extents
TRAY_FLOOR_Z = 0.01
CABINET = dict(x=(0.0, 0.10), y=(-0.29, -0.05), z=(0.0, 0.07))
DOOR_HALF = np.array([0.05, 0.055, 0.005])
DOOR_RIGHT_Y = -0.29 + DOOR_HALF[1] + 0.005  # door centre at q = 0
BUTTON_XY = np.array([0.078, -0.012])
LED_XY = np.array([0.078, 0.03])
SWITCH_XY = np.array([-0.002, -0.03])  # knob at q = 0 (off)
LIGHT_XY = np.array([-0.002, 0.042])

LED_COLOURS = {False: (0.25, 0.25, 0.25), True: (0.1, 0.95, 0.2)}
LIGHT_COLOURS = {False: (0.3, 0.3, 0.3), True: (1.0, 0.85, 0.1)}
#: The movable blocks' names (their prompt placeholders) and the container's.
BLOCKS = ("block_a", "block_b", "block_c")
BOWL = "bowl"


@dataclass(frozen=True)
class Handle:
    """A part the robot moves: grasp `xy` at height `grasp_z` with the fingers closing along
    `closing_yaw` and slide along `axis` (xy unit vector) between `q` in [0, travel], or (kind
    "press") push straight down `depth` below `grasp_z` and let go."""

    joint: str
    kind: str  # "slide" | "press"
    xy: np.ndarray
    grasp_z: float
    axis: np.ndarray
    q: float
    travel: float
    closing_yaw: float
    half_size: float  # the knob's half width on the table (what counts as "at the knob")


def _box(builder, centre, half, colour, collision=True, material=None):
    pose = sapien.Pose(p=list(map(float, centre)))
    builder.add_box_visual(pose=pose, half_size=list(map(float, half)),
                           material=sapien.render.RenderMaterial(base_color=[*colour, 1.0], roughness=0.8))
    if collision:
        builder.add_box_collision(pose=pose, half_size=list(map(float, half)), material=material)


class Desk:
    """The built desk: its articulation, joint readings and indicator lights."""

    def __init__(self, scene, colours: dict[str, tuple[float, float, float]], name: str = "desk"):
        self.scene = scene
        self.colours = dict(colours)
        self.articulation = self._build(name)
        self.joints = {j.name: j for j in self.articulation.active_joints}
        self.links = {link.name: link for link in self.articulation.links}
        self.indicators = build_indicators(scene, f"{name}_indicator")
        self.led_state = False
        self._shown: tuple[bool, bool] | None = None  # the (LED, light) states the colours show

    # ------------------------------------------------------------------ building
    def _build(self, name: str):
        c = self.colours
        friction = physx.PhysxMaterial(1.0, 0.9, 0.0)
        ab = self.scene.create_articulation_builder()
        ab.initial_pose = sapien.Pose()  # the desk's frame is the world's
        root = ab.create_link_builder(parent=None)
        root.set_name("desk_body")
        (x0, x1), (y0, y1), (z0, z1) = SHELF["x"], SHELF["y"], SHELF["z"]
        _box(root, [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2], [(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2],
             c["furniture"], material=friction)
        for wy in (y0 + 0.004, y1 - 0.004):
            _box(root, [(x0 + x1) / 2, wy, z0 / 2], [(x1 - x0) / 2, 0.004, z0 / 2], c["furniture"])
        (cx0, cx1), (cy0, cy1), (_, cz1) = CABINET["x"], CABINET["y"], CABINET["z"]
        _box(root, [(cx0 + cx1) / 2, (cy0 + cy1) / 2, cz1 / 2], [(cx1 - cx0) / 2, (cy1 - cy0) / 2, cz1 / 2],
             c["furniture"])
        # the button's and the switch's bases, the LED and the light (visual discs on the bases)
        _box(root, [*BUTTON_XY, 0.01], [0.022, 0.022, 0.01], c["furniture"])
        _box(root, [*LED_XY, 0.004], [0.012, 0.012, 0.004], c["furniture"])
        _box(root, [(SWITCH_XY[0]), (SWITCH_XY[1] + LIGHT_XY[1]) / 2 - 0.005, 0.003],
             [0.016, 0.05, 0.003], c["furniture"])

        def prismatic(link, axis_yaw_pitch, origin, travel, damping, friction_coef):
            yaw, pitch = axis_yaw_pitch
            q = euler2quat(0, pitch, yaw)
            link.set_joint_properties("prismatic", limits=[[0.0, travel]],
                                      pose_in_parent=sapien.Pose(p=list(map(float, origin)), q=q),
                                      pose_in_child=sapien.Pose(q=q), friction=friction_coef, damping=damping)

        # drawer: the tray in its own frame at the closed centre; opens along -x
        drawer = ab.create_link_builder(root)
        drawer.set_name("drawer")
        drawer.set_joint_name("drawer")
        hx, hy = TRAY_HALF
        _box(drawer, [0, 0, TRAY_FLOOR_Z / 2], [hx, hy, TRAY_FLOOR_Z / 2], c["drawer"], material=friction)
        for sx in (-1, 1):
            _box(drawer, [sx * (hx - 0.003), 0, 0.03], [0.003, hy, 0.02], c["drawer"])
        for sy in (-1, 1):
            _box(drawer, [0, sy * (hy - 0.003), 0.03], [hx, 0.003, 0.02], c["drawer"])
        _box(drawer, [-hx - 0.018, 0, 0.035], [0.012, 0.012, 0.02], c["handle"], material=friction)
        _box(drawer, [-hx - 0.005, 0, 0.03], [0.006, 0.006, 0.006], c["handle"])  # the knob's stem
        prismatic(drawer, (np.pi, 0.0), [*DRAWER_CENTRE, 0.0], DRAWER_TRAVEL, 10.0, 0.3)

        # door: a panel on the cabinet top, slides along +y (left)
        door = ab.create_link_builder(root)
        door.set_name("door")
        door.set_joint_name("door")
        _box(door, [0, 0, DOOR_HALF[2]], DOOR_HALF, c["door"])
        _box(door, [0, 0, 2 * DOOR_HALF[2] + 0.015], [0.012, 0.012, 0.015], c["handle"], material=friction)
        prismatic(door, (np.pi / 2, 0.0), [(cx0 + cx1) / 2, DOOR_RIGHT_Y, cz1 + 0.001], DOOR_TRAVEL, 10.0, 0.3)

        # button: a cap pressed down along -z, held up by a spring drive (set after building)
        button = ab.create_link_builder(root)
        button.set_name("button")
        button.set_joint_name("button")
        _box(button, [0, 0, 0.0075], [0.015, 0.015, 0.0075], c["button"], material=friction)
        prismatic(button, (0.0, np.pi / 2), [*BUTTON_XY, 0.02 + BUTTON_TRAVEL], BUTTON_TRAVEL, 1.0, 0.0)

        # switch: a knob sliding along +y on its rail
        switch = ab.create_link_builder(root)
        switch.set_name("switch")
        switch.set_joint_name("switch")
        _box(switch, [0, 0, 0.016], [0.011, 0.011, 0.016], c["handle"], material=friction)
        prismatic(switch, (np.pi / 2, 0.0), [*SWITCH_XY, 0.006], SWITCH_TRAVEL, 5.0, 0.3)

        art = ab.build(name, fix_root_link=True)
        button_joint = next(j for j in art.active_joints if j.name == "button")
        button_joint.set_drive_properties(stiffness=300.0, damping=10.0)
        button_joint.set_drive_target(0.0)
        return art

    # ------------------------------------------------------------------ state
    def qpos(self) -> dict[str, float]:
        q = self.articulation.get_qpos()[0].cpu().numpy()
        return {j.name: float(q[i]) for i, j in enumerate(self.articulation.active_joints)}

    def set_qpos(self, values: dict[str, float]):
        import torch

        q = self.articulation.get_qpos().clone()
        for i, j in enumerate(self.articulation.active_joints):
            if j.name in values:
                q[0, i] = float(values[j.name])
        self.articulation.set_qpos(q)
        self.articulation.set_qvel(torch.zeros_like(q))

    def light_on(self, qpos: dict[str, float] | None = None) -> bool:
        q = self.qpos() if qpos is None else qpos
        return q["switch"] > SWITCH_TRAVEL / 2

    def update_indicators(self, qpos: dict[str, float]):
        """Show the LED's and the light's states in their colours (after every step; only a
        change is drawn)."""
        shown = (self.led_state, self.light_on(qpos))
        if shown == self._shown:
            return
        self._shown = shown
        for key, rgb in (("led", LED_COLOURS[shown[0]]), ("light", LIGHT_COLOURS[shown[1]])):
            for entity in self.indicators[key]._objs:
                body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
                for shape in body.render_shapes:
                    shape.material.set_base_color([*rgb, 1.0])

    # ------------------------------------------------------------------ what the robot moves
    def handles(self) -> list[Handle]:
        q = self.qpos()
        drawer_knob = DRAWER_CENTRE + np.array([-TRAY_HALF[0] - 0.018 - q["drawer"], 0.0])
        door_knob = np.array([(CABINET["x"][0] + CABINET["x"][1]) / 2, DOOR_RIGHT_Y + q["door"]])
        switch_knob = SWITCH_XY + np.array([0.0, q["switch"]])
        return [
            Handle("drawer", "slide", drawer_knob, 0.04, np.array([-1.0, 0.0]), q["drawer"], DRAWER_TRAVEL,
                   np.pi / 2, 0.012),
            Handle("door", "slide", door_knob, CABINET["z"][1] + 0.02, np.array([0.0, 1.0]), q["door"], DOOR_TRAVEL,
                   0.0, 0.012),
            Handle("button", "press", BUTTON_XY.copy(), 0.02 + BUTTON_TRAVEL + 0.015, np.array([0.0, 0.0]),
                   q["button"], BUTTON_TRAVEL, 0.0, 0.015),
            Handle("switch", "slide", switch_knob, 0.022, np.array([0.0, 1.0]), q["switch"], SWITCH_TRAVEL,
                   0.0, 0.011),
        ]


def build_indicators(scene, name: str):
    """The LED and the light: kinematic visual-only discs whose material colour is the state."""
    out = {}
    for key, xy, z in (("led", LED_XY, 0.0085), ("light", LIGHT_XY, 0.0075)):
        builder = scene.create_actor_builder()
        builder.add_cylinder_visual(radius=0.009, half_length=0.001, pose=sapien.Pose(q=euler2quat(0, np.pi / 2, 0)),
                                    material=sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.3, 1.0]))
        builder.initial_pose = sapien.Pose(p=[*map(float, xy), z])
        out[key] = builder.build_kinematic(name=f"{name}_{key}")
    return out
