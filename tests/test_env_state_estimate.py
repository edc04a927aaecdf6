"""`estimate_env_state`: the embedded environment state estimated from the episode's first frame."""

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_skilldiffuser.diagnostics import plan_quality
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from test_episode_start import start_and_plan_batch
from test_policy import BATCH, GOAL_DIM, goal_config, rollout_batch
from tiny_setup import IMAGE_KEY


@pytest.fixture
def policy(text_encoder):
    torch.manual_seed(0)
    config = goal_config(text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True)
    return SkillDiffuserPolicy(config)


def recorded_inputs(module: torch.nn.Module) -> list[torch.Tensor]:
    inputs = []
    module.register_forward_pre_hook(lambda _module, args: inputs.append(args[0]))
    return inputs


def test_the_estimate_needs_the_embedded_state_and_the_episode_start(text_encoder):
    for overrides in ({"use_env_state": True}, {"condition_on_episode_start": True}):
        with pytest.raises(ValueError, match="estimate_env_state.*use_env_state=true.*condition_on_episode_start"):
            goal_config(text_encoder, estimate_env_state=True, **overrides)
    config = goal_config(text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True)
    assert OBS_ENV_STATE not in config.observation_keys  # the envs need not observe it
    assert OBS_ENV_STATE in goal_config(text_encoder, use_env_state=True).observation_keys


def test_training_embeds_the_detached_estimate_and_fits_it_to_the_first_frames_state(policy):
    model = policy.model
    batch = start_and_plan_batch(policy.config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)
    embedded = recorded_inputs(model.observation_encoder.env_state_embedding)
    policy.eval()  # no codebook update
    loss, info = policy.forward(batch)
    estimate = model.env_state_estimator({IMAGE_KEY: batch[IMAGE_KEY][:, 0]})  # (B, env_dim)
    expected = F.mse_loss(estimate, batch[OBS_ENV_STATE][:, 0])
    assert info["env_state_estimate_loss"] == pytest.approx(float(expected.detach()), rel=1e-5)
    history_and_plan, episode_start = embedded  # the encoder's two calls: the frames, then the first frame
    assert not history_and_plan.requires_grad and not episode_start.requires_grad
    torch.testing.assert_close(history_and_plan, estimate.detach().unsqueeze(1).expand_as(history_and_plan))
    torch.testing.assert_close(episode_start.squeeze(1), estimate.detach())
    model.zero_grad()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.env_state_estimator.head.parameters())
    optimized = {id(p) for group in model.optim_groups() for p in group["params"]}
    assert all(id(p) in optimized for p in model.env_state_estimator.parameters())


def test_rollouts_estimate_the_state_from_each_episodes_first_frame(policy):
    policy.eval()
    estimator_inputs = recorded_inputs(policy.model.env_state_estimator)
    episodes = [[rollout_batch() for _ in range(2 * policy.config.replan_every)] for _ in range(2)]
    for episode in episodes:
        policy.reset()
        for observation in episode:
            action = policy.select_action(observation)  # the batch has no environment state
            assert action.shape == (BATCH, policy.config.action_feature.shape[0])
    assert len(estimator_inputs) == 4  # one estimate a plan, two plans an episode
    for frames, episode in zip(estimator_inputs, [episodes[0], episodes[0], episodes[1], episodes[1]], strict=True):
        torch.testing.assert_close(frames[IMAGE_KEY], episode[0][IMAGE_KEY])


def test_plan_quality_and_skills_use_the_estimate(policy):
    batch = start_and_plan_batch(policy.config, batch_size=8)
    quality = plan_quality(policy.model, batch)
    assert 0 < quality.plan < float("inf")
    skills = policy.predict_skill(rollout_batch())
    assert skills.shape == (BATCH,)


def test_replay_trains_the_estimator_on_remembered_first_frames_too(text_encoder):
    torch.manual_seed(0)
    config = goal_config(
        text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
        env_state_estimator_replay=6, env_state_estimator_memory=2 * BATCH,
    )
    policy = SkillDiffuserPolicy(config)
    model = policy.model
    estimator_inputs = recorded_inputs(model.env_state_estimator)
    batches = [start_and_plan_batch(config) for _ in range(3)]
    for batch in batches:
        batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)
        policy.train()
        policy.forward(batch)
    assert len(model.env_state_memory) == 2 * BATCH  # the first batch's frames overwritten by the third's
    current, replayed = estimator_inputs[-2:]  # the batch's own first frames, then the replayed ones
    torch.testing.assert_close(current[IMAGE_KEY], batches[-1][IMAGE_KEY][:, 0])
    # 6 frames drawn with replacement, each distinct one estimated once
    assert 1 <= len(replayed[IMAGE_KEY]) <= 6 and replayed[IMAGE_KEY].shape[1:] == batches[-1][IMAGE_KEY].shape[2:]
    assert len(torch.unique(replayed[IMAGE_KEY].flatten(1), dim=0)) == len(replayed[IMAGE_KEY])
    remembered = torch.cat([batch[IMAGE_KEY][:, 0] for batch in batches[1:]])  # (2 * BATCH, C, h, w)
    for frame in replayed[IMAGE_KEY]:
        assert any(torch.equal(frame, other) for other in remembered)
    policy.eval()
    estimator_inputs.clear()
    policy.forward(batches[0])
    assert len(estimator_inputs) == 1 and len(model.env_state_memory) == 2 * BATCH  # no replay outside training
    assert not any("memory" in name for name in model.state_dict())  # not saved with a checkpoint


def test_every_frame_also_fits_the_estimate_of_each_current_frame_to_its_own_state(text_encoder):
    torch.manual_seed(0)
    config = goal_config(
        text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
        env_state_estimator_every_frame=True,
    )
    policy = SkillDiffuserPolicy(config)
    model = policy.model
    batch = start_and_plan_batch(config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)  # a state per frame
    embedded = recorded_inputs(model.observation_encoder.env_state_embedding)
    policy.eval()  # no codebook update
    _, info = policy.forward(batch)
    current = config.episode_start_frames + config.n_obs_steps - 1  # the batch's current frame
    first_estimate = model.env_state_estimator({IMAGE_KEY: batch[IMAGE_KEY][:, 0]})
    current_estimate = model.env_state_estimator({IMAGE_KEY: batch[IMAGE_KEY][:, current]})
    expected = F.mse_loss(
        torch.cat([first_estimate, current_estimate]),
        torch.cat([batch[OBS_ENV_STATE][:, 0], batch[OBS_ENV_STATE][:, current]]),
    )
    assert info["env_state_estimate_loss"] == pytest.approx(float(expected.detach()), rel=1e-5)
    only_first = F.mse_loss(first_estimate, batch[OBS_ENV_STATE][:, 0])
    assert float(expected) != pytest.approx(float(only_first), rel=1e-3)
    history_and_plan = embedded[0]  # the policy still embeds the episode start's estimate
    torch.testing.assert_close(history_and_plan, first_estimate.detach().unsqueeze(1).expand_as(history_and_plan))


def test_replay_and_every_frame_need_the_estimator(text_encoder):
    with pytest.raises(ValueError, match="env_state_estimator_replay.*needs `estimate_env_state=true`"):
        goal_config(text_encoder, use_env_state=True, env_state_estimator_replay=4)
    with pytest.raises(ValueError, match="env_state_estimator_every_frame.*estimate_env_state=true"):
        goal_config(text_encoder, use_env_state=True, env_state_estimator_every_frame=True)
    with pytest.raises(ValueError, match="env_state_estimator_memory` at least 1"):
        goal_config(
            text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
            env_state_estimator_replay=4, env_state_estimator_memory=0,
        )


def per_frame_config(text_encoder, **overrides):
    return goal_config(
        text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
        env_state_estimate_per_frame=True, use_state=True, **overrides,
    )


@pytest.mark.parametrize("offset_dims", [None, [0, 1, 2]])
def test_per_frame_estimates_embed_each_frames_own_and_fit_each_to_its_state(text_encoder, offset_dims):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(per_frame_config(text_encoder, env_state_offset_state_dims=offset_dims))
    model = policy.model
    batch = start_and_plan_batch(policy.config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)  # a state per frame
    embedded = recorded_inputs(model.observation_encoder.env_state_embedding)
    policy.eval()  # no codebook update
    loss, info = policy.forward(batch)
    estimates = model.env_state_estimator({IMAGE_KEY: batch[IMAGE_KEY].flatten(0, 1)}).unflatten(0, (BATCH, -1))
    if offset_dims is not None:
        estimates = estimates + batch[OBS_STATE][..., offset_dims]
    expected = F.mse_loss(estimates, batch[OBS_ENV_STATE])  # (B, 1 + T, env_dim): the first frame's first
    assert info["env_state_estimate_loss"] == pytest.approx(float(expected.detach()), rel=1e-5)
    history_and_plan, episode_start = embedded
    torch.testing.assert_close(history_and_plan, estimates[:, 1:].detach())
    torch.testing.assert_close(episode_start.squeeze(1), estimates[:, 0].detach())
    assert not torch.allclose(history_and_plan[:, 0], history_and_plan[:, 1])  # each frame its own estimate
    model.zero_grad()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.env_state_estimator.head.parameters())


def test_offset_estimates_follow_the_robot_state(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(per_frame_config(text_encoder, env_state_offset_state_dims=[3, 0, 0])).eval()
    observations = {key: value.unsqueeze(1) for key, value in rollout_batch().items() if key != "task"}
    shift = torch.tensor([1.0, 2.0, 0.0, 3.0])  # the robot state moved, the frames did not
    moved = {**observations, OBS_STATE: observations[OBS_STATE] + shift}
    with torch.no_grad():
        difference = policy.model.estimate_env_state_per_frame(moved) - policy.model.estimate_env_state_per_frame(
            observations
        )
    torch.testing.assert_close(difference, torch.tensor([3.0, 1.0, 1.0]).expand_as(difference))


def test_per_frame_rollouts_estimate_from_the_history_and_the_episode_start(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(per_frame_config(text_encoder)).eval()
    estimator_inputs = recorded_inputs(policy.model.env_state_estimator)
    episode = [rollout_batch() for _ in range(policy.config.replan_every + 1)]
    for observation in episode:
        policy.select_action(observation)  # the batch has no environment state
    assert len(estimator_inputs) == 4  # per plan: the history's frames, then the episode's first
    for frames, observation in zip(estimator_inputs, [episode[0], episode[0], episode[-1], episode[0]], strict=True):
        torch.testing.assert_close(frames[IMAGE_KEY], observation[IMAGE_KEY])


def test_per_frame_and_offset_options_are_checked(text_encoder):
    with pytest.raises(ValueError, match="env_state_estimate_per_frame.*estimate_env_state=true"):
        goal_config(text_encoder, use_env_state=True, env_state_estimate_per_frame=True)
    with pytest.raises(ValueError, match="env_state_estimate_per_frame.*Set them to 0 and false"):
        per_frame_config(text_encoder, env_state_estimator_replay=4)
    with pytest.raises(ValueError, match="env_state_offset_state_dims.*env_state_estimate_per_frame=true"):
        goal_config(
            text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
            use_state=True, env_state_offset_state_dims=[0, 1, 2],
        )
    for dims in ([0, 1], [0, 1, 4]):
        with pytest.raises(ValueError, match=r"one robot-state index in \[0, 4\) per environment-state dimension"):
            SkillDiffuserPolicy(per_frame_config(text_encoder, env_state_offset_state_dims=dims))


def test_the_estimator_can_learn_at_its_own_rate(text_encoder):
    config = goal_config(
        text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
        observation_encoder_lr=1e-4, env_state_estimator_lr=1e-3,
    )
    model = SkillDiffuserPolicy(config).model
    groups = model.optim_groups()
    estimator = {id(p) for p in model.env_state_estimator.parameters()}
    (own,) = [group for group in groups if estimator & {id(p) for p in group["params"]}]
    assert own["lr"] == 1e-3 and {id(p) for p in own["params"]} == estimator
    encoder = next(group for group in groups if group.get("lr") == 1e-4)
    assert {id(p) for p in model.observation_encoder.parameters()} <= {id(p) for p in encoder["params"]}
    with pytest.raises(ValueError, match="env_state_estimator_lr.*estimate_env_state=true"):
        goal_config(text_encoder, use_env_state=True, env_state_estimator_lr=1e-3)
    with pytest.raises(ValueError, match="env_state_estimator_lr` must be positive"):
        goal_config(
            text_encoder, use_env_state=True, condition_on_episode_start=True, estimate_env_state=True,
            env_state_estimator_lr=0.0,
        )
