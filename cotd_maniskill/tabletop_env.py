"""The VIMA-style tabletop world: a Panda (or Panda with a stick) at a table, a rectangular
workspace in front of it, a `front` and a `top` camera, and objects from the asset library."""

from __future__ import annotations

import gc
import weakref
from dataclasses import dataclass
from typing import ClassVar, Sequence

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda, PandaStick
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Actor, Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig
from transforms3d.euler import euler2quat

from cotd_maniskill.asset_styles import DEFAULT_PROMPT_ASSETS, check_prompt_assets
from cotd_maniskill.assets.shapes import ALL_SHAPES, build_object, check_shape
from cotd_maniskill.assets.textures import check_texture
from cotd_maniskill.spatula import PandaSpatula
from cotd_maniskill.top_view import TOP_CAMERA_HEIGHT, top_camera_fov, top_metres_per_pixel  # noqa: F401
from cotd_maniskill.vulkan import ensure_vulkan
from cotd_maniskill.workspace import ROBOT_BASE_XY, WORKSPACE

# Arm rest poses with the hand well above the workspace, out of the cameras' way.
REST_QPOS = {
    "panda": np.array([0.0, -0.35, 0.0, -2.2, 0.0, 1.85, np.pi / 4, 0.04, 0.04]),
    "panda_stick": np.array([0.0, -0.35, 0.0, -2.2, 0.0, 1.85, np.pi / 4]),
    "panda_spatula": np.array([0.0, -0.35, 0.0, -2.2, 0.0, 1.85, np.pi / 4]),
}
VIEWS = ("front", "top")


@dataclass(frozen=True)
class ObjectSpec:
    """What to spawn: a library shape with a library texture."""

    shape: str
    texture: str
    name: str | None = None

    def __post_init__(self):
        check_shape(self.shape)
        check_texture(self.texture)


@dataclass(frozen=True)
class ObjectInfo:
    """What a segmentation id stands for."""

    name: str
    shape: str
    texture: str
    category: str


DEFAULT_OBJECTS = (
    ObjectSpec("block", "red"),
    ObjectSpec("ring", "blue"),
    ObjectSpec("star", "yellow"),
)


def as_object_spec(obj) -> ObjectSpec:
    if isinstance(obj, ObjectSpec):
        return obj
    if isinstance(obj, dict):
        return ObjectSpec(**obj)
    return ObjectSpec(*obj)


@register_env("CotdTabletop-v1", max_episode_steps=1000)
class TabletopEnv(BaseEnv):
    """
    **Task Description:**
    The bare VIMA-style world that every task pack builds on: objects lie in the workspace and
    nothing is asked of the robot. Useful to render scenes and to test primitives.

    **Randomizations:**
    - each object's xy is sampled uniformly in the workspace, without overlaps
    - each object's yaw is sampled uniformly in [-pi, pi)

    **Success Conditions:**
    - none (the episode never succeeds)

    **Subgoals:**
    - none
    """

    SUPPORTED_ROBOTS = ["panda", "panda_spatula", "panda_stick"]
    agent: Panda | PandaSpatula | PandaStick
    #: Attributes that hold the current scene's actors (each class names its own; they add up
    #: along the class hierarchy). They are dropped when the scene is cleared, so that nothing
    #: keeps the old scene alive (see `_clear`).
    SCENE_ATTRIBUTES: ClassVar[tuple[str, ...]] = ("table_scene", "workspace_mat", "scene_objects",
                                                   "segmentation_id_map")
    #: Whether a clear has frozen this process's objects since an env was last closed (see `_clear`).
    _frozen: ClassVar[bool] = False

    def __init__(
        self,
        *args,
        robot_uids: str = "panda",
        camera_size: int | tuple[int, int] = 128,
        hide_robot: bool = True,
        objects: Sequence = DEFAULT_OBJECTS,
        prompt_assets: str = DEFAULT_PROMPT_ASSETS,
        **kwargs,
    ):
        ensure_vulkan()
        self.prompt_assets = check_prompt_assets(prompt_assets)  # how prompt object assets are framed
        if robot_uids not in self.SUPPORTED_ROBOTS:
            raise ValueError(f"robot_uids must be one of {self.SUPPORTED_ROBOTS}, got {robot_uids!r}")
        height, width = (camera_size, camera_size) if isinstance(camera_size, int) else camera_size
        if height < 8 or width < 8:
            raise ValueError(f"camera_size must be at least 8 px, got {camera_size}")
        self.camera_hw = (int(height), int(width))
        self.hide_robot = hide_robot
        self.object_specs = [as_object_spec(o) for o in objects]
        self.workspace = WORKSPACE
        self.scene_objects: list[Actor] = []
        self.object_info: dict[str, ObjectInfo] = {}
        self.segmentation_map: dict[int, ObjectInfo] = {}
        # ManiSkill asks for a CUDA renderer by default and warns on every env of a CPU machine
        # when it falls back; on such a machine ask for the CPU renderer it would end up with.
        if "render_backend" not in kwargs and not torch.cuda.is_available():
            kwargs["render_backend"] = "cpu"
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sim_config(self):
        # With ManiSkill's 2 cm contact offset, PhysX reports spurious deep contacts (~5 cm)
        # between the Panda's box-shaped finger pads and the bowl's thin sloped wall hulls while
        # they are still ~3 cm apart, which fling the fingers open and drop the object off
        # target (6 of 20 blocks placed into a bowl). A 5 mm offset avoids that (0 of 20) and
        # halves the simulation time. (Turning PCM off avoids it too, but then grasped curved
        # shapes such as the heart turn in the fingers.)
        return SimConfig(scene_config=SceneConfig(contact_offset=0.005))

    # ------------------------------------------------------------------ cameras
    @property
    def _default_sensor_configs(self):
        h, w = self.camera_hw
        cx, cy = self.workspace.center
        # `top`: far above and narrow, so the view is close to orthographic; image up = +x.
        top_fov = top_camera_fov(h, w, self.workspace)
        top = sapien_utils.look_at(eye=[cx, cy, TOP_CAMERA_HEIGHT], target=[cx, cy, 0.0], up=[1, 0, 0])
        # `front`: oblique (~45 deg) from the far side of the table, looking back at the robot.
        front = sapien_utils.look_at(eye=[cx + 0.55, cy, 0.55], target=[cx, cy, 0.0])
        return [
            CameraConfig("front", front, width=w, height=h, fov=np.deg2rad(55), near=0.01, far=10),
            CameraConfig("top", top, width=w, height=h, fov=top_fov, near=0.5, far=5),
        ]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.45, 0.55, 0.6], target=[-0.1, 0.0, 0.05])
        return CameraConfig("render_camera", pose, width=384, height=384, fov=1.0, near=0.01, far=10)

    # ------------------------------------------------------------------ clearing
    @classmethod
    def scene_attributes(cls) -> tuple[str, ...]:
        """`SCENE_ATTRIBUTES` of this class and of every class it derives from."""
        names = [n for c in reversed(cls.__mro__) for n in vars(c).get("SCENE_ATTRIBUTES", ())]
        return tuple(dict.fromkeys(names))

    def _clear(self):
        """ManiSkill's clear (which drops the scene and runs a full garbage collection), made cheap.

        Tasks reconfigure at every reset, and that full collection walks every object of the
        process (torch, the policy, ...): it was 70 % of a reset. So once this env's old scene is
        gone, what is still alive is taken as long-lived: `gc.freeze()` moves it out of the
        collector's sight, and later clears walk only what was made since (the scenes among it).
        One freeze until an env is closed (`close` gives the frozen objects back), so the scene of
        another open env is frozen at most once in that time."""
        scene = weakref.ref(self.scene) if getattr(self, "scene", None) is not None else None
        for name in self.scene_attributes():
            self.__dict__.pop(name, None)
        super()._clear()
        if not TabletopEnv._frozen and (scene is None or scene() is None):
            gc.freeze()
            TabletopEnv._frozen = True

    def close(self):
        super().close()
        gc.unfreeze()
        TabletopEnv._frozen = False

    # ------------------------------------------------------------------ scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[*ROBOT_BASE_XY, 0.0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
        self.table_scene.build()
        self._build_workspace_mat()
        self.scene_objects = []
        self.object_info = {}
        self.segmentation_map = {}
        for i, spec in enumerate(self._object_specs_for_scene()):
            self.add_object(spec, name=spec.name or f"{spec.shape}_{i}")

    def _object_specs_for_scene(self) -> list[ObjectSpec]:
        """The objects to build at (re)configuration; tasks override this to sample them."""
        return list(self.object_specs)

    def add_object(self, spec: ObjectSpec, name: str, body_type: str | None = None) -> Actor:
        """Build one library object into the scene and register it in the segmentation map."""
        if name in self.object_info:
            raise ValueError(f"duplicate object name {name!r}")
        actor = build_object(self.scene, spec.shape, spec.texture, name, body_type=body_type)
        info = ObjectInfo(name, spec.shape, spec.texture, ALL_SHAPES[spec.shape].category)
        self.scene_objects.append(actor)
        self.object_info[name] = info
        self.segmentation_map[int(actor.per_scene_id[0])] = info
        return actor

    def _build_workspace_mat(self):
        """A thin dark mat marks the workspace, as in VIMA-Bench (visual only)."""
        builder = self.scene.create_actor_builder()
        half = [*(self.workspace.size / 2), 0.0005]
        builder.add_box_visual(
            half_size=half,
            material=sapien.render.RenderMaterial(base_color=[0.22, 0.22, 0.25, 1.0], roughness=0.9),
        )
        builder.initial_pose = sapien.Pose(p=[*self.workspace.center, 0.0005])
        self.workspace_mat = builder.build_static(name="workspace_mat")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            qpos = torch.as_tensor(REST_QPOS[self.robot_uids], dtype=torch.float32)
            self.agent.reset(qpos.repeat(len(env_idx), 1))
            self.agent.robot.set_pose(sapien.Pose(p=[*ROBOT_BASE_XY, 0.0]))
            self._initialize_objects(env_idx, options)

    def _initialize_objects(self, env_idx: torch.Tensor, options: dict):
        """Default layout: objects at random non-overlapping poses. Tasks override this."""
        rng = self._episode_rng
        placed: list[tuple[np.ndarray, float]] = []
        for actor in self.scene_objects:
            spec = ALL_SHAPES[self.object_info[actor.name].shape]
            radius = float(np.linalg.norm(spec.footprint))
            xy = sample_free_xy(rng, self.workspace, radius, placed)
            placed.append((xy, radius))
            self.set_object_pose(actor, xy, float(rng.uniform(-np.pi, np.pi)))

    def upright_pose(self, actor: Actor, xy, yaw: float, z: float | None = None) -> Pose:
        """The pose of an object standing upright at (x, y) with the given yaw, on the table
        unless z is given."""
        spec = ALL_SHAPES[self.object_info[actor.name].shape]
        z = spec.rest_z() if z is None else z
        return Pose.create_from_pq(p=[float(xy[0]), float(xy[1]), z], q=euler2quat(0, 0, yaw))

    def set_object_pose(self, actor: Actor, xy, yaw: float, z: float | None = None):
        """Place an object upright at (x, y) with the given yaw, at rest."""
        actor.set_pose(self.upright_pose(actor, xy, yaw, z))
        if not actor.px_body_type == "static":
            zeros = torch.zeros((1, 3), device=self.device)
            if actor.px_body_type == "dynamic":
                actor.set_linear_velocity(zeros)
                actor.set_angular_velocity(zeros)

    SUPPORTED_REWARD_MODES = ("sparse", "none")

    def evaluate(self):
        return {"success": torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)}

    def _get_obs_extra(self, info: dict):
        return {}

    # ------------------------------------------------------------------ rendering
    def render_views(
        self, views: Sequence[str] = VIEWS, hide_robot: bool | None = None
    ) -> dict[str, dict[str, np.ndarray]]:
        """Render the cameras now: {view: {"rgb": (H, W, 3) uint8, "segmentation": (H, W) int32}}.

        Works in any obs mode (render only what you store; simulate state-only in between).
        The robot is left out of the images if `hide_robot` (default: the env's setting)."""
        hide_robot = self.hide_robot if hide_robot is None else hide_robot
        unknown = [v for v in views if v not in self.scene.sensors]
        if unknown:
            raise ValueError(f"unknown views {unknown}; valid: {sorted(self.scene.sensors)}")
        if hide_robot:
            set_visible(self.agent.robot, False)
        try:
            self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            for v in views:
                self.scene.sensors[v].capture()
        finally:
            if hide_robot:
                set_visible(self.agent.robot, True)
        out = {}
        for v in views:
            data = self.scene.sensors[v].get_obs(rgb=True, depth=False, position=False, segmentation=True)
            out[v] = {
                "rgb": data["rgb"][0].cpu().numpy().astype(np.uint8),
                "segmentation": data["segmentation"][0, ..., 0].cpu().numpy().astype(np.int32),
            }
        return out

    def objects_in_mask(self, segmentation: np.ndarray) -> dict[str, int]:
        """Pixel count per spawned object name in a segmentation image."""
        ids, counts = np.unique(segmentation, return_counts=True)
        return {
            self.segmentation_map[int(i)].name: int(c)
            for i, c in zip(ids, counts)
            if int(i) in self.segmentation_map
        }


def _render_bodies(obj):
    entities = [link._objs[0].entity for link in obj.links] if hasattr(obj, "links") else [o for o in obj._objs]
    for entity in entities:
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        if body is not None:
            yield body


def set_visible(obj, visible: bool) -> None:
    """Show or hide an actor or articulation in every camera (CPU simulation)."""
    for body in _render_bodies(obj):
        body.visibility = 1.0 if visible else 0.0


def sample_free_xy(
    rng: np.random.RandomState,
    workspace,
    radius: float,
    placed: Sequence[tuple[np.ndarray, float]],
    margin: float = 0.01,
    max_tries: int = 1000,
) -> np.ndarray:
    """Rejection-sample an xy in the workspace whose disc of `radius` overlaps no placed disc."""
    low, high = workspace.low + radius, workspace.high - radius
    if np.any(low > high):
        raise ValueError(f"an object of radius {radius:.3f} m does not fit the workspace")
    for _ in range(max_tries):
        xy = rng.uniform(low, high)
        if all(np.linalg.norm(xy - p) >= radius + r + margin for p, r in placed):
            return xy
    raise RuntimeError(
        f"could not place an object of radius {radius:.3f} m among {len(placed)} others "
        f"in {max_tries} tries: too many objects for the workspace"
    )
