"""The LOReL Sawyer tabletop as a gymnasium env (camera, control and resets as in the original).

Without a task it is the data-collection env (collection reset, no success test); with an
`EvalTask` it is the evaluation env: the evaluation reset of each sub-goal, `init` recorded after
it, success when every sub-goal holds, and the episode ends at the first success.

Two deliberate changes to the original reset, so that after a reset the objects are where the
reset put them (the original sweeps the arm through the drawer from the all-zero pose and lets
objects interpenetrate):
- the hand warm-ups run with contacts disabled (the arm starts from the all-zero pose, which puts
  the hand through the drawer); objects have no gravity along their joints, so they stay put;
- an object drawn into contact with the gripper, the other mug or the faucet/drawer is redrawn
  from its own range (rejection sampling) before the settling steps.
"""

import math
import os

import gymnasium as gym
import mujoco
import numpy as np

from ..frame_cache import FrameCache
from .data_format import (
    BLACK_MUG_X,
    BLACK_MUG_Y,
    DRAWER,
    EPISODE_LENGTH,
    FAUCET,
    FPS,
    FRAME_SKIP,
    IMAGE_SIZE,
    MUG_CENTER,
    STATE_DIM,
    WHITE_MUG_X,
    WHITE_MUG_Y,
)
from .scene import CAMERA, build_model
from .tasks import RESETS, EvalTask

# LOReL: action bounds, scale, mocap box, hand orientation.
ACTION_LOW = np.array([-1.0, -1.0, -1.0, -math.pi, -1.0], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0, math.pi, 1.0], dtype=np.float32)
ACTION_SCALE = 0.2
MOCAP_LOW = np.array([-0.3, 0.4, 0.0])
MOCAP_HIGH = np.array([0.3, 0.8, 0.15])
HAND_QUAT = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
# LOReL: the collection reset.
HAND_HOME = np.array([0.0, 0.5, 0.07])  # with probability HOME_PROBABILITY
HOME_PROBABILITY = 0.5
HAND_AREA_CENTER, HAND_AREA_HALF_WIDTH, HAND_HEIGHT = (-0.2, 0.65), 0.05, 0.07
WARM_UP_ROUNDS = 100  # rounds of 5 physics steps, hand held at its target, gripper opening
RELEASE_ROUNDS = 100  # rounds of 5 physics steps, ctrl 0
SETTLE_STEPS = 100  # physics steps before the first observation
OPEN_CTRL = np.array([-1.0, 1.0])
# Collection ranges: each mug MUG_CENTER + U(+-0.1) per axis, faucet U(+-pi/4), drawer U(-0.09, 0).
MUG_HALF_WIDTH = 0.1
COLLECTION_RANGES = {
    WHITE_MUG_X: (MUG_CENTER[0] - MUG_HALF_WIDTH, MUG_CENTER[0] + MUG_HALF_WIDTH),
    WHITE_MUG_Y: (MUG_CENTER[1] - MUG_HALF_WIDTH, MUG_CENTER[1] + MUG_HALF_WIDTH),
    BLACK_MUG_X: (MUG_CENTER[0] - MUG_HALF_WIDTH, MUG_CENTER[0] + MUG_HALF_WIDTH),
    BLACK_MUG_Y: (MUG_CENTER[1] - MUG_HALF_WIDTH, MUG_CENTER[1] + MUG_HALF_WIDTH),
    FAUCET: (-math.pi / 4, math.pi / 4),
    DRAWER: (-0.09, 0.0),
}
# LOReL: the evaluation reset after the task edit.
EVAL_SETTLE_STEPS = 50
# The movable objects, by the world child body holding their joints, and their qpos indices.
OBJECT_BODIES = {
    "mug_root": (WHITE_MUG_X, WHITE_MUG_Y),
    "mug2_root": (BLACK_MUG_X, BLACK_MUG_Y),
    "faucetBase": (FAUCET,),
    "drawer": (DRAWER,),
}
SUPPORT_GEOMS = ("table_collision", "floor")  # static objects rest on these: not a collision
MAX_REDRAWS = 1000


class LorelEnv(gym.Env):
    """LOReL's Sawyer tabletop: 64x64 `cam0` pixels, the 15-d qpos as `agent_pos`, 5-d actions."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, task: EvalTask | None = None, fast_rendering: bool = False, episode_length: int | None = None):
        self.task = task
        self.task_description = task.instruction if task else ""
        default_length = task.episode_length if task else EPISODE_LENGTH
        self._max_episode_steps = episode_length or default_length
        self.render_mode = "rgb_array"
        self.model = build_model(fast_rendering)
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._frame_cache = FrameCache()
        self._object_of_body = self._map_object_bodies()
        self._support_geoms = {self.model.geom(name).id for name in SUPPORT_GEOMS}
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.init_qpos = np.zeros(STATE_DIM)
        self._steps = 0

    # Gym interface.

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._collection_reset()
        if self.task is not None:
            self._evaluation_reset()
        self.init_qpos = self.data.qpos.copy()
        self._steps = 0
        return self._observation(), {"is_success": False}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        delta = np.clip(action[:3], -1.0, 1.0) * ACTION_SCALE  # action[3], the rotation, is ignored
        self.data.mocap_pos[0] = np.clip(self.data.mocap_pos[0] + delta, MOCAP_LOW, MOCAP_HIGH)
        self.data.mocap_quat[0] = HAND_QUAT
        self.data.ctrl[:] = (action[4], -action[4])  # the control range clamps to [-1, 1]
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        self._steps += 1
        success = self.task is not None and self.task.achieved(self.init_qpos, self.data.qpos)
        truncated = not success and self._steps >= self._max_episode_steps
        return self._observation(), 0.0, success, truncated, {"is_success": success}

    def render(self) -> np.ndarray:
        """The `cam0` frame, (64, 64, 3) uint8, the right way up; drawn again only once the scene has
        moved (`FrameCache`: lerobot-eval renders each step its observation has drawn already)."""
        return self._frame_cache.frame_or_draw(self.data, self._draw)

    def _draw(self) -> np.ndarray:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
            except mujoco.FatalError as err:
                raise RuntimeError(
                    f"MuJoCo found no OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} when mujoco was "
                    "imported). Set MUJOCO_GL=egl (no display needed) or glfw before mujoco is imported, or make "
                    "envs through `LorelEnvConfig`, which defaults it to egl."
                ) from err
        self._renderer.update_scene(self.data, camera=CAMERA)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # Resets.

    def _collection_reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)  # all state zero, mocap at the origin
        if self.np_random.random() < HOME_PROBABILITY:
            hand = HAND_HOME
        else:
            offset = self.np_random.uniform(-HAND_AREA_HALF_WIDTH, HAND_AREA_HALF_WIDTH, size=2)
            hand = np.array([*(np.array(HAND_AREA_CENTER) + offset), HAND_HEIGHT])
        self._warm_up(hand)
        self._run(RELEASE_ROUNDS * FRAME_SKIP, ctrl=np.zeros(2))
        self._place_objects(COLLECTION_RANGES)
        self._run(SETTLE_STEPS, ctrl=np.zeros(2))

    def _evaluation_reset(self) -> None:
        ranges = {}
        for goal in self.task.goals:
            ranges.update({index: (low, high) for index, low, high in RESETS[goal].ranges})
        for index, (low, high) in ranges.items():
            self.data.qpos[index] = self.np_random.uniform(low, high)
        self._warm_up(np.array(RESETS[self.task.goals[0]].hand))
        self._place_objects({**COLLECTION_RANGES, **ranges}, redraw_only=True)
        self._run(EVAL_SETTLE_STEPS, ctrl=OPEN_CTRL)
        self.data.qvel[:] = 0.0
        self._run(1, ctrl=OPEN_CTRL)

    def _warm_up(self, hand: np.ndarray) -> None:
        """Hold the mocap at `hand` for WARM_UP_ROUNDS rounds with the gripper opening, contacts off."""
        contact_flag = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.model.opt.disableflags |= contact_flag
        try:
            for _ in range(WARM_UP_ROUNDS):
                self.data.mocap_pos[0] = hand
                self.data.mocap_quat[0] = HAND_QUAT
                self._run(FRAME_SKIP, ctrl=OPEN_CTRL)
        finally:
            self.model.opt.disableflags &= ~contact_flag

    def _place_objects(self, ranges: dict[int, tuple[float, float]], redraw_only: bool = False) -> None:
        """Draw each object's qpos from `ranges`, redrawing objects that touch anything but their support.

        With `redraw_only`, objects keep their current qpos unless they are in contact.
        """
        to_draw = set() if redraw_only else set(OBJECT_BODIES)
        for _ in range(MAX_REDRAWS):
            for body in sorted(to_draw):
                for index in OBJECT_BODIES[body]:
                    self.data.qpos[index] = self.np_random.uniform(*ranges[index])
                    self.data.qvel[index] = 0.0
            mujoco.mj_forward(self.model, self.data)
            to_draw = self._objects_in_contact()
            if not to_draw:
                return
        raise RuntimeError(f"LOReL reset: no contact-free placement of {sorted(to_draw)} in {MAX_REDRAWS} draws")

    def _objects_in_contact(self) -> set[str]:
        roots = self.model.body_rootid[self.model.geom_bodyid]
        touching = set()
        for contact in self.data.contact[: self.data.ncon]:
            geoms = (contact.geom1, contact.geom2)
            if roots[geoms[0]] == roots[geoms[1]] or any(g in self._support_geoms for g in geoms):
                continue
            touching.update(self._object_of_body[roots[g]] for g in geoms if roots[g] in self._object_of_body)
        return touching

    def _map_object_bodies(self) -> dict[int, str]:
        return {self.model.body(name).id: name for name in OBJECT_BODIES}

    def _run(self, steps: int, ctrl: np.ndarray) -> None:
        self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=steps)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"pixels": self.render(), "agent_pos": self.data.qpos.astype(np.float32)}
