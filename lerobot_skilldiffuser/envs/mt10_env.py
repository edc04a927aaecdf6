"""The gym env behind `--env.type=mt10`: lerobot's Meta-World env, built by our renderer."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.envs.metaworld import MetaworldEnv

from .frame_cache import FrameCache
from .mt10_rendering import make_env, object_position, reset_env
from .mt10_tasks import GOAL_DIM, GOAL_SLICE, Instructions, environment_state_dim, instruction

GOAL_KEY = "environment_state"  # lerobot's preprocess_observation maps it to observation.environment_state


class MT10Env(MetaworldEnv):
    """lerobot's Meta-World gym env with the paper's instruction, any frame size and fast rendering.

    Everything else (reset seeding, the corner2 flip, `agent_pos`, success and termination) is
    lerobot's; only the underlying metaworld env is built by `lerobot_skilldiffuser.envs.mt10_rendering`,
    as the MT10 converter builds it. With `goal_state`, observations also carry the task's goal position,
    offset by `goal_noise` meters (standard deviation per axis) drawn at each reset from the reset's seed,
    and with `object_state` then the task's object's position, as the converter's --object_state.
    `render()` gives the last observation's frame again while the scene has not moved (`FrameCache`).
    """

    def __init__(
        self,
        task: str,
        image_size: int,
        episode_length: int,
        instructions: Instructions,
        fast_rendering: bool,
        goal_state: bool = False,
        goal_noise: float = 0.0,
        object_state: bool = False,
        multisampling: bool = False,
        supersampling: int = 1,
    ):
        super().__init__(
            task=task, obs_type="pixels_agent_pos", observation_width=image_size, observation_height=image_size
        )
        self.image_size = image_size
        self.fast_rendering = fast_rendering
        self.multisampling = multisampling
        self.supersampling = supersampling
        self.task_description = instruction(self.task, instructions)
        self._max_episode_steps = episode_length
        self.goal_state = goal_state
        self.goal_noise = goal_noise
        self._goal_noise_rng = np.random.default_rng()
        self._goal_offset = np.zeros(GOAL_DIM)
        self.object_state = object_state
        self._frame_cache = FrameCache()
        if goal_state:
            shape = (environment_state_dim(object_state),)
            goal_space = spaces.Box(low=-1000.0, high=1000.0, shape=shape, dtype=np.float64)
            self.observation_space = spaces.Dict({**self.observation_space.spaces, GOAL_KEY: goal_space})

    def _ensure_env(self) -> None:
        if self._env is None:
            self._env = make_env(
                self.task, self.image_size, self.fast_rendering, self.multisampling, self.supersampling
            )

    def reset(self, seed: int | None = None, **kwargs) -> tuple[dict, dict]:
        if seed is not None:
            self._goal_noise_rng = np.random.default_rng(seed)
        self._goal_offset = self._goal_noise_rng.normal(0.0, self.goal_noise, GOAL_DIM)
        # lerobot's reset, with the kinematics recomputed before the first frame (see `reset_env`).
        self._ensure_env()
        gym.Env.reset(self, seed=seed)
        raw_obs = reset_env(self._env, seed)
        return self._format_raw_obs(raw_obs), {"is_success": False}

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict:
        observation = super()._format_raw_obs(raw_obs)
        self._frame_cache.store(self._env.data, observation["pixels"])
        if self.goal_state:
            goal = raw_obs[GOAL_SLICE] + self._goal_offset
            observation[GOAL_KEY] = np.concatenate([goal, object_position(self._env)]) if self.object_state else goal
        return observation

    def render(self) -> np.ndarray:
        """The current frame (H, W, 3) uint8, as the observation shows it."""
        self._ensure_env()
        return self._frame_cache.frame_or_draw(self._env.data, self._draw)

    def _draw(self) -> np.ndarray:
        return super().render()
