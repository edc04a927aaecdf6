"""`condition_on_episode_start`: the planner also conditioned on the latent of the episode's first frame."""

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_skilldiffuser.diagnostics import plan_quality
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from test_policy import BATCH, GOAL_DIM, goal_config, rollout_batch, training_batch
from tiny_setup import IMAGE_KEY, make_tiny_dataset, tiny_config


@pytest.fixture
def policy(text_encoder):
    torch.manual_seed(0)
    return SkillDiffuserPolicy(tiny_config(text_encoder, condition_on_episode_start=True))


def start_and_plan_batch(config, batch_size: int = BATCH) -> dict:
    """A training batch whose frames are the episode's first, then the history and plan."""
    batch = training_batch(config, batch_size)
    start = training_batch(config, batch_size)
    for key in config.observation_keys:
        batch[key] = torch.cat([start[key][:, :1], batch[key]], dim=1)
    return batch


def test_delta_indices_fetch_the_episode_start_first(text_encoder):
    config = tiny_config(text_encoder, n_obs_steps=2, condition_on_episode_start=True, episode_start_lookback=50)
    assert config.observation_delta_indices == [-50, -1, 0, 1, 2, 3]
    assert config.action_delta_indices == [0, 1, 2]
    with pytest.raises(ValueError, match="condition_on_current_state"):
        tiny_config(text_encoder, condition_on_episode_start=True, condition_on_current_state=False)
    with pytest.raises(ValueError, match="episode_start_lookback"):
        tiny_config(text_encoder, condition_on_episode_start=True, episode_start_lookback=0)


def test_lerobot_dataset_gives_each_sample_its_episodes_first_frame(tmp_path, text_encoder):
    root = make_tiny_dataset(tmp_path / "data", episodes=2, frames=10)
    config = tiny_config(text_encoder, condition_on_episode_start=True)
    delta_timestamps = resolve_delta_timestamps(config, LeRobotDatasetMetadata("local/tiny", root=root))
    dataset = LeRobotDataset("local/tiny", root=root, delta_timestamps=delta_timestamps)
    plain = LeRobotDataset("local/tiny", root=root)
    for index, first in [(0, 0), (7, 0), (13, 10), (16, 10)]:  # frames 0-9: episode 0, 10-19: episode 1
        frames = dataset[index][IMAGE_KEY]  # (1 + n_obs + H - 1, C, h, w)
        torch.testing.assert_close(frames[0], plain[first][IMAGE_KEY])
        torch.testing.assert_close(frames[1], plain[index][IMAGE_KEY])  # then the current frame


def test_the_diffusion_loss_trains_the_encoder_through_the_episode_start(policy):
    model = policy.model
    batch = start_and_plan_batch(policy.config)
    batch[IMAGE_KEY].requires_grad_(True)
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    start = model.episode_start_latent(model.episode_start_from_batch(batch))  # (B, hidden)
    latents = model.to_latent(model.encode_states(model.observations_from_batch(batch)))  # (B, H, hidden)
    skill = torch.randn(BATCH, policy.config.hidden_dim)
    diffusion_loss = model._diffusion_loss(latents.detach(), latents[:, 0].detach(), skill, None, start)
    (image_gradient,) = torch.autograd.grad(diffusion_loss, batch[IMAGE_KEY])
    assert image_gradient[:, 0].abs().sum() > 0  # through the episode's first frame alone
    timestep = torch.zeros(BATCH, dtype=torch.long)
    with pytest.raises(ValueError, match="episode_start"):
        model.planner(latents, timestep, skill, torch.ones(BATCH), latents[:, 0])


def test_a_batch_without_the_episode_start_frame_is_a_clear_error(policy):
    with pytest.raises(ValueError, match="episode's first frame"):
        policy.forward(training_batch(policy.config))


def test_the_plan_depends_on_the_episode_start(policy):
    policy.eval()
    observations = rollout_batch()
    history = policy._history_from_batch(observations)
    noise = torch.randn(BATCH, policy.config.horizon, policy.config.hidden_dim)
    other_start = {key: torch.rand_like(value) for key, value in rollout_batch().items() if key != "task"}
    tasks = observations["task"]
    current = {key: history[key][:, -1] for key in policy.config.observation_keys}
    own, _ = policy.model.plan_actions(history, tasks, noise=noise.clone())
    same, _ = policy.model.plan_actions(history, tasks, noise=noise.clone(), episode_start=current)
    other, _ = policy.model.plan_actions(history, tasks, noise=noise.clone(), episode_start=other_start)
    torch.testing.assert_close(own, same)  # without a start the current observation stands for it
    assert not torch.allclose(own, other)


def test_rollouts_keep_the_first_observation_until_reset(policy, monkeypatch):
    policy.eval()
    starts = []
    original = policy.model.plan_actions

    def recording_plan_actions(*args, episode_start=None, **kwargs):
        starts.append({key: value.clone() for key, value in episode_start.items()})
        return original(*args, episode_start=episode_start, **kwargs)

    monkeypatch.setattr(policy.model, "plan_actions", recording_plan_actions)
    episodes = [[rollout_batch() for _ in range(2 * policy.config.replan_every)] for _ in range(2)]
    for episode in episodes:
        policy.reset()
        for observation in episode:
            policy.select_action(observation)
    assert len(starts) == 4  # two plans an episode
    for plan, episode in zip(starts, [episodes[0], episodes[0], episodes[1], episodes[1]], strict=True):
        torch.testing.assert_close(plan[IMAGE_KEY], episode[0][IMAGE_KEY])


def test_plan_quality_reads_the_episode_start_of_dataset_chunks(policy):
    quality = plan_quality(policy.model, start_and_plan_batch(policy.config, batch_size=8))
    assert 0 < quality.plan < float("inf")


def test_goal_readout_from_the_episode_start_reads_only_the_first_latent(text_encoder):
    torch.manual_seed(0)
    config = goal_config(
        text_encoder, condition_on_episode_start=True, goal_readout_loss_weight=0.5, goal_readout_latents="episode_start"
    )
    policy = SkillDiffuserPolicy(config)
    model = policy.model
    batch = start_and_plan_batch(config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)
    head_inputs = []
    model.goal_readout_head.register_forward_pre_hook(lambda module, args: head_inputs.append(args[0]))
    policy.eval()  # no codebook update
    _, info = policy.forward(batch)
    (start,) = head_inputs
    assert start.shape == (BATCH, config.hidden_dim)  # one latent per sample, not the plan's
    torch.testing.assert_close(start, model.episode_start_latent(model.episode_start_from_batch(batch)))
    expected = F.mse_loss(model.goal_readout_head(start), batch[OBS_ENV_STATE][:, 0])  # the first frame's goal
    assert info["goal_readout_loss"] == pytest.approx(float(expected), rel=1e-5)
    model.zero_grad()
    model.goal_readout_head(start).sum().backward()
    assert sum(p.grad.abs().sum() for p in model.observation_encoder.parameters()) > 0
    with pytest.raises(ValueError, match="goal_readout_latents.*condition_on_episode_start"):
        goal_config(text_encoder, goal_readout_loss_weight=0.5, goal_readout_latents="episode_start")
    with pytest.raises(ValueError, match="goal_readout_latents` must be one of"):
        goal_config(text_encoder, goal_readout_latents="every")
