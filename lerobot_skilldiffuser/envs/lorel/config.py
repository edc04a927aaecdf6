"""The rebuilt LOReL Sawyer tabletop as `lerobot-eval --env.type=lorel`.

    lerobot-eval --policy.path=DIR_OR_REPO --env.type=lorel --env.task=seen --eval.n_episodes=10
    lerobot-eval --policy.path=DIR_OR_REPO --env.type=lorel --env.task=all
    lerobot-eval --policy.path=DIR_OR_REPO --env.type=lorel --env.task="composition,close drawer"

`--env.task` is a suite (`seen`, the default; `unseen_verb`, `unseen_noun`, `unseen_both`,
`human`, `all`, `composition`) or a comma list of suites and instructions. Every instruction is
its own lerobot task; the task group is its suite, so `eval_info.json` has `per_task` entries
(task id = position in the suite, see `lerobot_skilldiffuser.envs.lorel.tasks`) and one
`per_group` entry per suite. Observations map to `observation.image` (64x64 `cam0`) and
`observation.state` (the 15-d qpos), the names and shapes `skilldiffuser-convert lorel` writes.
This module stays light (no MuJoCo import), because lerobot imports the plugin at the start of
every run.
"""

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, _make_vec_env_cls
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from ..gl import default_to_headless_gl
from .data_format import ACTION_DIM, FPS, IMAGE_SIZE, STATE_DIM
from .tasks import DEFAULT_SUITE, EvalTask, parse_suites


@EnvConfig.register_subclass("lorel")
@dataclass
class LorelEnvConfig(EnvConfig):
    # A suite name, or a comma list of suite names and instructions.
    task: str = DEFAULT_SUITE
    fps: int = FPS
    # Steps before an episode is cut; unset: 20, and 40 for the composition tasks.
    episode_length: int | None = None
    # Render without the shadow map and multisampling (about 8x faster on a CPU, less faithful).
    fast_rendering: bool = False
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(IMAGE_SIZE, IMAGE_SIZE, 3)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
    )

    def __post_init__(self):
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"`episode_length` must be positive. Got {self.episode_length=}")
        self.task_groups()  # validates the task list

    def task_groups(self) -> dict[str, list[EvalTask]]:
        return parse_suites(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {"fast_rendering": self.fast_rendering, "episode_length": self.episode_length}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{suite: {position in the suite: `n_envs` parallel envs of that instruction}}."""
        default_to_headless_gl()
        from .env import LorelEnv  # imports MuJoCo: only when envs are made, after the GL default

        env_cls = _make_vec_env_cls(use_async_envs, n_envs)
        kwargs = self.gym_kwargs
        return {
            group: {
                task_id: env_cls([lambda task=task: LorelEnv(task=task, **kwargs) for _ in range(n_envs)])
                for task_id, task in enumerate(tasks)
            }
            for group, tasks in self.task_groups().items()
        }
