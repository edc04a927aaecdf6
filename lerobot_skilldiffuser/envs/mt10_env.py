"""The gym env behind `--env.type=mt10`: lerobot's Meta-World env, built by our renderer."""

from lerobot.envs.metaworld import MetaworldEnv

from .mt10_rendering import make_env
from .mt10_tasks import Instructions, instruction


class MT10Env(MetaworldEnv):
    """lerobot's Meta-World gym env with the paper's instruction, any frame size and fast rendering.

    Everything else (reset seeding, the corner2 flip, `agent_pos`, success and termination) is
    lerobot's; only the underlying metaworld env is built by `lerobot_skilldiffuser.envs.mt10_rendering`,
    as the MT10 converter builds it.
    """

    def __init__(
        self, task: str, image_size: int, episode_length: int, instructions: Instructions, fast_rendering: bool
    ):
        super().__init__(
            task=task, obs_type="pixels_agent_pos", observation_width=image_size, observation_height=image_size
        )
        self.image_size = image_size
        self.fast_rendering = fast_rendering
        self.task_description = instruction(self.task, instructions)
        self._max_episode_steps = episode_length

    def _ensure_env(self) -> None:
        if self._env is None:
            self._env = make_env(self.task, self.image_size, self.fast_rendering)
