"""The handover environment: two opposed Pandas in robosuite 1.5.2, box obstacles, a ``gymnasium.Env``.

:class:`HandoverEnv` wraps a subclass of robosuite's ``TwoArmHandover`` whose model is rebuilt at every
reset from a :class:`~wtfg.tasks.handover.conditions.Scenario` (boxes, object, base yaws; see
:mod:`.conditions`). Both arms run robosuite's ``OSC_POSITION`` controller with world-frame 3-D
end-effector displacement commands and a binary ``GRIP`` gripper, at 20 Hz, for at most 500 steps.

Action ``(8,)`` in ``[-1, 1]``: giver ``(dx, dy, dz, grip)`` then receiver ``(dx, dy, dz, grip)``;
a unit displacement asks for 5 cm, ``grip > 0`` closes. Observation: a dict of float64 arrays and
int8 flags (see :attr:`HandoverEnv.observation_space`). Reward: 1 on the success step, else 0 (a
sparse flag; the policies here need no reward). Termination: success; truncation: the 500-step horizon.

Success (:meth:`HandoverEnv.success`) is robosuite's ``TwoArmHandover`` check generalised to every
object type: the receiver's fingers touch the object (for the hammer: its handle, as robosuite
asks), the giver's do not, and the object's lowest point is at least 0.1 m above the table. For the
hammer it equals robosuite's check up to robosuite's tilt correction of the hammer height.

Rendering is off by default. With ``render_offscreen=True``, :meth:`HandoverEnv.render` draws a
camera of the arena with a ``mujoco.Renderer`` of its own (``MUJOCO_GL=egl``, which robosuite also
picks on Linux; on the headless development machine EGL works and OSMesa does not);
:func:`offscreen_available` checks without building an environment.
"""

from __future__ import annotations

import operator

import gymnasium as gym
import numpy as np
from wtfg.tasks.handover.conditions import Scenario, sample_scenario
from wtfg.tasks.handover.config import EnvConfig  # noqa: F401
from wtfg.tasks.handover.layout import (
    BASE_YAW,
    BASE_Z,
    CONTROL_HZ,
    LIFT_HEIGHT,
    TABLE_FULL_SIZE,
    TABLE_TOP_Z,
    base_position,
)
from wtfg.tasks.handover.objects import make_object, object_spec
from wtfg.tasks.handover.obstacles import MAX_OBSTACLES, padded_aabbs

LYING = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
"""``(w, x, y, z)``: the object's long (local z) axis turned onto the world y axis."""


def ground_truth(obs: dict, success: bool) -> dict[str, np.ndarray]:
    """The true state a frame records and the RL reward reads: from an observation and the success flag."""
    return {"ee_pos": obs["ee_pos"], "object_pos": obs["object_pos"], "grasp_points": obs["grasp_points"],
            "grasping": obs["grasping"], "success": np.array(bool(success))}


def _suite_class():
    """The robosuite environment class (defined lazily: importing robosuite takes a second)."""
    from robosuite.environments.manipulation.two_arm_handover import TwoArmHandover
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import array_to_string

    class ObstacleHandover(TwoArmHandover):
        """``TwoArmHandover`` with the task's layout, object and fixed box obstacles."""

        def __init__(self, scenario: Scenario, **kw):
            self.scenario = scenario
            super().__init__(**kw)

        def _load_model(self):
            super(TwoArmHandover, self)._load_model()  # the robots
            sc = self.scenario
            for i, robot in enumerate(self.robots):
                # robosuite adds the mount's height to the base position it is given
                robot.robot_model.set_base_xpos(base_position(i) - np.array([0.0, 0.0, BASE_Z]))
                robot.robot_model.set_base_ori(np.array([0.0, 0.0, BASE_YAW[i] + sc.yaw_offsets[i]]))
            arena = TableArena(table_full_size=TABLE_FULL_SIZE, table_friction=(1.0, 0.005, 0.0001),
                               table_offset=(0.0, 0.0, TABLE_TOP_Z))
            arena.set_origin([0, 0, 0])
            self.handover_object = make_object(sc.object_kind)
            self.boxes = []
            for b in sc.obstacles:
                box = BoxObject(name=f"obstacle_{b.name}", size=b.half_size, rgba=(0.8, 0.25, 0.2, 1.0), joints=None)
                box.get_obj().set("pos", array_to_string(b.center))
                self.boxes.append(box)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots],
                                          mujoco_objects=[self.handover_object, *self.boxes])

        def _setup_references(self):
            super(TwoArmHandover, self)._setup_references()
            m = self.sim.model
            self.object_body_id = m.body_name2id(self.handover_object.root_body)
            self.object_geom_ids = {m.geom_name2id(g) for g in self.handover_object.contact_geoms}
            grasp = getattr(self.handover_object, "handle_geoms", None) or self.handover_object.contact_geoms
            self.receiver_grasp_geoms = list(grasp)
            self.gripper_geom_ids = [
                {m.geom_name2id(g) for g in r.gripper["right"].contact_geoms} for r in self.robots
            ]
            self.box_geom_ids = [m.geom_name2id(b.contact_geoms[0]) for b in self.boxes]

        def _setup_observables(self):
            return super(TwoArmHandover, self)._setup_observables()

        def _reset_internal(self):
            super(TwoArmHandover, self)._reset_internal()
            sc = self.scenario
            z = TABLE_TOP_Z + object_spec(sc.object_kind).rest_height + 0.002
            pos = np.array([sc.object_xy[0], sc.object_xy[1], z])
            self.sim.data.set_joint_qpos(self.handover_object.joints[0], np.concatenate([pos, LYING]))
            self.sim.forward()

        def reward(self, action=None):
            return 1.0 if self._check_success() else 0.0

        def grasping(self) -> tuple[bool, bool]:
            g0, g1 = (r.gripper["right"] for r in self.robots)
            return (bool(self._check_grasp(gripper=g0, object_geoms=self.handover_object)),
                    bool(self._check_grasp(gripper=g1, object_geoms=self.receiver_grasp_geoms)))

        def lifted(self) -> bool:
            z = self.sim.data.body_xpos[self.object_body_id][2]
            return bool(z - object_spec(self.scenario.object_kind).rest_height - TABLE_TOP_Z > LIFT_HEIGHT)

        def _check_success(self):
            giver, receiver = self.grasping()
            return receiver and not giver and self.lifted()

    return ObstacleHandover


def controller_config() -> dict:
    """robosuite's composite BASIC config with world-frame ``OSC_POSITION`` arms and ``GRIP`` grippers."""
    from robosuite.controllers import load_composite_controller_config, load_part_controller_config

    cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = load_part_controller_config(default_controller="OSC_POSITION")
    arm["gripper"] = {"type": "GRIP"}
    arm["input_ref_frame"] = "world"
    cfg["body_parts"] = {"right": arm}
    return cfg


def offscreen_available() -> bool:
    """Whether MuJoCo can open an off-screen OpenGL context here (tries EGL, then OSMesa)."""
    import os
    import subprocess
    import sys

    code = "import mujoco; ctx = mujoco.GLContext(64, 64); ctx.make_current(); ctx.free()"
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        if subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60).returncode == 0:
            return True
    return False


def _select_offscreen_gl() -> None:
    """Pick MuJoCo's headless EGL backend (``MUJOCO_GL``), which must happen before mujoco is imported."""
    import os
    import sys

    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
    elif os.environ.get("MUJOCO_GL", "").lower() not in ("egl", "osmesa"):
        raise RuntimeError(
            "off-screen rendering needs MuJoCo's EGL or OSMesa backend, but mujoco was imported with "
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: set MUJOCO_GL=egl in the environment before starting Python")


class HandoverEnv(gym.Env):
    """Gymnasium environment of the bimanual handover.

    Args:
        config: :class:`EnvConfig`.

    ``reset(seed=s)`` seeds :attr:`np_random` with ``s`` (``super().reset``), draws the episode's
    scenario from ``config.condition`` with it (the same draws as ``np.random.default_rng(s)``) and
    rebuilds the robosuite model; ``reset()`` draws the next scenario of the stream (the first one
    from fresh entropy), and ``options={"scenario": Scenario}`` takes the given one.

    Spaces: ``action_space`` ``Box(-1, 1, (8,), float64)`` (an action outside is clipped);
    ``observation_space`` a ``Dict`` of float64 ``Box`` entries and the int8 ``MultiBinary`` flags
    ``obstacle_mask`` and ``grasping``. ``render_mode`` is ``"rgb_array"`` with
    ``config.render_offscreen``, else ``None``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, config: EnvConfig | None = None):
        config = config or EnvConfig()
        if not 1 <= config.obstacles <= MAX_OBSTACLES:
            raise ValueError(f"--obstacles must be 1..{MAX_OBSTACLES}, got {config.obstacles}")
        if config.horizon < 1:
            raise ValueError(f"horizon must be positive, got {config.horizon}")
        sample_scenario(np.random.default_rng(0), config.condition, config.obstacles)  # validates the condition
        self.config = config
        if config.render_offscreen:
            _select_offscreen_gl()
        self.render_mode = "rgb_array" if config.render_offscreen else None
        box = gym.spaces.Box
        inf = np.inf
        self.action_space = box(-1.0, 1.0, (8,), np.float64)
        self.observation_space = gym.spaces.Dict({
            "ee_pos": box(-inf, inf, (2, 3), np.float64),
            "joint_pos": box(-inf, inf, (2, 7), np.float64),
            "gripper_qpos": box(-inf, inf, (2, 2), np.float64),
            "object_pos": box(-inf, inf, (3,), np.float64),
            "object_quat": box(-1.0, 1.0, (4,), np.float64),
            "grasp_points": box(-inf, inf, (2, 3), np.float64),
            "obstacles": box(-inf, inf, (MAX_OBSTACLES, 6), np.float64),
            "obstacle_mask": gym.spaces.MultiBinary(MAX_OBSTACLES),
            "grip_force": box(0.0, inf, (2,), np.float64),
            "grasping": gym.spaces.MultiBinary(2),
        })
        self.suite = None
        self.scenario: Scenario | None = None
        self.steps = 0

    def _build(self, scenario: Scenario):
        kw = dict(robots=["Panda", "Panda"], env_configuration="opposed", controller_configs=controller_config(),
                  has_renderer=False, has_offscreen_renderer=self.config.render_offscreen,
                  use_camera_obs=False, use_object_obs=False, control_freq=CONTROL_HZ,
                  horizon=self.config.horizon, ignore_done=True, hard_reset=True, initialization_noise=None,
                  reward_shaping=False)
        self.suite = _suite_class()(scenario, **kw)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode. Returns ``(observation, info)``; ``info["scenario"]`` is the :class:`Scenario`."""
        # Gymnasium's seeding takes Python ints only; a NumPy integer seed draws the same generator.
        super().reset(seed=None if seed is None else operator.index(seed))
        options = options or {}
        scenario = options.get("scenario")
        if scenario is None:
            scenario = sample_scenario(self.np_random, self.config.condition, self.config.obstacles)
        self.scenario = scenario
        if self.suite is None:
            self._build(scenario)
        else:
            self.suite.scenario = scenario
        self._free_render_context()
        self.suite.reset()
        self.steps = 0
        return self.observation(), {"scenario": scenario, "success": False}

    def step(self, action):
        """Apply ``action`` ``(8,)``. Returns ``(obs, reward, terminated, truncated, info)``."""
        if self.suite is None:
            raise RuntimeError("HandoverEnv.step() before reset(): call reset(seed=...) first")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (8,):
            raise ValueError(f"handover action needs 8 components (giver dx dy dz grip, receiver ...), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"handover action is not finite: {a}")
        self.suite.step(np.clip(a, -1.0, 1.0))
        self.steps += 1
        ok = self.success()
        return (self.observation(), float(ok), ok, self.steps >= self.config.horizon,
                {"scenario": self.scenario, "success": ok})

    def success(self) -> bool:
        """Receiver holds the object, giver has let go, object lifted (see the module docstring)."""
        return bool(self.suite._check_success())

    def observation(self) -> dict[str, np.ndarray]:
        """The observation dict of the current simulator state."""
        s = self.suite
        s.sim.forward()  # positions consistent with qpos (mj_step leaves them one integration behind)
        d = s.sim.data
        ee = np.stack([np.array(d.site_xpos[r.eef_site_id["right"]]) for r in s.robots])
        joints = np.stack([np.array([d.qpos[i] for i in r._ref_joint_pos_indexes]) for r in s.robots])
        grip = np.stack([np.array([d.qpos[i] for i in r._ref_gripper_joint_pos_indexes["right"]]) for r in s.robots])
        pos = np.array(d.body_xpos[s.object_body_id])
        quat = np.array(d.body_xquat[s.object_body_id])  # (w, x, y, z)
        boxes, mask = padded_aabbs(list(self.scenario.obstacles))
        return {
            "ee_pos": ee, "joint_pos": joints, "gripper_qpos": grip, "object_pos": pos, "object_quat": quat,
            "grasp_points": self.grasp_points(pos, quat), "obstacles": boxes, "obstacle_mask": mask.astype(np.int8),
            "grip_force": self.grip_forces(), "grasping": np.array(s.grasping(), dtype=np.int8),
        }

    def grasp_points(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """``(2, 3)`` the giver's and the receiver's grasp point on the object as it lies now."""
        from scipy.spatial.transform import Rotation

        rot = Rotation.from_quat([quat[1], quat[2], quat[3], quat[0]])
        rest = Rotation.from_quat([LYING[1], LYING[2], LYING[3], LYING[0]])
        local = rest.inv().apply(np.array(object_spec(self.scenario.object_kind).grasp_offsets))
        return pos + rot.apply(local)

    def grip_forces(self) -> np.ndarray:
        """``(2,)`` total normal contact force [N] between each gripper and the object."""
        import mujoco

        s = self.suite
        m, d = s.sim.model._model, s.sim.data._data
        out = np.zeros(2)
        f6 = np.zeros(6)
        for k in range(d.ncon):
            c = d.contact[k]
            pair = {c.geom1, c.geom2}
            if not pair & s.object_geom_ids:
                continue
            for i in range(2):
                if pair & s.gripper_geom_ids[i]:
                    mujoco.mj_contactForce(m, d, k, f6)
                    out[i] += abs(f6[0])
        return out

    def render(self, camera: str = "frontview", width: int = 640, height: int = 480) -> np.ndarray:
        """An ``(H, W, 3)`` picture from one of the arena's cameras (needs ``render_offscreen=True``).

        ``camera``: ``frontview`` (both arms across the table), ``birdview`` (top) or ``sideview``.
        """
        if not self.config.render_offscreen:
            raise RuntimeError("rendering is off: build the env with EnvConfig(render_offscreen=True)")
        self.suite.sim._render_context_offscreen.gl_ctx.make_current()
        img = self.suite.sim.render(camera_name=camera, width=width, height=height)
        return np.asarray(img)[::-1].copy()

    def _free_render_context(self) -> None:
        """Free robosuite's off-screen context before a hard reset builds the next one.

        Freed later (when the old simulator is collected) it tears down the EGL state the new context
        uses, and every picture after the second reset comes out as noise.
        """
        sim = self.suite.sim
        ctx = getattr(sim, "_render_context_offscreen", None) if sim is not None else None
        if ctx is not None:
            import gc

            sim._render_context_offscreen = None
            del ctx
            gc.collect()

    def close(self) -> None:
        """Release the simulator."""
        if self.suite is not None:
            self.suite.close()
            self.suite = None
