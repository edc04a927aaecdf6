"""benchmarks/probe_expert_agreement.py: on-policy agreement with metaworld's scripted expert."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_skilldiffuser.envs.mt10_rendering import make_env, observe, reset_env
from tiny_setup import IMAGE_KEY, load_benchmark, save_checkpoint, untrained_env_policy

TASK = "reach-v3"
IMAGE_SIZE = 32
SEEDS = [3, 4]
REACH_GAIN = 5.0  # metaworld's reach-v3 expert: clip(5 * (goal - hand), -1, 1)
SUCCESS_RADIUS_M = 0.05


@pytest.fixture(scope="module")
def probe():
    return load_benchmark("probe_expert_agreement")


def reach_goals(seeds: list[int]) -> np.ndarray:
    """(len(seeds), 3) reach-v3's goal of each reset seed, read from envs of our own."""
    goals = []
    for seed in seeds:
        env = make_env(TASK, IMAGE_SIZE)
        reset_env(env, seed)
        goals.append(env._target_pos.copy())
        env.close()
    return np.stack(goals)


def test_the_expert_itself_agrees_and_succeeds(probe):
    """An actor that moves as reach's expert does (it is told the goals): cosine 1, every episode solved."""
    goals = reach_goals(SEEDS)

    def expert_like(images, states, _goals):
        motion = np.clip(REACH_GAIN * (goals - states[:, :3]), -1.0, 1.0)
        return np.concatenate([motion, np.zeros((len(states), 1))], axis=1)

    episodes = probe.rollouts(expert_like, TASK, IMAGE_SIZE, SEEDS, max_steps=150)
    summary = probe.summarize(episodes, [0, 7, 150])
    assert summary["success_rate"] == 1.0
    assert summary["closest_approach_median"] <= SUCCESS_RADIUS_M
    assert all(row["cosine"] > 0.99 for row in summary["windows"])
    assert all(len(e.distances) < 150 for e in episodes)  # episodes end at success


def test_with_the_expert_driving_a_still_policy_is_asked_but_not_executed(probe):
    still = lambda images, states, goals: np.zeros((len(states), 4))  # noqa: E731
    episodes = probe.rollouts(still, TASK, IMAGE_SIZE, SEEDS, max_steps=150, expert_drives=True)
    summary = probe.summarize(episodes, [0, 150])
    assert summary["success_rate"] == 1.0  # the expert solved every episode
    assert summary["windows"][0]["policy_norm"] == 0.0 and summary["windows"][0]["cosine"] == 0.0
    report = probe.format_report(summary, TASK, "seeds 3+", expert_drives=True)
    assert report.startswith("reach-v3, 2 episodes from seeds 3+, the expert's actions executed: success 100%")


def test_a_still_policy_does_not_agree(probe):
    still = lambda images, states, goals: np.zeros((len(states), 4))  # noqa: E731
    episodes = probe.rollouts(still, TASK, IMAGE_SIZE, SEEDS, max_steps=10)
    summary = probe.summarize(episodes, [0, 5, 10])
    assert summary["success_rate"] == 0.0
    for row in summary["windows"]:
        assert row["cosine"] == 0.0 and row["policy_norm"] == 0.0
        assert row["expert_norm"] > 0.5  # the expert would move toward the goal
    for episode in episodes:
        assert len(episode.distances) == 10
        assert np.ptp(episode.distances) < 5e-3  # the hand stayed about where it was (it settles by 1 mm)


def test_summary_windows_average_the_steps_they_hold(probe):
    expert = np.tile([1.0, 0.0, 0.0], (10, 1))
    policy = expert.copy()
    policy[:4] *= -1  # opposite for 4 steps, then the same
    long = probe.Episode(0, False, distances=np.linspace(1, 0.1, 10), policy_motion=policy, expert_motion=expert)
    short = probe.Episode(1, True, distances=np.full(3, 0.02), policy_motion=-expert[:3], expert_motion=expert[:3])
    summary = probe.summarize([long, short], [0, 4, 10, 20])
    first, second = summary["windows"]  # the last window holds no step and is left out
    assert first["steps"] == [0, 4] and first["episodes_running"] == 2 and first["cosine"] == pytest.approx(-1.0)
    assert second["episodes_running"] == 1 and second["cosine"] == pytest.approx(1.0)
    assert summary["success_rate"] == 0.5
    assert summary["closest_approach_median"] == pytest.approx((0.1 + 0.02) / 2)


def test_the_gripper_columns_compare_the_commands_and_count_the_steps_holding_the_object(probe):
    closing = lambda images, states, goals: np.tile([0.0, 0.0, 0.0, 1.0], (len(states), 1))  # noqa: E731
    episodes = probe.rollouts(closing, "pick-place-v3", IMAGE_SIZE, SEEDS, max_steps=6)
    (row,) = probe.summarize(episodes, [0, 6])["windows"]
    assert row["policy_gripper"] == 1.0
    assert row["expert_gripper"] <= 0.0  # far from the puck the expert does not close
    assert row["grasped"] == 0.0  # closed in the air, the fingers hold nothing
    report = probe.format_report(probe.summarize(episodes, [0, 6]), "pick-place-v3", "seeds 3+")
    assert "| policy gripper | expert gripper | object held |" in report and "| 1.00 |" in report
    held = probe.Episode(
        0, False, np.ones(4), np.ones((4, 3)), np.ones((4, 3)),
        policy_gripper=np.ones(4), expert_gripper=-np.ones(4), grasped=np.array([False, True, True, True]),
    )
    (row,) = probe.summarize([held], [0, 4])["windows"]
    assert (row["policy_gripper"], row["expert_gripper"], row["grasped"]) == (1.0, -1.0, 0.75)
    without = probe.Episode(0, False, np.ones(4), np.ones((4, 3)), np.ones((4, 3)))
    assert "grasped" not in probe.summarize([without], [0, 4])["windows"][0]


def test_rollouts_render_as_the_policy_was_trained(probe):
    """With --supersampling the actor sees the supersampled env's frames, not the plain ones."""
    seen = []

    def still(images, states, goals):
        seen.append(images)
        return np.zeros((len(states), 4))

    probe.rollouts(still, TASK, IMAGE_SIZE, SEEDS[:1], max_steps=1, supersampling=2)
    env = make_env(TASK, IMAGE_SIZE, supersampling=2)
    expected = observe(env, reset_env(env, SEEDS[0])).image
    plain = make_env(TASK, IMAGE_SIZE)
    np.testing.assert_array_equal(seen[0][0], expected)
    assert not np.array_equal(seen[0][0], observe(plain, reset_env(plain, SEEDS[0])).image)


def test_a_saved_checkpoint_is_probed_and_reported(probe, text_encoder, tmp_path):
    save_checkpoint(tmp_path, *untrained_env_policy(text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4))
    act, reset = probe.policy_actor(tmp_path, TASK, IMAGE_SIZE)
    reset()
    episodes = probe.rollouts(act, TASK, IMAGE_SIZE, SEEDS, max_steps=4)
    assert [e.policy_motion.shape for e in episodes] == [(4, 3), (4, 3)]
    assert np.abs(np.concatenate([e.policy_motion for e in episodes])).max() <= 1.0
    report = probe.format_report(probe.summarize(episodes, [0, 2, 4]), TASK, "seeds 3+")
    assert report.startswith("reach-v3, 2 episodes from seeds 3+: success 0%")
    assert report.count("\n| 0-2 |") == 1 and report.count("\n| 2-4 |") == 1


def test_summary_tracks_whether_the_goal_readout_stays_on_the_goal(probe):
    goal, steps = np.array([0.1, 0.8, 0.2]), 10
    hand = np.linspace([0.0, 0.6, 0.2], [0.1, 0.75, 0.2], steps)  # (T, 3) moving toward the goal
    estimates = np.concatenate([np.tile(goal, (5, 1)), hand[5:]])  # on the goal, then on the hand
    motion = np.ones((steps, 3))
    episode = probe.Episode(0, False, np.ones(steps), motion, motion, hand=hand, goal=goal, goal_estimates=estimates)
    first, second = probe.summarize([episode], [0, 5, 10])["windows"]
    assert first["readout_to_goal"] == 0.0 and first["readout_to_hand"] > 0.05
    assert second["readout_to_hand"] == 0.0 and second["readout_to_goal"] > 0.05
    report = probe.format_report(probe.summarize([episode], [0, 5, 10]), TASK, "seeds 0+")
    assert "read-out to goal (median) | read-out to hand (median) |" in report
    without = probe.Episode(0, False, np.ones(steps), motion, motion, hand=hand, goal=goal)
    assert "readout_to_goal" not in probe.summarize([without], [0, 10])["windows"][0]


def test_rollouts_record_the_goal_estimated_from_the_frames_acted_on(probe):
    acted_on, estimated_from = [], []

    def still(images, states, goals):
        acted_on.append(images)
        return np.zeros((len(states), 4))

    def estimate(images):
        estimated_from.append(images)
        return np.full((len(images), 3), float(len(estimated_from)))

    episodes = probe.rollouts(still, TASK, IMAGE_SIZE, SEEDS, max_steps=3, estimate_goal=estimate)
    for episode, goal in zip(episodes, reach_goals(SEEDS), strict=True):
        np.testing.assert_array_equal(episode.goal_estimates[:, 0], [1.0, 2.0, 3.0])  # one estimate per step
        np.testing.assert_allclose(episode.goal, goal)
        assert episode.hand.shape == (3, 3)
    assert all(np.array_equal(a, e) for a, e in zip(acted_on, estimated_from, strict=True))


def test_the_goal_readout_estimator_unnormalizes_the_checkpoints_readout(probe, text_encoder, tmp_path):
    low, high = 0.5, 1.5
    policy, preprocessor, postprocessor = untrained_env_policy(
        text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4, goal_dim=3, goal_readout=True, goal_range=(low, high)
    )
    save_checkpoint(tmp_path, policy, preprocessor, postprocessor)
    images = np.random.default_rng(0).integers(0, 256, (2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    frames = torch.from_numpy(images).permute(0, 3, 1, 2).float()[:, None] / 255
    with torch.no_grad():
        latents = policy.model.to_latent(policy.model.encode_states({IMAGE_KEY: frames}))  # (2, 1, hidden)
        normalized = policy.model.goal_readout_head(latents)
    expected = low + (normalized[:, 0].numpy() + 1) / 2 * (high - low)  # min-max [-1, 1] back to [low, high]
    np.testing.assert_allclose(probe.goal_readout_estimator(tmp_path)(images), expected, rtol=1e-5, atol=1e-6)
    plain = untrained_env_policy(text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4)
    plain_path = save_checkpoint(tmp_path / "plain", *plain)
    with pytest.raises(ValueError, match="reads no goal"):
        probe.goal_readout_estimator(plain_path)


def test_the_goal_estimator_of_a_checkpoint_that_estimates_its_state_reads_its_estimator(
    probe, text_encoder, tmp_path
):
    low, high = 0.5, 1.5
    policy, preprocessor, postprocessor = untrained_env_policy(  # the goal, then the object's position
        text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4, goal_dim=6, goal_range=(low, high), estimate_goal=True
    )
    save_checkpoint(tmp_path, policy, preprocessor, postprocessor)
    images = np.random.default_rng(0).integers(0, 256, (2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    frames = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255  # (2, 3, S, S)
    with torch.no_grad():
        normalized = policy.model.env_state_estimator({IMAGE_KEY: frames})  # (2, 6)
    expected = low + (normalized[:, :3].numpy() + 1) / 2 * (high - low)  # the goal only
    np.testing.assert_allclose(probe.goal_readout_estimator(tmp_path)(images), expected, rtol=1e-5, atol=1e-6)


def test_training_seeds_come_from_the_conversion_report(probe, tmp_path):
    episodes = [{"task": TASK, "seed": 11}, {"task": "drawer-open-v3", "seed": 12}, {"task": TASK, "seed": 13}]
    (tmp_path / "conversion_report.json").write_text(json.dumps({"episodes": episodes}))
    assert probe.training_seeds(tmp_path, TASK, episodes=5) == [11, 13]
    assert probe.training_seeds(tmp_path, TASK, episodes=1) == [11]
    with pytest.raises(ValueError, match="holds no episode of push-v3"):
        probe.training_seeds(tmp_path, "push-v3", episodes=1)
    with pytest.raises(FileNotFoundError, match="skilldiffuser-convert mt10"):
        probe.training_seeds(tmp_path / "missing", TASK, episodes=1)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({}, "Give the policy to probe"),
        ({"checkpoint": Path("x"), "task": "fly-v3"}, "No scripted expert"),
        ({"checkpoint": Path("x"), "episodes": 0}, "must be positive"),
        ({"checkpoint": Path("x"), "supersampling": 0}, "--supersampling must be positive"),
        ({"checkpoint": Path("x"), "windows": [0, 50, 7]}, "increasing"),
    ],
)
def test_bad_settings_are_refused(probe, overrides, message):
    with pytest.raises(ValueError, match=message):
        probe.ProbeConfig(**overrides)
