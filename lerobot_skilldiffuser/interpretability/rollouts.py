"""Forced-skill rollouts: what one skill does from the same reset states, and which detectors fire.

Envs come from lerobot's own factory (`make_env`), so every registered `--env.type` works:
lerobot's `metaworld` and the types that plugins register. Each env of the factory's
{task group: {task id: vector env}} is rolled out with one sub-env per reset state, seeded
`seed`, `seed + 1`, ..., the same states for every skill. The policy plans with the forced skill
at every replanning; the rollout lasts `plans` plans, or the whole episode.

A detector is an entry of the env's step `info`: by default every key ending in `success`
(lerobot's `is_success`; Meta-World's own `success` and `grasp_success`). A detector fires in an
episode when it is true at any step before the episode ends.
"""

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import close_envs, preprocess_observation
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_IMAGE
from lerobot.utils.random_utils import set_seed

from ..modeling_skilldiffuser import TASK, SkillDiffuserPolicy
from .errors import SkillsToolError

DETECTOR_SUFFIX = "success"
# Where gymnasium's vector envs put the last observation and info of an episode they reset in the same step.
FINAL_OBSERVATION = "final_obs"
FINAL_INFO = "final_info"


@dataclass
class ForcedSkillEpisode:
    """One reset state rolled out with a forced skill."""

    task_group: str
    task_id: int
    instruction: str
    seed: int
    # Env steps taken before the episode ended or the rollout stopped.
    steps: int
    episode_ended: bool
    detectors_reported: list[str]
    detectors_fired: list[str]
    # Env step of each frame of `frames`; an episode that ended earlier shows its last frame.
    frame_steps: list[int]
    frames: np.ndarray  # (len(frame_steps), H, W, 3) uint8, the first camera


def forced_skill_rollouts(
    policy: SkillDiffuserPolicy,
    preprocessor: PolicyProcessorPipeline,
    postprocessor: PolicyProcessorPipeline,
    env_cfg: EnvConfig,
    skills: list[int],
    resets: int,
    plans: int | None,
    strip_frames: int,
    seed: int,
    detectors: list[str] | None = None,
) -> dict[int, list[ForcedSkillEpisode]]:
    """Roll out every skill of `skills` from `resets` reset states of every env of `env_cfg`.

    Args:
        plans: plans per rollout, each of `replan_every` steps; None runs the whole episode.
        strip_frames: frames kept per episode, evenly spaced from the reset to the last step.
        detectors: info keys to report; None reports every key ending in "success".
    Returns:
        The episodes of each skill, task by task and reset by reset.
    """
    envs = make_env(env_cfg, n_envs=resets)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg, policy.config)
    rollout = _ForcedSkillRollout(
        policy, preprocessor, postprocessor, env_preprocessor, env_postprocessor, detectors
    )
    policy.eval()
    try:
        return {
            skill: [
                episode
                for task_group, task_envs in envs.items()
                for task_id, env in task_envs.items()
                for episode in rollout.run(env, task_group, task_id, skill, plans, strip_frames, seed)
            ]
            for skill in skills
        }
    finally:
        close_envs(envs)


@dataclass
class _ForcedSkillRollout:
    policy: SkillDiffuserPolicy
    preprocessor: PolicyProcessorPipeline
    postprocessor: PolicyProcessorPipeline
    env_preprocessor: PolicyProcessorPipeline
    env_postprocessor: PolicyProcessorPipeline
    detectors: list[str] | None

    @torch.no_grad()
    def run(
        self,
        env: gym.vector.VectorEnv,
        task_group: str,
        task_id: int,
        skill: int,
        plans: int | None,
        strip_frames: int,
        seed: int,
    ) -> list[ForcedSkillEpisode]:
        """One batch of reset states (one per sub-env) rolled out with `skill` forced."""
        num_envs = env.num_envs
        if plans is None:
            steps = int(env.call("_max_episode_steps")[0])
        else:
            steps = plans * self.policy.config.replan_every
        frame_steps = np.linspace(0, steps, min(strip_frames, steps + 1)).round().astype(int).tolist()
        seeds = [seed + i for i in range(num_envs)]
        set_seed(seed)  # the same planning noise for every skill
        self.policy.reset()
        raw_observation, _ = env.reset(seed=seeds)
        observation = preprocess_observation(raw_observation)  # lerobot keys, (num_envs, ...) tensors
        instructions = _instructions(env)
        skill_index = torch.full((num_envs,), skill, dtype=torch.long)
        last_frame = _camera_frames(observation)  # (num_envs, H, W, 3)
        strip = [last_frame.copy()]
        alive = np.ones(num_envs, dtype=bool)
        taken = np.zeros(num_envs, dtype=int)
        reported: set[str] = set()
        fired: dict[str, np.ndarray] = {}
        for step in range(1, steps + 1):
            batch = self.env_preprocessor({**observation, TASK: instructions})
            action = self.policy.select_action(self.preprocessor(batch), skill_index=skill_index)
            action = self.postprocessor(action)
            action = self.env_postprocessor({ACTION: action})[ACTION]
            raw_observation, _, terminated, truncated, info = env.step(action.cpu().numpy())
            observation = preprocess_observation(raw_observation)
            ended = np.asarray(terminated | truncated)
            taken += alive
            # With same-step autoreset, an ended episode's last info and observation are set aside.
            for source in (info, info.get(FINAL_INFO, {})):
                for key, hits in self._detector_hits(source, num_envs).items():
                    reported.add(key)
                    fired[key] = fired.get(key, np.zeros(num_envs, dtype=bool)) | (hits & alive)
            frame = _camera_frames(observation)
            if FINAL_OBSERVATION in info:
                for i in np.flatnonzero(ended & alive):
                    frame[i] = _camera_frames(preprocess_observation(info[FINAL_OBSERVATION][i]))[0]
            last_frame[alive] = frame[alive]
            alive &= ~ended
            if step in frame_steps:
                strip.append(last_frame.copy())
            if not alive.any():
                break
        strip += [last_frame.copy()] * (len(frame_steps) - len(strip))  # every episode ended early
        frames = np.stack(strip, axis=1)  # (num_envs, len(frame_steps), H, W, 3)
        return [
            ForcedSkillEpisode(
                task_group=task_group,
                task_id=task_id,
                instruction=instructions[i],
                seed=seeds[i],
                steps=int(taken[i]),
                episode_ended=not alive[i],
                detectors_reported=sorted(reported),
                detectors_fired=sorted(key for key, hits in fired.items() if hits[i]),
                frame_steps=frame_steps,
                frames=frames[i],
            )
            for i in range(num_envs)
        ]

    def _detector_hits(self, info: dict, num_envs: int) -> dict[str, np.ndarray]:
        """Detector key -> (num_envs,) bool: true where the sub-env reports it and it holds."""
        if self.detectors is not None:
            keys = [key for key in self.detectors if key in info]
        else:
            keys = [key for key in info if key.endswith(DETECTOR_SUFFIX) and not key.startswith("_")]
        present = {key: np.asarray(info.get(f"_{key}", np.ones(num_envs)), dtype=bool) for key in keys}
        return {key: present[key] & np.asarray(info[key]).astype(bool) for key in keys}


def _instructions(env: gym.vector.VectorEnv) -> list[str]:
    """The instruction of each sub-env, found as `lerobot-eval` finds it."""
    for attribute in ("task_description", "task"):
        try:
            return [str(text) for text in env.call(attribute)]
        except (AttributeError, NotImplementedError):
            continue
    raise SkillsToolError(
        "the env exposes neither `task_description` nor `task`: the skill predictor needs an instruction"
    )


def _camera_frames(observation: dict[str, torch.Tensor]) -> np.ndarray:
    """The first camera of preprocessed env observations as (num_envs, H, W, 3) uint8."""
    cameras = sorted(key for key in observation if key.startswith(OBS_IMAGE))
    if not cameras:
        raise SkillsToolError(f"the env observations have no camera image; keys: {sorted(observation)}")
    frames = (observation[cameras[0]].clamp(0, 1) * 255).round().to(torch.uint8)  # (num_envs, 3, H, W)
    return frames.permute(0, 2, 3, 1).numpy()
