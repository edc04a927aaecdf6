"""Scripted-expert rollouts for one MT10 episode slot, run in worker processes.

Each slot (task, slot index) tries up to `max_attempts` rollouts; attempt a of slot s of task t
uses the env seed `rollout_seed(seed, t, s, a)`, so the collected data depend on `--seed` only,
not on how many workers share the slots or in which order they finish. This module imports
neither lerobot nor torch.
"""

import warnings
from dataclasses import dataclass

import numpy as np
from metaworld.policies.policy import Policy
from metaworld.sawyer_xyz_env import SawyerXYZEnv

from lerobot_skilldiffuser.envs.mt10_rendering import object_position, observe, reset_env

ACTION_LOW, ACTION_HIGH = -1.0, 1.0  # metaworld's and lerobot's action space


@dataclass(frozen=True)
class SlotSpec:
    task: str
    task_index: int  # the task's position in MT10, part of its rollout seeds
    slot: int
    seed: int  # the run's --seed
    expert: type[Policy]
    max_steps: int
    max_attempts: int
    keep_failed: bool
    action_noise: float  # std of the Gaussian noise added to each executed action; 0 for none


@dataclass
class Episode:
    seed: int
    success: bool
    images: np.ndarray  # (T, H, W, 3) uint8, the frame before each action
    states: np.ndarray  # (T, 4) float32, agent_pos before each action
    goals: np.ndarray  # (T, 3) float32, the task's goal position before each action
    objects: np.ndarray  # (T, 3) float32, the task's object's position before each action
    actions: np.ndarray  # (T, 4) float32, in [-1, 1]


@dataclass
class SlotResult:
    spec: SlotSpec
    attempts: int
    successes: int
    episode: Episode | None  # None when every attempt failed


def rollout_seed(seed: int, task_index: int, slot: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, task_index, slot, attempt]).generate_state(1)[0])


def run_expert(env: SawyerXYZEnv, expert: Policy, seed: int, max_steps: int, action_noise: float = 0.0) -> Episode:
    """One rollout from reset(seed), until the task succeeds or `max_steps` (<= 500) actions were taken.

    With `action_noise`, the env executes each expert action plus Gaussian noise of that std (drawn
    from `seed`, clipped to the action space), while the episode records the expert's own action: the
    demos then also show how the expert comes back from states off its own path (DART, Laskey et al.,
    2017), which a policy's closed loop reaches and noiseless demos never show.
    """
    noise = np.random.default_rng(seed)
    raw_observation = reset_env(env, seed)
    images, states, goals, objects, actions = [], [], [], [], []
    success = False
    for _ in range(max_steps):
        observation = observe(env, raw_observation)
        # The env clips both the hand motion and the gripper command to [-1, 1] anyway.
        action = np.clip(expert.get_action(raw_observation), ACTION_LOW, ACTION_HIGH).astype(np.float32)
        images.append(observation.image)
        states.append(observation.agent_pos)
        goals.append(observation.goal)
        objects.append(object_position(env))
        actions.append(action)
        if action_noise > 0:
            executed = action + noise.normal(0.0, action_noise, action.shape)
            executed = np.clip(executed, ACTION_LOW, ACTION_HIGH).astype(np.float32)
        else:
            executed = action
        raw_observation, _, _, _, info = env.step(executed)
        success = bool(info["success"])
        if success:
            break
    return Episode(
        seed, success, np.stack(images), np.stack(states), np.stack(goals), np.stack(objects), np.stack(actions)
    )


def collect_slot(spec: SlotSpec, env: SawyerXYZEnv) -> SlotResult:
    """Roll out the expert in `env` (spec.task's) until one rollout succeeds (or, with keep_failed, once)."""
    expert = spec.expert()
    with warnings.catch_warnings():
        # Experts warn whenever an action exceeds [-1, 1]; run_expert clips them, as the env would.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        for attempt in range(spec.max_attempts):
            seed = rollout_seed(spec.seed, spec.task_index, spec.slot, attempt)
            episode = run_expert(env, expert, seed, spec.max_steps, spec.action_noise)
            if episode.success or spec.keep_failed:
                return SlotResult(spec, attempts=attempt + 1, successes=int(episode.success), episode=episode)
    return SlotResult(spec, attempts=spec.max_attempts, successes=0, episode=None)
