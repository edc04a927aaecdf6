"""Meta-World MT10 with the paper's protocol, as `lerobot-eval --env.type=mt10`.

    lerobot-eval --policy.path=DIR_OR_REPO --env.type=mt10 --env.task=mt10 --eval.n_episodes=3

Compared with lerobot's own `--env.type=metaworld`:
- `--env.task=mt10` is the MT10 group (the ten tasks, each its own lerobot task and group); a
  comma list of task names also works;
- `task_description` is the paper's Table 8 instruction (`--env.instructions=paper`, the default)
  or lerobot's (`--env.instructions=lerobot`);
- frames are `--env.image_size` pixels square (default 128, what `skilldiffuser-convert mt10`
  records) and rendered without shadows or multisampling (`--env.fast_rendering=true`), several
  times faster on a CPU (`--env.multisampling=true` keeps the multisampling and
  `--env.supersampling=K` averages frames drawn K times larger, by default as many times as keep them
  within 128 px, 4x at 32 px: as the converter's options);
- episodes last at most `--env.episode_length` steps;
- with `--env.goal_state=true`, observations also carry `environment_state`: the task's goal
  position (Meta-World's observation[36:39]; `skilldiffuser-convert mt10` records it by default),
  and `--env.goal_noise=S` offsets it by a Gaussian error of S meters on each axis, drawn once per
  episode (a goal known only as precisely as a perception would estimate it), and with
  `--env.object_state=true` the task's object's position follows it (the converter's
  `--object_state=true`);
Frames, camera, flip and `agent_pos` are those of the converter: both build their envs in
`lerobot_skilldiffuser.envs.mt10_rendering`. This module stays light (no metaworld import), because
lerobot imports the plugin at the start of every run.
"""

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, _make_vec_env_cls
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE

from .mt10_tasks import (
    ACTION_DIM,
    AGENT_POS_DIM,
    FPS,
    MAX_EPISODE_STEPS,
    Instructions,
    default_supersampling,
    environment_state_dim,
    parse_tasks,
)

MT10_GROUP = "mt10"


@EnvConfig.register_subclass("mt10")
@dataclass
class MT10EnvConfig(EnvConfig):
    # "mt10" for the ten MT10 tasks, or a comma list of Meta-World v3 task names.
    task: str = MT10_GROUP
    fps: int = FPS
    # Steps before an episode is cut (Meta-World stops at 500).
    episode_length: int = MAX_EPISODE_STEPS
    # Square frame size, as recorded by `skilldiffuser-convert mt10 --image_size`.
    image_size: int = 128
    # Instructions fed to the policy: the paper's Table 8 ("paper") or lerobot's ("lerobot").
    instructions: Instructions = "paper"
    # Render without the shadow map and multisampling (several times faster on a CPU).
    fast_rendering: bool = True
    # With fast_rendering, keep the scene's 4x multisampling (as the converter's --multisampling).
    multisampling: bool = False
    # Draw frames at this many times image_size and average them down (as the converter's --supersampling);
    # unset: the converter's default, the largest factor that stays within SUPERSAMPLED_RENDER_SIZE (4 at 32 px).
    supersampling: int | None = None
    # Also observe `environment_state`: the task's goal position (x, y, z), as the converter's --goal_state.
    goal_state: bool = False
    # With goal_state, add to the observed goal an offset drawn once per episode from a Gaussian of this
    # standard deviation on each axis, in meters (0: the true goal). Success is still judged on the true goal.
    goal_noise: float = 0.0
    # With goal_state, observe after the goal the task's object's position, as the converter's
    # --object_state (a policy trained on such data that embeds the recorded state, not its estimate).
    object_state: bool = False
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "pixels": OBS_IMAGE,
            "environment_state": OBS_ENV_STATE,
        }
    )

    def __post_init__(self):
        if not 1 <= self.episode_length <= MAX_EPISODE_STEPS:
            raise ValueError(f"`episode_length` must be in [1, {MAX_EPISODE_STEPS}]. Got {self.episode_length=}")
        if self.image_size < 1:
            raise ValueError(f"`image_size` must be positive. Got {self.image_size=}")
        if self.supersampling is None:
            self.supersampling = default_supersampling(self.image_size)
        if self.supersampling < 1:
            raise ValueError(f"`supersampling` must be positive. Got {self.supersampling=}")
        if self.goal_noise < 0:
            raise ValueError(f"`goal_noise` must be at least 0. Got {self.goal_noise=}")
        if self.goal_noise > 0 and not self.goal_state:
            raise ValueError("`goal_noise` perturbs the observed goal: it needs `goal_state=true`")
        if self.object_state and not self.goal_state:
            raise ValueError("`object_state` observes the object after the goal: it needs `goal_state=true`")
        self.tasks()  # validates the task list
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(AGENT_POS_DIM,))
        self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
        if self.goal_state:
            shape = (environment_state_dim(self.object_state),)
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=shape)

    def tasks(self) -> list[str]:
        return parse_tasks(self.task, MT10_GROUP)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "image_size": self.image_size,
            "episode_length": self.episode_length,
            "instructions": self.instructions,
            "fast_rendering": self.fast_rendering,
            "multisampling": self.multisampling,
            "supersampling": self.supersampling,
            "goal_state": self.goal_state,
            "goal_noise": self.goal_noise,
            "object_state": self.object_state,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """One lerobot task (and task group) per MT10 task, each with `n_envs` parallel envs."""
        from .mt10_env import MT10Env  # imports metaworld: only when envs are made

        env_cls = _make_vec_env_cls(use_async_envs, n_envs)
        kwargs = self.gym_kwargs
        return {
            task: {0: env_cls([lambda task=task: MT10Env(task=task, **kwargs) for _ in range(n_envs)])}
            for task in self.tasks()
        }
