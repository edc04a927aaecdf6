"""Evaluation envs: lerobot's own Meta-World env and our `mt10` env, through lerobot's rollout loop."""

import mujoco
import numpy as np
import pytest
import torch
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.metaworld import TASK_DESCRIPTIONS
from lerobot.scripts.lerobot_eval import rollout

from lerobot_skilldiffuser.envs.mt10 import MT10EnvConfig
from lerobot_skilldiffuser.envs.mt10_rendering import make_env as make_metaworld_env
from lerobot_skilldiffuser.envs.mt10_rendering import object_position, observe, reset_env
from lerobot_skilldiffuser.envs.mt10_tasks import GOAL_DIM, MT10_TASKS, OBJECT_DIM, PAPER_INSTRUCTIONS
from tiny_setup import untrained_env_policy

ROLLOUT_STEPS = 3
TASK = "reach-v3"


def short_rollout(env_cfg: EnvConfig, policy, preprocessor, postprocessor, n_envs: int = 1) -> dict:
    vec_env = make_env(env_cfg, n_envs=n_envs)[TASK][0]
    vec_env.set_attr("_max_episode_steps", ROLLOUT_STEPS)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg, policy.config)
    try:
        seeds = list(range(n_envs))
        return rollout(vec_env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, seeds=seeds)
    finally:
        vec_env.close()


def test_lerobot_metaworld_env_runs_on_480px_frames_and_feeds_its_description(text_encoder):
    policy, preprocessor, postprocessor = untrained_env_policy(text_encoder, image_size=480, state_dim=4, action_dim=4)
    env_cfg = EnvConfig.get_choice_class("metaworld")(task=TASK)
    episode = short_rollout(env_cfg, policy, preprocessor, postprocessor)
    assert episode["action"].shape == (1, ROLLOUT_STEPS, 4)
    assert set(policy.model.text_encoder._cache) == {TASK_DESCRIPTIONS[TASK]}


def test_mt10_env_feeds_the_paper_instruction(text_encoder):
    policy, preprocessor, postprocessor = untrained_env_policy(text_encoder, image_size=32, state_dim=4, action_dim=4)
    env_cfg = EnvConfig.get_choice_class("mt10")(task=TASK, image_size=32)
    episode = short_rollout(env_cfg, policy, preprocessor, postprocessor)
    assert episode["action"].shape == (1, ROLLOUT_STEPS, 4)
    assert set(policy.model.text_encoder._cache) == {PAPER_INSTRUCTIONS[TASK]}


def test_batched_evaluation_plans_for_each_mt10_env(text_encoder):
    """`lerobot-eval --eval.batch_size=3`: three vectorized envs, one plan per env in one batch."""
    policy, preprocessor, postprocessor = untrained_env_policy(text_encoder, image_size=32, state_dim=4, action_dim=4)
    env_cfg = EnvConfig.get_choice_class("mt10")(task=TASK, image_size=32)
    episode = short_rollout(env_cfg, policy, preprocessor, postprocessor, n_envs=3)
    assert episode["action"].shape == (3, ROLLOUT_STEPS, 4)
    first_actions = episode["action"][:, 0]  # each env reset from its own seed: its own plan
    assert not torch.allclose(first_actions[0], first_actions[1])
    assert not torch.allclose(first_actions[1], first_actions[2])


@pytest.mark.parametrize("rendering", [{}, {"multisampling": True, "supersampling": 1}, {"supersampling": 2}])
def test_mt10_env_frames_match_the_converter(rendering):
    image_size, seed = 32, 3
    env_cfg = MT10EnvConfig(task=TASK, image_size=image_size, **rendering)
    env = env_cfg.create_envs(n_envs=1)[TASK][0]
    observation, _ = env.reset(seed=seed)
    env.close()
    # Unset, both supersample 32 px frames 4x (the converter's side: test_convert_mt10).
    reference_env = make_metaworld_env(TASK, image_size, **{"supersampling": 4, **rendering})
    reference = observe(reference_env, reset_env(reference_env, seed))
    reference_env.close()
    assert observation["pixels"].shape == (1, image_size, image_size, 3)
    np.testing.assert_array_equal(observation["pixels"][0], reference.image)
    np.testing.assert_allclose(observation["agent_pos"][0], reference.agent_pos, rtol=1e-6)


def test_mt10_env_first_frame_shows_the_scene_the_reset_made():
    # metaworld's reset places the objects and the goal without recomputing the scene's kinematics:
    # a frame rendered right then would draw them where they were (the drawer most visibly).
    task = "drawer-open-v3"
    vec_env = MT10EnvConfig(task=task, image_size=32).create_envs(n_envs=1)[task][0]
    observation, _ = vec_env.reset(seed=5)
    metaworld_env = vec_env.envs[0]._env
    mujoco.mj_forward(metaworld_env.model, metaworld_env.data)  # recomputed: what the state looks like
    recomputed = np.flip(metaworld_env.render(), (0, 1))
    vec_env.close()
    np.testing.assert_array_equal(observation["pixels"][0], recomputed)


def test_mt10_env_render_gives_the_observed_frame_and_draws_only_a_moved_scene():
    # lerobot-eval renders every step of the episodes it records, after the observation drew that frame.
    vec_env = MT10EnvConfig(task=TASK, image_size=32).create_envs(n_envs=1)[TASK][0]
    env = vec_env.envs[0]
    env.reset(seed=3)
    metaworld_env = env._env
    draws = []
    draw = metaworld_env.render
    metaworld_env.render = lambda: draws.append(1) or draw()
    try:
        observation, *_ = env.step(np.ones(4, dtype=np.float32))
        drawn_by_the_step = len(draws)
        frame = env.render()
        assert len(draws) == drawn_by_the_step  # the step's frame, not drawn again
        np.testing.assert_array_equal(frame, observation["pixels"])
        np.testing.assert_array_equal(frame, np.flip(draw(), (0, 1)))  # and the scene as it is
        metaworld_env.data.qpos[:7] += 0.3  # the arm moved without a step
        mujoco.mj_forward(metaworld_env.model, metaworld_env.data)
        moved = env.render()
        assert len(draws) == drawn_by_the_step + 1
        assert not np.array_equal(moved, frame)
        np.testing.assert_array_equal(moved, np.flip(draw(), (0, 1)))
    finally:
        vec_env.close()


def test_mt10_env_observes_the_goal_when_asked(text_encoder):
    seed = 3
    env_cfg = MT10EnvConfig(task=TASK, image_size=32, goal_state=True)
    env = env_cfg.create_envs(n_envs=1)[TASK][0]
    observation, _ = env.reset(seed=seed)
    env.close()
    reference_env = make_metaworld_env(TASK, 32)
    reference = observe(reference_env, reset_env(reference_env, seed))
    reference_env.close()
    np.testing.assert_allclose(observation["environment_state"][0], reference.goal, rtol=1e-6)
    assert env_cfg.features["environment_state"].shape == (GOAL_DIM,)
    assert "environment_state" not in MT10EnvConfig(task=TASK).features
    # A policy that reads the goal rolls out through lerobot's loop (it refuses batches without the goal).
    policy, preprocessor, postprocessor = untrained_env_policy(
        text_encoder, image_size=32, state_dim=4, action_dim=4, goal_dim=GOAL_DIM
    )
    episode = short_rollout(env_cfg, policy, preprocessor, postprocessor)
    assert episode["action"].shape == (1, ROLLOUT_STEPS, 4)


def test_mt10_env_observes_the_objects_position_after_the_goal_when_asked():
    task, seed = "drawer-open-v3", 3  # metaworld's own reset observes its handle where it stood before
    action = np.full(4, 0.5)
    env_cfg = MT10EnvConfig(task=task, image_size=32, goal_state=True, object_state=True)
    env = env_cfg.create_envs(n_envs=1)[task][0]
    try:
        first, _ = env.reset(seed=[seed])
        later = env.step(action[None])[0]
    finally:
        env.close()
    reference_env = make_metaworld_env(task, 32)
    stale = reset_env(reference_env, seed)[4:7]
    start = object_position(reference_env)
    moved = reference_env.step(action)[0][4:7]  # metaworld's own observation after the same step
    reference_env.close()
    assert env_cfg.features["environment_state"].shape == (GOAL_DIM + OBJECT_DIM,)
    np.testing.assert_allclose(first["environment_state"][0, GOAL_DIM:], start, rtol=1e-6)
    assert np.abs(stale - start).max() > 0.01
    np.testing.assert_allclose(later["environment_state"][0, GOAL_DIM:], moved, rtol=1e-6)
    np.testing.assert_array_equal(later["environment_state"][0, :GOAL_DIM], first["environment_state"][0, :GOAL_DIM])
    with pytest.raises(ValueError, match="`object_state` observes the object after the goal"):
        MT10EnvConfig(task=task, object_state=True)


def test_a_policy_that_estimates_the_goal_rolls_out_where_the_env_does_not_observe_it(text_encoder):
    policy, preprocessor, postprocessor = untrained_env_policy(
        text_encoder, image_size=32, state_dim=4, action_dim=4, goal_dim=GOAL_DIM, estimate_goal=True
    )
    estimates = []
    policy.model.env_state_estimator.register_forward_hook(lambda _module, _args, output: estimates.append(output))
    env_cfg = MT10EnvConfig(task=TASK, image_size=32)  # no goal observed
    episode = short_rollout(env_cfg, policy, preprocessor, postprocessor)
    assert episode["action"].shape == (1, ROLLOUT_STEPS, 4)
    assert len(estimates) >= 1 and estimates[0].shape == (1, GOAL_DIM)


def test_mt10_env_goal_noise_offsets_the_observed_goal_once_per_episode():
    noise, seed = 0.03, 3
    env_cfg = MT10EnvConfig(task=TASK, image_size=32, goal_state=True, goal_noise=noise)
    env = env_cfg.create_envs(n_envs=1)[TASK][0]
    offsets = []
    try:
        for episode_seed in (seed, seed, seed + 1):
            observation, _ = env.reset(seed=[episode_seed])
            true_goal = env.call("_env")[0]._get_pos_goal()
            first = observation["environment_state"][0] - true_goal
            observation, *_ = env.step(np.zeros((1, 4)))
            np.testing.assert_allclose(observation["environment_state"][0] - true_goal, first, atol=1e-9)
            offsets.append(first)
    finally:
        env.close()
    np.testing.assert_array_equal(offsets[0], offsets[1])  # the reset's seed draws the offset
    assert not np.allclose(offsets[1], offsets[2])
    assert 0 < np.abs(offsets[2]).max() < 6 * noise
    with pytest.raises(ValueError, match="goal_noise"):
        MT10EnvConfig(task=TASK, goal_state=True, goal_noise=-0.01)
    with pytest.raises(ValueError, match="needs `goal_state=true`"):
        MT10EnvConfig(task=TASK, goal_noise=0.01)


def test_mt10_env_config_groups_and_options():
    config = MT10EnvConfig()
    assert config.tasks() == list(MT10_TASKS) and len(MT10_TASKS) == 10
    assert config.features["pixels"].shape == (128, 128, 3)
    lerobot_wording = MT10EnvConfig(task=TASK, instructions="lerobot", episode_length=7)
    env = lerobot_wording.create_envs(n_envs=1)[TASK][0]
    assert env.call("task_description") == (TASK_DESCRIPTIONS[TASK],)
    assert env.call("_max_episode_steps") == (7,)
    env.close()
    with pytest.raises(ValueError, match="unknown MT10 task"):
        MT10EnvConfig(task="reach-v3,assembly-v3")
    with pytest.raises(ValueError, match="episode_length"):
        MT10EnvConfig(episode_length=501)
