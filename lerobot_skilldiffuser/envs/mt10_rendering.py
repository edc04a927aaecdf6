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
import numpy as np
from metaworld.sawyer_xyz_env import SawyerXYZEnv

from .gl import default_to_headless_gl
from .mt10_tasks import AGENT_POS_DIM, GOAL_SLICE

CAMERA_NAME = "corner2"
CORNER2_POSITION = (0.75, 0.075, 0.7)  # where lerobot's MetaworldEnv puts corner2
LEROBOT_MT1_SEED = 42  # the seed lerobot's MetaworldEnv builds the MT1 benchmark with


@dataclass(frozen=True)
class MetaworldObservation:
    image: np.ndarray  # (H, W, 3) uint8, the right way up
    agent_pos: np.ndarray  # (4,) float32: hand x, y, z, gripper opening
    goal: np.ndarray  # (3,) float32: the task's goal position


def make_env(task: str, image_size: int, fast_rendering: bool = True, multisampling: bool = False) -> SawyerXYZEnv:
    """The metaworld v3 env of `task`, set up like lerobot's MetaworldEnv, rendering image_size^2 frames.

    With `fast_rendering` the shadow map is off, and so is the scene's 4x multisampling unless
    `multisampling`: without it a goal marker smaller than a pixel is drawn whole or not at all.
    MUJOCO_GL follows `envs.gl`.
    """
    default_to_headless_gl()
    benchmark = metaworld.MT1(task, seed=LEROBOT_MT1_SEED)
    env = benchmark.train_classes[task](
        render_mode="rgb_array", camera_name=CAMERA_NAME, width=image_size, height=image_size
    )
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


def reset_env(env: SawyerXYZEnv, seed: int) -> np.ndarray:
    """Start an episode whose object positions follow from `seed`; returns the raw (39,) observation."""
    env.seed(seed)
    raw_observation, _ = env.reset(seed=seed)
    return raw_observation


def observe(env: SawyerXYZEnv, raw_observation: np.ndarray) -> MetaworldObservation:
    """The camera frame of the current state, and the agent_pos and goal of `raw_observation`."""
    image = np.flip(env.render(), (0, 1))  # corner2 frames come out upside down and mirrored
    return MetaworldObservation(
        image=np.ascontiguousarray(image),
        agent_pos=raw_observation[:AGENT_POS_DIM].astype(np.float32),
        goal=raw_observation[GOAL_SLICE].astype(np.float32),
    )
