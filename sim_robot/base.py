"""The UR5 task environment every task derives from (gymnasium-style API, no gymnasium dependency).

Timing: the policy acts at `control_hz` (default 10 Hz); each action is an end-effector target that the
differential-IK controller (sim_robot.controller) tracks at `physics_hz` (default 500 Hz); the TCP position
is recorded at `record_hz` (100 Hz) for the jerk metric. Observations are dicts of float32 low-dim vectors
and, with images=True, uint8 (H, W, 3) RGB frames from a scene camera ("scene_image") and a wrist camera
("wrist_image") rendered offscreen (EGL by default, shadows off).
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import ArrayLike  # noqa: E402

from . import metrics as M  # noqa: E402
from . import ur5  # noqa: E402
from .actions import checked_action  # noqa: E402
from .controller import DiffIKController, solve_ik  # noqa: E402

TABLE_TOP = 0.0
IMAGE_KEYS = ("scene_image", "wrist_image")


def look_at_xyaxes(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> str:
    """MJCF camera xyaxes for a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return " ".join(f"{v:.6f}" for v in np.concatenate([x, y]))


class UR5Env:
    """Base class. Subclasses set `name`, `action_dim`, `time_limit`, and implement the hooks below."""

    name = "base"
    action_dim = 3
    time_limit = 20.0
    # World-frame box the TCP target is clipped into (safety limits, like a real cell's).
    workspace_low = np.array([0.30, -0.30, TABLE_TOP + 0.0])
    workspace_high = np.array([0.70, 0.30, TABLE_TOP + 0.35])
    scene_camera_eye = (0.88, 0.0, 0.50)
    scene_camera_target = (0.40, 0.0, 0.0)

    def __init__(
        self,
        images: bool = False,
        image_size: int = 96,
        control_hz: float = 10.0,
        physics_hz: float = 500.0,
        record_hz: float = 100.0,
        time_limit: float | None = None,
    ):
        if control_hz <= 0 or physics_hz <= 0 or record_hz <= 0:
            raise ValueError("control_hz, physics_hz and record_hz must be positive")
        self.images = bool(images)
        self.image_size = int(image_size)
        self.control_hz = float(control_hz)
        self.physics_hz = float(physics_hz)
        self.record_hz = float(record_hz)
        self.record_every = int(round(physics_hz / record_hz))
        if abs(self.record_every * record_hz - physics_hz) > 1e-6:
            raise ValueError(f"physics_hz ({physics_hz}) must be an integer multiple of record_hz ({record_hz})")
        if time_limit is not None:
            if time_limit <= 0:
                raise ValueError(f"time_limit must be positive, got {time_limit}")
            self.time_limit = float(time_limit)
        self.model = mujoco.MjModel.from_xml_string(self._model_xml())
        self.model.opt.timestep = 1.0 / physics_hz
        self.data = mujoco.MjData(self.model)
        self.controller = DiffIKController(self.model, self.data, "tcp", physics_hz, control_hz)
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = mujoco.MjvOption()
        self.rng = np.random.default_rng()
        self._needs_reset = True

    # -- model ---------------------------------------------------------------------------------
    def _tool_xml(self) -> str:
        raise NotImplementedError

    def _scene_xml(self) -> str:
        """Task objects (inside <worldbody>)."""
        raise NotImplementedError

    def _extra_xml(self) -> str:
        """Top-level MJCF sections after <worldbody> (sensors...)."""
        return ""

    def _model_xml(self) -> str:
        wrist = (
            '<camera name="wrist" pos="0.06 0 0.0" quat="0 1 0 0" fovy="75"/>'
            if "wrist" not in self._tool_xml()
            else ""
        )
        arm = ur5.arm_xml(self._tool_xml() + wrist, base_pos=(0.0, 0.0, TABLE_TOP), base_yaw=np.pi)
        cam = look_at_xyaxes(self.scene_camera_eye, self.scene_camera_target)
        return f"""
<mujoco model="ur5_{self.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="2"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33" width="64" height="64"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 {TABLE_TOP - 0.75}" material="floor_mat" contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="0.6 0.6 0.375" pos="0.3 0 {TABLE_TOP - 0.375}" rgba="0.62 0.5 0.38 1"
          contype="0" conaffinity="0"/>
    <geom name="table_top" type="plane" size="0.6 0.6 0.01" pos="0.3 0 {TABLE_TOP}" rgba="0 0 0 0"
          friction="0.5 0.005 0.0001"/>
    <camera name="scene" pos="{" ".join(map(str, self.scene_camera_eye))}" xyaxes="{cam}" fovy="50"/>
    {arm}
    {self._scene_xml()}
  </worldbody>
  {ur5.actuators_xml()}
  {self._extra_xml()}
</mujoco>"""

    # -- spec ----------------------------------------------------------------------------------
    def _lowdim_spec(self) -> dict[str, int]:
        raise NotImplementedError

    @property
    def obs_spec(self) -> dict:
        spec = {k: {"shape": [n], "dtype": "float32", "image": False} for k, n in self._lowdim_spec().items()}
        if self.images:
            for k in IMAGE_KEYS:
                spec[k] = {"shape": [self.image_size, self.image_size, 3], "dtype": "uint8", "image": True}
        return spec

    @property
    def action_low(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def action_high(self) -> np.ndarray:
        raise NotImplementedError

    # -- task hooks ----------------------------------------------------------------------------
    def _randomize(self) -> None:
        """Place the task's objects (called by reset, after mj_resetData, before the arm is placed)."""
        raise NotImplementedError

    def _start_pose(self) -> tuple[np.ndarray, float]:
        raise NotImplementedError

    def _action_to_target(self, action: np.ndarray) -> tuple[np.ndarray, float | None]:
        raise NotImplementedError

    def _before_physics(self) -> None:
        """Called before every physics step (kinematic objects)."""

    def _on_record(self) -> None:
        """Called at record_hz after the physics step (paint...)."""

    def _on_control(self) -> None:
        """Called once per control tick after the physics steps."""

    def _lowdim_obs(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _is_success(self) -> bool:
        raise NotImplementedError

    def _reward(self) -> float:
        return 1.0 if self._success_time is not None else 0.0

    def _extra_metrics(self) -> dict[str, float]:
        return {}

    def _decorate_scene(self, scene: mujoco.MjvScene) -> None:
        """Add visual-only geoms (paint) to a scene before rendering."""

    def make_expert(self, seed: int | None = None) -> Any:
        raise NotImplementedError

    # -- API -----------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self._randomize()
        pos, yaw = self._start_pose()
        q = solve_ik(self.model, self.data, pos, yaw, ur5.HOME_Q)
        self.data.qpos[self.controller.qadr] = q
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset()  # joint targets = placed joints, so the arm starts at rest
        mujoco.mj_forward(self.model, self.data)
        self.t = 0.0
        self.n_physics = 0
        self._success_time = None
        self._ee_log = [self.controller.tcp_pos().copy()]
        self._after_reset()
        self._needs_reset = False
        return self._obs(), {"success": False, "time": 0.0}

    def _after_reset(self) -> None:
        """Task state that needs the placed arm (tared sensors, paint...)."""

    def step(self, action: ArrayLike) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError(f"{self.name}: call reset() before step() (and after an episode ends)")
        a = checked_action(self.name, action, self.action_dim)
        a = np.clip(a, self.action_low, self.action_high)
        pos, yaw = self._action_to_target(a)
        self.controller.set_target(np.clip(pos, self.workspace_low, self.workspace_high), yaw)
        m, d = self.model, self.data
        for _ in range(self.controller.substeps):
            self._before_physics()
            self.controller.physics_step()
            mujoco.mj_step(m, d)
            self.n_physics += 1
            if self.n_physics % self.record_every == 0:
                self._ee_log.append(self.controller.tcp_pos().copy())
                self._on_record()
        self.t = self.n_physics / self.physics_hz
        self._on_control()
        if self._success_time is None and self._is_success():
            self._success_time = self.t
        terminated = self._success_time is not None
        truncated = (not terminated) and self.t >= self.time_limit - 1e-9
        info = {"success": terminated, "time": self.t}
        if terminated or truncated:
            info["metrics"] = self.episode_metrics()
            self._needs_reset = True
        return self._obs(), self._reward(), terminated, truncated, info

    def episode_metrics(self) -> dict:
        return M.episode_metrics(
            np.array(self._ee_log),
            1.0 / self.record_hz,
            self._success_time is not None,
            self._success_time,
            self.t,
            **self._extra_metrics(),
        )

    @property
    def ee_log(self) -> np.ndarray:
        """TCP positions recorded at record_hz since reset, (T, 3)."""
        return np.array(self._ee_log)

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {k: np.asarray(v, dtype=np.float32) for k, v in self._lowdim_obs().items()}
        if self.images:
            obs["scene_image"] = self.render("scene")
            obs["wrist_image"] = self.render("wrist")
        return obs

    # -- rendering -----------------------------------------------------------------------------
    def render(self, camera: str = "scene", size: tuple[int, int] | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3) from a named camera ("scene" or "wrist"); size = (height, width)."""
        h, w = size if size is not None else (self.image_size, self.image_size)
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"{self.name}: no camera named {camera!r} (have 'scene', 'wrist')")
        if self._renderer is None or (self._renderer.height, self._renderer.width) != (h, w):
            if self._renderer is not None:
                self._renderer.close()
            try:
                self._renderer = mujoco.Renderer(self.model, h, w)
            except Exception as e:  # pragma: no cover - depends on the machine's GL
                raise RuntimeError(
                    f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} ({e}); "
                    "install EGL (libegl1) or set MUJOCO_GL=osmesa with libosmesa6 installed"
                ) from e
        r = self._renderer
        r.update_scene(self.data, camera=camera, scene_option=self._scene_option)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._decorate_scene(r.scene)
        return r.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def add_segment(scene: mujoco.MjvScene, p0: ArrayLike, p1: ArrayLike, width: float, rgba: ArrayLike) -> bool:
    """Append a flat box from p0 to p1 (half-width `width`, lying in the xy plane) to `scene`, visual only.

    Boxes rather than capsules: 12 triangles each, so a painted canvas costs little to render.
    Returns False when the scene is full."""
    if scene.ngeom >= scene.maxgeom:
        return False
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1[:2] - p0[:2]
    length = float(np.hypot(d[0], d[1]))
    c, s = (d / length) if length > 1e-9 else (1.0, 0.0)
    mat = np.array([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0])
    size = np.array([length / 2 + width, width, 0.0002])
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        mujoco.mjtGeom.mjGEOM_BOX,
        size,
        (p0 + p1) / 2,
        mat,
        np.asarray(rgba, dtype=np.float32),
    )
    scene.ngeom += 1
    return True
