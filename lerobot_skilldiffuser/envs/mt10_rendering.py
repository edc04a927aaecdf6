"""Meta-World observations exactly as lerobot's MetaworldEnv makes them, at any image size.

lerobot's `MetaworldEnv` (lerobot/envs/metaworld.py, what `lerobot-eval --env.type=metaworld`
runs) builds the task's MT1 benchmark with seed 42, moves camera `corner2`, flips its frames on
both axes, and uses the first 4 values of metaworld's observation (hand xyz, gripper opening) as
`agent_pos`; every reset draws new object positions from the env's RNG, seeded by `reset(seed)`.
This module does the same, but renders `image_size` frames and, by default, turns off the
shadow map and multisampling, which make CPU rendering several times slower. The MT10 collector
and the MT10 evaluation env both build their envs and observations here, so they see identical
frames.
"""

from dataclasses import dataclass

import metaworld
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer
from metaworld.sawyer_xyz_env import SawyerXYZEnv

from .gl import default_to_headless_gl
from .mt10_tasks import AGENT_POS_DIM, GOAL_SLICE, OBJECT_SLICE

CAMERA_NAME = "corner2"
CORNER2_POSITION = (0.75, 0.075, 0.7)  # where lerobot's MetaworldEnv puts corner2
LEROBOT_MT1_SEED = 42  # the seed lerobot's MetaworldEnv builds the MT1 benchmark with


@dataclass(frozen=True)
class MetaworldObservation:
    image: np.ndarray  # (H, W, 3) uint8, the right way up
    agent_pos: np.ndarray  # (4,) float32: hand x, y, z, gripper opening
    goal: np.ndarray  # (3,) float32: the task's goal position


class SupersampledRenderer(MujocoRenderer):
    """gymnasium's MuJoCo renderer drawing `factor` times the frame size, each factor x factor block averaged.

    Written here because neither MuJoCo nor gymnasium supersamples: the frames keep their size, and
    an object smaller than a pixel shades its pixel by the share of it that it covers.
    """

    def __init__(self, renderer: MujocoRenderer, factor: int):
        super().__init__(
            renderer.model,
            renderer.data,
            renderer.default_cam_config,
            renderer.width * factor,
            renderer.height * factor,
            renderer.max_geom,
            camera_id=renderer.camera_id,
            visual_options=renderer._vopt,
        )
        self.factor = factor

    def render(self, render_mode: str | None) -> np.ndarray:
        frame = super().render(render_mode)  # (factor * H, factor * W, 3) uint8
        height, width, channels = frame.shape[0] // self.factor, frame.shape[1] // self.factor, frame.shape[2]
        blocks = frame.reshape(height, self.factor, width, self.factor, channels).astype(np.float32)
        return np.round(blocks.mean(axis=(1, 3))).astype(np.uint8)  # (H, W, 3)


def make_env(
    task: str, image_size: int, fast_rendering: bool = True, multisampling: bool = False, supersampling: int = 1
) -> SawyerXYZEnv:
    """The metaworld v3 env of `task`, set up like lerobot's MetaworldEnv, rendering image_size^2 frames.

    With `fast_rendering` the shadow map is off, and so is the scene's 4x multisampling unless
    `multisampling`: without it a goal marker smaller than a pixel is drawn whole or not at all.
    With `supersampling` = k > 1 every frame is drawn at k times its size and averaged down (k^2
    samples a pixel). MUJOCO_GL follows `envs.gl`.
    """
    if supersampling < 1:
        raise ValueError(f"supersampling must be at least 1. Got {supersampling}")
    default_to_headless_gl()
    benchmark = metaworld.MT1(task, seed=LEROBOT_MT1_SEED)
    env = benchmark.train_classes[task](
        render_mode="rgb_array", camera_name=CAMERA_NAME, width=image_size, height=image_size
    )
    if supersampling > 1:  # before the first render, which creates the renderer's context
        env.mujoco_renderer = SupersampledRenderer(env.mujoco_renderer, supersampling)
        # MuJoCo's offscreen buffer (640x480 in these scenes) must hold the larger frames.
        visual = env.model.vis.global_
        visual.offwidth = max(visual.offwidth, image_size * supersampling)
        visual.offheight = max(visual.offheight, image_size * supersampling)
    env.set_task(benchmark.train_tasks[0])
    env.model.cam_pos[env.model.camera(CAMERA_NAME).id] = CORNER2_POSITION
    if fast_rendering:  # both are read when the renderer is created, at the first render
        env.model.vis.quality.shadowsize = 0  # the scenes ask for a 4096x4096 shadow map
        if not multisampling:
            env.model.vis.quality.offsamples = 0  # and 4x multisampling
    env.reset()
    # As lerobot does: unfreeze the task's object positions and draw them from the seeded RNG.
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def reset_env(env: SawyerXYZEnv, seed: int | None) -> np.ndarray:
    """Start an episode whose object positions follow from `seed`; returns the raw (39,) observation.

    metaworld's reset places the objects and the goal marker without recomputing the scene's
    kinematics, so a frame rendered right after it would draw them where they were before (the
    drawer visibly elsewhere); recomputing them here (positions only: the next physics step
    computes the same anyway) makes the episode's first frame show the scene it starts from.
    """
    if seed is not None:
        env.seed(seed)
    raw_observation, _ = env.reset(seed=seed)
    mujoco.mj_forward(env.model, env.data)
    return raw_observation


def observe(env: SawyerXYZEnv, raw_observation: np.ndarray) -> MetaworldObservation:
    """The camera frame of the current state, and the agent_pos and goal of `raw_observation`."""
    image = np.flip(env.render(), (0, 1))  # corner2 frames come out upside down and mirrored
    return MetaworldObservation(
        image=np.ascontiguousarray(image),
        agent_pos=raw_observation[:AGENT_POS_DIM].astype(np.float32),
        goal=raw_observation[GOAL_SLICE].astype(np.float32),
    )


def object_position(env: SawyerXYZEnv) -> np.ndarray:
    """(3,) float32: where the task's object (puck, peg, handle, button) is in the scene now.

    Read from the scene's kinematics rather than from the observation: the one metaworld's reset
    returns was computed before them (see `reset_env`), and shows a drawer's or a window's handle
    where it stood in the episode before.
    """
    return env._get_curr_obs_combined_no_goal()[OBJECT_SLICE].astype(np.float32)
