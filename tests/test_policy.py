"""Unit tests of the SkillDiffuser policy on tiny configs (CPU)."""

import copy

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_skilldiffuser.configuration_skilldiffuser import SkillDiffuserConfig
from lerobot_skilldiffuser.envs.mt10_tasks import GOAL_DIM
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.processor_skilldiffuser import make_skilldiffuser_pre_post_processors
from lerobot_skilldiffuser.text_encoder import FrozenTextEncoder
from lerobot_skilldiffuser.vision import LorelConvEncoder, ObservationEncoder, ResNetEncoder
from tiny_setup import ACTION_DIM, IMAGE_KEY, IMAGE_SHAPE, STATE_DIM, TASKS, tiny_config

BATCH = 4


@pytest.fixture
def policy(text_encoder):
    torch.manual_seed(0)
    return SkillDiffuserPolicy(tiny_config(text_encoder))


def training_batch(config: SkillDiffuserConfig, batch_size: int = BATCH) -> dict:
    frames = config.n_obs_steps + config.horizon - 1
    return {
        IMAGE_KEY: torch.rand(batch_size, frames, *IMAGE_SHAPE),
        "observation.state": torch.randn(batch_size, frames, STATE_DIM),
        "action": torch.rand(batch_size, config.horizon - 1, ACTION_DIM) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, config.horizon - 1, dtype=torch.bool),
        "task": [TASKS[i % len(TASKS)] for i in range(batch_size)],
    }


def rollout_batch(batch_size: int = BATCH, height: int = 40) -> dict:
    return {
        IMAGE_KEY: torch.rand(batch_size, IMAGE_SHAPE[0], height, height),
        "observation.state": torch.randn(batch_size, STATE_DIM),
        "task": [TASKS[i % len(TASKS)] for i in range(batch_size)],
    }


def test_forward_loss_is_finite_and_reports_terms(policy):
    policy.train()
    loss, info = policy.forward(training_batch(policy.config))
    assert torch.isfinite(loss)
    assert set(info) == {
        "commitment_loss",
        "diffusion_loss",
        "inverse_dynamics_loss",
        "codebook_perplexity",
        "codebook_codes_used",
    }
    assert all(isinstance(v, float | int) for v in info.values())
    assert 1.0 <= info["codebook_perplexity"] <= policy.config.num_skills
    assert 1 <= info["codebook_codes_used"] <= min(BATCH, policy.config.num_skills)


def test_backward_reaches_every_learned_parameter(text_encoder):
    torch.manual_seed(0)
    # No condition dropout, so that the skill condition is used by every sample.
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, condition_dropout=0.0))
    policy.train()
    policy.forward(training_batch(policy.config))  # initialises the codebook by k-means
    loss, _ = policy.forward(training_batch(policy.config))
    loss.backward()
    names = {id(param): name for name, param in policy.named_parameters()}
    for group in policy.get_optim_params():
        for param in group["params"]:
            assert param.grad is not None, names[id(param)]
            assert param.grad.abs().max() > 0, names[id(param)]
    for name, param in policy.model.ema.named_parameters():
        assert param.grad is None, name


def test_frozen_text_encoder_gets_no_gradient_and_is_not_a_parameter(policy):
    encoder = policy.model.text_encoder.model
    policy.train()
    loss, _ = policy.forward(training_batch(policy.config))
    loss.backward()
    assert all(not p.requires_grad and p.grad is None for p in encoder.parameters())
    policy_params = {id(p) for p in policy.parameters()}
    assert not any(id(p) in policy_params for p in encoder.parameters())
    assert not any(key.startswith("model.text_encoder") for key in policy.state_dict())


def test_forward_does_not_mutate_the_batch(policy):
    batch = training_batch(policy.config)
    before = copy.deepcopy(batch)
    policy.train()
    policy.forward(batch)
    assert batch.keys() == before.keys()
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(batch[key], value), key
        else:
            assert batch[key] == value, key


def test_text_encoder_runs_once_per_distinct_instruction(policy):
    encoded = []
    hook = policy.model.text_encoder.model.register_forward_hook(
        lambda module, args, kwargs, output: encoded.append(kwargs["input_ids"].shape[0]), with_kwargs=True
    )
    policy.train()
    for _ in range(3):
        policy.forward(training_batch(policy.config))
    policy.eval()
    policy.select_action(rollout_batch())
    hook.remove()
    assert sum(encoded) == len(TASKS)


def test_text_features_do_not_depend_on_batch_padding(policy):
    features_alone, mask_alone = policy.model.text_encoder(["open drawer"], torch.device("cpu"))
    features, mask = policy.model.text_encoder(
        ["open drawer", "slide the drawer closed and then shift white mug down"], torch.device("cpu")
    )
    length = int((~mask_alone[0]).sum())
    assert mask[0].sum() > 0  # the short instruction is padded in the mixed batch
    torch.testing.assert_close(features[0, :length], features_alone[0, :length])
    assert not mask[0, :length].any() and mask[0, length:].all()


def test_select_action_returns_dataset_action_shape_and_replans_on_schedule(policy):
    policy.eval()
    plans = []
    original_plan = policy.model.plan_actions
    policy.model.plan_actions = lambda *args, **kwargs: plans.append(1) or original_plan(*args, **kwargs)
    steps = 2 * policy.config.replan_every + 1
    for _ in range(steps):
        action = policy.select_action(rollout_batch())
        assert action.shape == (BATCH, ACTION_DIM)
        assert action.abs().max() <= 1.0
    assert len(plans) == 3  # at steps 0, replan_every and 2 * replan_every
    assert policy.current_skill.shape == (BATCH,)
    assert policy.current_skill.max() < policy.config.num_skills
    policy.reset()
    assert len(policy._queues["action"]) == 0 and policy.current_skill is None


def test_predict_action_chunk_returns_whole_plan(policy):
    policy.eval()
    chunk = policy.predict_action_chunk(rollout_batch())
    assert chunk.shape == (BATCH, policy.config.horizon - 1, ACTION_DIM)


def test_select_action_delegates_to_predict_action_chunk_with_the_history(policy):
    policy.eval()
    seen = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda batch, *args: seen.append(policy._history_from_queues()) or original(batch, *args)
    first, second = rollout_batch(), rollout_batch()
    policy.select_action(first)
    for _ in range(policy.config.replan_every):
        policy.select_action(second)
    assert len(seen) == 2  # a wrapper of predict_action_chunk sees every plan
    assert torch.equal(seen[1][IMAGE_KEY][:, -1], second[IMAGE_KEY])


def test_inference_reads_the_codebook_and_keeps_the_mode(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, n_obs_steps=2))
    policy.train()
    policy.forward(training_batch(policy.config))  # k-means initialisation
    codes = policy.model.codebook.codes.clone()
    batch = rollout_batch()
    current = policy.predict_skill(batch)
    history = policy.predict_skill({**batch, IMAGE_KEY: torch.stack([batch[IMAGE_KEY]] * 2, dim=1)})
    assert torch.equal(current, history)  # a current observation stands for a history of copies
    policy.predict_action_chunk(batch)
    assert torch.equal(policy.model.codebook.codes, codes)  # no k-means, no EMA update
    assert policy.training and policy.model.codebook.training
    assert all(len(queue) == 0 for queue in policy._queues.values())  # no history kept


def test_a_history_of_the_wrong_length_is_a_clear_error(policy):
    batch = rollout_batch()
    with pytest.raises(ValueError, match="history of n_obs_steps=1 frames"):
        policy.predict_skill({**batch, IMAGE_KEY: torch.stack([batch[IMAGE_KEY]] * 3, dim=1)})


def test_forced_skill_changes_the_plan(policy):
    policy.train()
    policy.forward(training_batch(policy.config))  # k-means initialisation: distinct codes
    policy.eval()
    batch = rollout_batch()
    noise = torch.randn(BATCH, policy.config.horizon, policy.config.hidden_dim)
    chosen = policy.predict_skill({**batch, IMAGE_KEY: batch[IMAGE_KEY][:, None]})
    torch.manual_seed(1)
    free = policy.predict_action_chunk(batch, noise=noise)
    assert torch.equal(policy.current_skill, chosen)
    other = (chosen + 1) % policy.config.num_skills
    torch.manual_seed(1)
    forced = policy.predict_action_chunk(batch, noise=noise, skill_index=other)
    assert torch.equal(policy.current_skill, other)
    assert not torch.allclose(free, forced)


@pytest.mark.parametrize("training", [True, False])
def test_codebook_indices_map_back_to_quantized_skills(policy, training):
    codebook = policy.model.codebook
    codebook.train()
    codebook(torch.randn(16, policy.config.hidden_dim))  # k-means initialisation
    codebook.train(training)
    before_update = copy.deepcopy(codebook)  # training mode moves the codes after quantizing
    quantized, indices, _ = codebook(torch.randn(8, policy.config.hidden_dim))
    torch.testing.assert_close(before_update.embed(indices), quantized)
    assert indices.shape == (8,) and indices.max() < policy.config.num_skills


def test_codebook_changes_only_in_training_mode(policy):
    codebook = policy.model.codebook
    initial = codebook.codes.clone()
    codebook.eval()
    codebook(torch.randn(16, policy.config.hidden_dim))  # no k-means initialisation in eval mode
    assert torch.equal(codebook.codes, initial)
    codebook.train()
    codebook(torch.randn(16, policy.config.hidden_dim))  # k-means initialisation
    initialised = codebook.codes.clone()
    assert not torch.allclose(initialised, initial)
    codebook.eval()
    codebook(torch.randn(16, policy.config.hidden_dim) + 3.0)
    assert torch.equal(codebook.codes, initialised)
    codebook.train()
    codebook(torch.randn(16, policy.config.hidden_dim) + 3.0)  # EMA update
    assert not torch.allclose(codebook.codes, initialised)


def test_guidance_weight_one_equals_conditional_prediction(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, guidance_weight=1.0))
    model = policy.model
    plan = torch.randn(BATCH, policy.config.horizon, policy.config.hidden_dim)
    timestep = torch.full((BATCH,), 3)
    skill = torch.randn(BATCH, policy.config.hidden_dim)
    planner = model.ema["planner"]
    conditional = planner(plan, timestep, skill, torch.ones(BATCH), plan[:, 0])
    unconditional = planner(plan, timestep, skill, torch.zeros(BATCH), plan[:, 0])
    torch.testing.assert_close(model.guided_prediction(planner, plan, timestep, skill), conditional)
    assert not torch.allclose(conditional, unconditional)
    model.config.guidance_weight = 2.0
    torch.testing.assert_close(model.guided_prediction(planner, plan, timestep, skill), 2 * conditional - unconditional)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_diffusion_loss_targets_what_the_planner_predicts(text_encoder, prediction_type):
    torch.manual_seed(0)
    model = SkillDiffuserPolicy(tiny_config(text_encoder, prediction_type=prediction_type)).model
    config = model.config
    latents = torch.rand(BATCH, config.horizon, config.hidden_dim) * 2 - 1
    skill = torch.randn(BATCH, config.hidden_dim)
    drawn = {}

    def add_noise(sample, noise, timestep):
        drawn.update(noise=noise, timestep=timestep)
        return sample + noise

    model.noise_scheduler.add_noise = add_noise
    # A planner that returns the exact target makes the loss vanish; any other output does not.
    targets = {
        "epsilon": lambda: drawn["noise"],
        "sample": lambda: latents,
        "v_prediction": lambda: type(model.noise_scheduler).get_velocity(
            model.noise_scheduler, latents, drawn["noise"], drawn["timestep"]
        ),
    }
    model.planner.forward = lambda *args: targets[prediction_type]()
    assert model._diffusion_loss(latents, latents[:, 0], skill, None) == 0
    other = "sample" if prediction_type != "sample" else "epsilon"
    model.planner.forward = lambda *args: targets[other]()
    assert model._diffusion_loss(latents, latents[:, 0], skill, None) > 0


def test_state_condition_trains_the_encoder_through_the_planner(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder))
    model = policy.model
    config = policy.config
    states = model.encode_states(model.observations_from_batch(training_batch(config)))
    latents = model.to_latent(states[:, config.n_obs_steps - 1 :])
    skill = torch.randn(BATCH, config.hidden_dim)
    model._diffusion_loss(latents.detach(), latents[:, 0], skill, None).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.planner.state_mlp.parameters())
    assert sum(p.grad.abs().sum() for p in model.observation_encoder.parameters()) > 0
    # Without the condition the planner has no state input but the inpainted first state.
    unconditioned = SkillDiffuserPolicy(tiny_config(text_encoder, condition_on_current_state=False))
    assert unconditioned.model.planner.state_mlp is None


def test_behavior_cloning_predicts_the_chunk_from_its_first_latent_and_trains_the_encoder(text_encoder):
    assert SkillDiffuserPolicy(tiny_config(text_encoder)).model.behavior_cloning_head is None  # the paper's
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, behavior_cloning_loss_weight=0.5))
    model = policy.model
    batch = training_batch(policy.config)
    head_inputs = []
    model.behavior_cloning_head.register_forward_pre_hook(lambda module, args: head_inputs.append(args[0]))
    policy.eval()  # no codebook update, so that both forwards see the same model
    torch.manual_seed(1)  # and the same diffusion noise
    loss, info = policy.forward(batch)
    (first_latents,) = head_inputs
    assert first_latents.shape == (BATCH, policy.config.hidden_dim)  # the chunk's current state alone
    assert model.behavior_cloning_head(first_latents).shape == batch["action"].shape
    policy.config.behavior_cloning_loss_weight = 0.0  # the same model, the term weighted out
    torch.manual_seed(1)
    loss_without, _ = policy.forward(batch)
    assert float(loss - loss_without) == pytest.approx(0.5 * info["behavior_cloning_loss"], rel=1e-4)
    model.zero_grad()
    states = model.encode_states(model.observations_from_batch(batch))
    model.behavior_cloning_head(model.to_latent(states[:, -1])).sum().backward()
    assert sum(p.grad.abs().sum() for p in model.observation_encoder.parameters()) > 0
    assert all(p.grad is None for p in model.planner.parameters())  # actions still come from the plan alone
    policy.config.behavior_cloning_loss_weight = 0.5
    assert {id(p) for p in model.behavior_cloning_head.parameters()} <= {
        id(p) for p in policy.get_optim_params()[-1]["params"]
    }


@pytest.mark.parametrize("window", [2, 3])
def test_inverse_dynamics_reads_windows_of_consecutive_latents_with_the_last_repeated(text_encoder, window):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, inverse_dynamics_window=window))
    model = policy.model
    horizon, hidden = policy.config.horizon, policy.config.hidden_dim
    inputs = []
    model.inverse_dynamics.register_forward_pre_hook(lambda module, args: inputs.append(args[0]))
    latent_plan = torch.randn(BATCH, horizon, hidden)
    actions = model.decode_actions(latent_plan)
    assert actions.shape == (BATCH, horizon - 1, ACTION_DIM)
    (windows,) = inputs
    assert windows.shape == (BATCH, horizon - 1, window * hidden)
    for t in range(horizon - 1):
        expected = [latent_plan[:, min(t + i, horizon - 1)] for i in range(window)]
        torch.testing.assert_close(windows[:, t], torch.cat(expected, dim=-1), rtol=0, atol=0)


def test_padded_steps_do_not_enter_the_losses(policy):
    config = policy.config
    batch = training_batch(config)
    batch["action_is_pad"][:, -1] = True
    batch[f"{IMAGE_KEY}_is_pad"] = torch.zeros(BATCH, config.n_obs_steps + config.horizon - 1, dtype=torch.bool)
    batch[f"{IMAGE_KEY}_is_pad"][:, -1] = True  # the plan's last state
    planner_outputs = []
    policy.model.planner.register_forward_hook(lambda module, args, output: planner_outputs.append(output))
    policy.train()
    loss, info = policy.forward(batch)
    planner_outputs[-1].retain_grad()
    loss.backward()
    gradient = planner_outputs[-1].grad.abs().sum(dim=(0, 2))  # (H,)
    assert gradient[0] == 0  # the inpainted current state is given, not predicted
    assert gradient[-1] == 0  # the padded state
    assert (gradient[1:-1] > 0).all()

    policy.eval()  # no codebook update, so that the two losses see the same model
    _, before = policy.forward(batch)
    batch["action"][:, -1] += 10.0
    _, after = policy.forward(batch)
    assert after["inverse_dynamics_loss"] == pytest.approx(before["inverse_dynamics_loss"], rel=1e-6)


def test_the_planner_denoises_detached_latents_with_the_state_condition_attached(policy):
    planner_inputs = []
    policy.model.planner.register_forward_pre_hook(lambda module, args: planner_inputs.append(args))
    policy.train()
    policy.forward(training_batch(policy.config))
    noisy_plan, _, _, _, current_state, episode_start = planner_inputs[-1]
    assert episode_start is None  # the paper's condition: the current state alone
    assert not noisy_plan.requires_grad  # the planner cannot reshape its own targets
    assert current_state.requires_grad  # the state condition trains the encoder


@pytest.mark.parametrize(("scheduler", "steps"), [("DDPM", None), ("DPMSolver", 2)])
def test_every_denoising_step_sees_the_current_latent_as_the_first_state(text_encoder, scheduler, steps):
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, noise_scheduler_type=scheduler, num_inference_steps=steps))
    config = policy.config
    current_latent = torch.randn(2, config.hidden_dim)
    skill = torch.randn(2, config.hidden_dim)
    first_states = []
    policy.eval()
    sampling_planner = policy.model.sampling_planner(current_latent.device)
    sampling_planner.register_forward_pre_hook(lambda module, args: first_states.append(args[0][:, 0]))
    plan = policy.model.sample_plan(current_latent, skill)
    assert len(first_states) == (steps or config.num_train_timesteps)  # None: every training step
    for first_state in first_states:  # the conditional and unconditional halves of each guided step
        assert torch.equal(first_state, current_latent.repeat(2, 1))
    assert torch.equal(plan[:, 0], current_latent)


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
def test_sampling_is_deterministic_under_a_seed(text_encoder, scheduler):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, noise_scheduler_type=scheduler, num_inference_steps=5))
    policy.eval()
    batch = rollout_batch()

    def chunk(seed: int) -> torch.Tensor:
        policy.reset()
        torch.manual_seed(seed)
        return policy.predict_action_chunk(batch)

    first = chunk(0)
    assert torch.equal(first, chunk(0))
    assert not torch.equal(first, chunk(1))


def test_planner_ema_copies_then_averages_every_trained_network(policy):
    model = policy.model
    start = policy.config.planner_ema_start_step
    pairs = [
        (next(getattr(model, name).parameters()), next(model.ema[name].parameters()))
        for name in ("observation_encoder", "skill_predictor", "planner", "inverse_dynamics")
    ]
    with torch.no_grad():
        for source, _ in pairs:
            source.add_(1.0)
    for _ in range(start - 1):
        policy.update()
    for source, ema in pairs:
        torch.testing.assert_close(ema, source)  # before the start step: a plain copy
    previous = [ema.clone() for _, ema in pairs]
    with torch.no_grad():
        for source, _ in pairs:
            source.add_(1.0)
    policy.update()
    decay = policy.config.planner_ema_decay
    for (source, ema), before in zip(pairs, previous, strict=True):
        torch.testing.assert_close(ema, decay * before + (1 - decay) * source)
    assert int(model.planner_ema_step) == start


def test_optim_groups_use_the_paper_learning_rates_and_cover_each_parameter_once(policy):
    groups = policy.get_optim_params()
    config = policy.config
    # The planner's group takes the optimizer's own lr (preset to planner_lr): lerobot logs it.
    assert "lr" not in groups[0] and policy.config.get_optimizer_preset().lr == config.planner_lr
    assert [g["lr"] for g in groups[1:]] == [
        config.observation_encoder_lr,
        config.skill_predictor_lr,
        config.inverse_dynamics_lr,
    ]
    grouped = [id(p) for g in groups for p in g["params"]]
    trainable = [id(p) for p in policy.parameters() if p.requires_grad]
    assert len(grouped) == len(set(grouped)) and set(grouped) == set(trainable)
    assert {id(p) for p in policy.model.planner.parameters()} == {id(p) for p in groups[0]["params"]}


def test_save_load_round_trip_is_exact(policy, tmp_path):
    policy.train()
    policy.forward(training_batch(policy.config))  # initialises the codebook
    policy.update()
    policy.save_pretrained(tmp_path)
    loaded = SkillDiffuserPolicy.from_pretrained(tmp_path)
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    policy.eval()
    outputs = []
    for model in (policy, loaded):
        model.reset()
        torch.manual_seed(0)
        outputs.append(model.select_action(rollout_batch()))
    assert torch.equal(outputs[0], outputs[1])


def test_accepts_frames_of_any_size(policy):
    policy.eval()
    for height in (16, 40, 97):
        policy.reset()
        assert policy.select_action(rollout_batch(height=height)).shape == (BATCH, ACTION_DIM)


def test_random_shift_moves_each_training_sample_as_a_whole_and_never_in_eval(text_encoder):
    torch.manual_seed(0)
    config = tiny_config(text_encoder, image_random_shift=2)
    encoder = ObservationEncoder(config)
    size, frames = config.image_size, 3
    images = torch.rand(64 * frames, 3, size, size)  # ((B T), C, S, S), B = 64
    shifted = encoder._shift_per_sample(images, batch_size=64).view(64, frames, 3, size, size)
    padded = F.pad(images.view(64, frames * 3, size, size), (2, 2, 2, 2), mode="replicate")
    offsets = set()
    for sample in range(64):
        matches = [
            (row, column)
            for row in range(5)
            for column in range(5)
            if torch.equal(shifted[sample].flatten(0, 1), padded[sample, :, row : row + size, column : column + size])
        ]
        assert len(matches) == 1  # one crop of the edge-padded frames, the same at every time step
        offsets.update(matches)
    assert len(offsets) > 10  # the offsets differ between samples (25 possible)

    observations = {IMAGE_KEY: torch.rand(4, frames, *IMAGE_SHAPE)}
    encoder.eval()
    assert torch.equal(encoder(observations), encoder(observations))
    encoder.train()
    assert not torch.equal(encoder(observations), encoder(observations))


def test_state_is_used_only_when_asked(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, use_state=True))
    policy.eval()
    batch = rollout_batch()
    del batch["observation.state"]
    with pytest.raises(ValueError, match="observation.state"):
        policy.select_action(batch)


def goal_config(text_encoder, **overrides) -> SkillDiffuserConfig:
    """The tiny config with an `observation.environment_state` input (MT10's goal position)."""
    config = tiny_config(text_encoder, **overrides)
    config.input_features[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (GOAL_DIM,))
    return config


@pytest.mark.parametrize("use_env_state", [True, False])
def test_environment_state_changes_the_plan_only_when_asked(text_encoder, use_env_state):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(goal_config(text_encoder, use_env_state=use_env_state)).eval()
    batch = rollout_batch()
    noise = torch.randn(BATCH, policy.config.horizon, policy.config.hidden_dim)
    near = policy.predict_action_chunk({**batch, OBS_ENV_STATE: torch.zeros(BATCH, GOAL_DIM)}, noise)
    far = policy.predict_action_chunk({**batch, OBS_ENV_STATE: torch.ones(BATCH, GOAL_DIM)}, noise)
    assert torch.allclose(near, far) != use_env_state
    if use_env_state:
        with pytest.raises(ValueError, match=r"observation.environment_state.*--env.goal_state=true"):
            policy.select_action(batch)


def test_environment_state_embedding_is_trained(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(goal_config(text_encoder, use_env_state=True, condition_dropout=0.0))
    policy.train()
    batch = training_batch(policy.config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)
    policy.forward(batch)  # initialises the codebook by k-means
    loss, _ = policy.forward(batch)
    loss.backward()
    gradient = policy.model.observation_encoder.env_state_embedding.weight.grad
    assert gradient is not None and gradient.abs().max() > 0


def test_environment_state_without_the_feature_is_a_clear_config_error(text_encoder):
    with pytest.raises(ValueError, match="records the goal unless `--goal_state=false`"):
        tiny_config(text_encoder, use_env_state=True).validate_features()


def test_goal_readout_reads_the_environment_state_out_of_each_latent_and_trains_the_encoder(text_encoder):
    assert SkillDiffuserPolicy(goal_config(text_encoder)).model.goal_readout_head is None  # the paper's
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(goal_config(text_encoder, goal_readout_loss_weight=0.5))
    config, model = policy.config, policy.model
    assert OBS_ENV_STATE not in config.observation_keys  # a training target, not an input
    batch = training_batch(config)
    batch[OBS_ENV_STATE] = torch.randn(BATCH, batch[IMAGE_KEY].shape[1], GOAL_DIM)
    head_inputs = []
    model.goal_readout_head.register_forward_pre_hook(lambda module, args: head_inputs.append(args[0]))
    policy.eval()  # no codebook update, so that both forwards see the same model
    torch.manual_seed(1)  # and the same diffusion noise
    loss, info = policy.forward(batch)
    (latents,) = head_inputs
    assert latents.shape == (BATCH, config.horizon, config.hidden_dim)  # every planned state
    goal = batch[OBS_ENV_STATE][:, config.n_obs_steps - 1 :]  # the planned states' own frames
    expected = F.mse_loss(model.goal_readout_head(latents), goal)
    assert info["goal_readout_loss"] == pytest.approx(float(expected), rel=1e-5)
    config.goal_readout_loss_weight = 0.0  # the same model, the term weighted out
    torch.manual_seed(1)
    loss_without, _ = policy.forward(batch)
    assert (loss - loss_without).item() == pytest.approx(0.5 * info["goal_readout_loss"], rel=1e-4)
    config.goal_readout_loss_weight = 0.5
    model.zero_grad()
    model.goal_readout_head(latents).sum().backward()
    assert sum(p.grad.abs().sum() for p in model.observation_encoder.parameters()) > 0
    assert all(p.grad is None for p in model.planner.parameters())
    encoder_group = {id(p) for p in policy.get_optim_params()[1]["params"]}
    assert {id(p) for p in model.goal_readout_head.parameters()} <= encoder_group
    assert policy.select_action(rollout_batch()).shape == (BATCH, ACTION_DIM)  # rollouts need no goal
    del batch[OBS_ENV_STATE]
    with pytest.raises(ValueError, match="goal_readout_loss_weight"):
        policy.forward(batch)


def test_goal_readout_without_the_feature_or_below_zero_is_a_clear_config_error(text_encoder):
    with pytest.raises(ValueError, match="goal_readout_loss_weight.*unless `--goal_state=false`"):
        tiny_config(text_encoder, goal_readout_loss_weight=0.5).validate_features()
    with pytest.raises(ValueError, match="goal_readout_loss_weight` must be at least 0"):
        tiny_config(text_encoder, goal_readout_loss_weight=-0.1)


def test_missing_images_are_a_clear_config_error(text_encoder):
    config = tiny_config(text_encoder)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
    with pytest.raises(ValueError, match=r"no `observation.image\*` feature"):
        config.validate_features()


@pytest.mark.parametrize("task", [None, "", ["open drawer", "  "]])
def test_missing_instruction_is_a_clear_error(policy, task):
    batch = training_batch(policy.config, batch_size=2)
    if task is None:
        del batch["task"]
    else:
        batch["task"] = task
    with pytest.raises(ValueError, match="non-empty language instruction"):
        policy.forward(batch)
    preprocessor, _ = make_skilldiffuser_pre_post_processors(policy.config)
    with pytest.raises(ValueError, match="non-empty language instruction"):
        preprocessor(batch)


def test_wrong_number_of_frames_is_a_clear_error(policy):
    batch = training_batch(policy.config)
    batch[IMAGE_KEY] = batch[IMAGE_KEY][:, :2]
    with pytest.raises(ValueError, match="observation_delta_indices"):
        policy.forward(batch)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"replan_every": 4}, "replan_every"),
        ({"horizon": 5}, "multiple"),
        ({"noise_scheduler_type": "PNDM"}, "noise_scheduler_type"),
        ({"vision_backbone": "vit_b_16"}, "vision_backbone"),
        ({"pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1"}, "torchvision backbone"),
        ({"condition_dropout": 1.0}, "condition_dropout"),
        ({"prediction_type": "flow"}, "prediction_type"),
        ({"codebook_dead_code_ratio": 1.0}, "codebook_dead_code_ratio"),
        ({"unet_dim_mults": ()}, "unet_dim_mults"),
        ({"unet_dim_mults": (1, 0)}, "unet_dim_mults"),
        ({"image_encoder_keypoints": 0}, "image_encoder_keypoints"),
        ({"image_encoder_init": "xavier"}, "image_encoder_init"),
        ({"image_random_shift": -1}, "image_random_shift"),
        ({"image_random_shift": 8}, "image_random_shift"),
        ({"behavior_cloning_loss_weight": -0.1}, "behavior_cloning_loss_weight"),
        ({"cpu_threads": 0}, "cpu_threads"),
        ({"inverse_dynamics_window": 1}, "inverse_dynamics_window"),
    ],
)
def test_config_rejects_inconsistent_values(text_encoder, overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(text_encoder, **overrides)


def test_cpu_threads_sets_torchs_threads_when_the_policy_is_made_on_the_cpu(text_encoder):
    default = torch.get_num_threads()
    try:
        for threads in (1, 2):
            SkillDiffuserPolicy(tiny_config(text_encoder, cpu_threads=threads))
            assert torch.get_num_threads() == threads
        torch.set_num_threads(default)
        SkillDiffuserPolicy(tiny_config(text_encoder))  # None: torch's default stays
        assert torch.get_num_threads() == default
    finally:
        torch.set_num_threads(default)


def test_resnet_backbone_trains_from_scratch(text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, vision_backbone="resnet18", image_size=32))
    policy.train()
    (resnet,) = [m for m in policy.model.observation_encoder.modules() if isinstance(m, ResNetEncoder)]
    first_conv = resnet.backbone.conv1.weight.detach().clone()
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    batch = training_batch(policy.config, batch_size=2)
    inverse_dynamics_losses = []
    for _ in range(10):
        loss, info = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        inverse_dynamics_losses.append(info["inverse_dynamics_loss"])
    assert not torch.equal(resnet.backbone.conv1.weight, first_conv)  # the backbone itself is trained
    assert inverse_dynamics_losses[-1] < 0.5 * inverse_dynamics_losses[0]


@pytest.mark.parametrize("unet_dim_mults", [(2, 4), (1,), (3, 1, 2)])
def test_any_unet_widths_train_and_plan(text_encoder, unet_dim_mults):
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, unet_dim_mults=unet_dim_mults))  # horizon 4
    policy.train()
    loss, _ = policy.forward(training_batch(policy.config))
    loss.backward()
    policy.eval()
    assert policy.predict_action_chunk(rollout_batch()).shape == (BATCH, 3, ACTION_DIM)


def test_delta_indices_cover_history_and_plan(text_encoder):
    config = tiny_config(text_encoder, n_obs_steps=2)
    assert config.observation_delta_indices == [-1, 0, 1, 2, 3]
    assert config.action_delta_indices == [0, 1, 2]
    assert config.drop_n_last_frames == config.horizon - 1


def test_lorel_conv_encoder_has_the_paper_shape_at_64px(text_encoder):
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=str(text_encoder),
        input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    encoder = LorelConvEncoder(config, in_channels=3)
    assert encoder.mlp[0].in_features == 1024  # 256 channels x 2 x 2 after 8 convs
    assert [m.out_features for m in encoder.mlp if isinstance(m, torch.nn.Linear)] == [512, 512, 512, 512, 128]
    assert encoder(torch.rand(2, 3, 64, 64)).shape == (2, 128)


@pytest.mark.parametrize(("init", "low", "high"), [("pytorch", 0.0, 1e-3), ("kaiming", 0.1, 1.0)])
def test_kaiming_init_lets_the_frame_through_the_paper_conv_stack(text_encoder, init, low, high):
    """How much the embedding of different frames differs, against its size, in a fresh 64 px encoder:
    PyTorch's default init drowns the frame in the layers' biases (about 1e-4), He's keeps it (about 0.3)."""
    torch.manual_seed(0)
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=str(text_encoder),
        image_encoder_init=init,
        input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    encoder = LorelConvEncoder(config, in_channels=3)
    with torch.no_grad():
        embeddings = encoder(torch.rand(64, 3, 64, 64))  # (64, hidden)
    spread = embeddings.std(dim=0).mean() / embeddings.abs().mean()
    assert low < spread < high
    if init == "kaiming":
        assert all(layer.bias.abs().max() == 0 for layer in encoder.modules() if isinstance(layer, torch.nn.Conv2d))


def test_keypoint_readout_locates_a_one_pixel_marker(text_encoder):
    """The reach goal is a pixel or two: the keypoint read-out must find where such a marker is."""
    torch.manual_seed(0)
    config = tiny_config(text_encoder, image_encoder_keypoints=8)
    image_size = config.image_size
    model = torch.nn.Sequential(LorelConvEncoder(config, in_channels=3), torch.nn.Linear(config.hidden_dim, 2))

    def marked_frames(count: int) -> tuple[torch.Tensor, torch.Tensor]:
        frames = torch.zeros(count, 3, image_size, image_size)
        rows, cols = torch.randint(0, image_size, (2, count))
        frames[torch.arange(count), 0, rows, cols] = 1.0
        return frames, torch.stack([rows, cols], dim=1).float() / (image_size - 1) * 2 - 1  # (count, 2) in [-1, 1]

    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(150):
        frames, positions = marked_frames(32)
        loss = ((model(frames) - positions) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    frames, positions = marked_frames(256)
    model.eval()
    with torch.no_grad():
        error = ((model(frames) - positions) ** 2).mean()
    assert error < 0.25 * positions.var(dim=0).mean()  # far better than answering the centre


def test_resnet_keypoints_need_more_than_one_feature_cell(text_encoder):
    config = tiny_config(text_encoder, vision_backbone="resnet18", image_size=64, image_encoder_keypoints=8)
    encoder = ResNetEncoder(config, in_channels=3)  # a 2x2 feature map at 64x64
    assert encoder.readout.in_features == 2 * 8
    assert encoder(torch.rand(2, 3, 64, 64)).shape == (2, config.hidden_dim)
    with pytest.raises(ValueError, match="more than one cell"):
        SkillDiffuserPolicy(
            tiny_config(text_encoder, vision_backbone="resnet18", image_size=32, image_encoder_keypoints=8)
        )


def test_too_small_images_for_the_conv_stack_are_a_clear_error(text_encoder):
    with pytest.raises(ValueError, match="too small for 4 conv layers"):
        SkillDiffuserPolicy(tiny_config(text_encoder, image_size=4))


def test_text_feature_cache_keeps_only_the_most_recent_instructions(text_encoder):
    encoder = FrozenTextEncoder(str(text_encoder), max_length=8, cache_size=2)
    cpu = torch.device("cpu")
    first, _ = encoder(["open the drawer"], cpu)
    # Three distinct instructions in one batch, more than the cache holds: all are still encoded.
    features, padding_mask = encoder(["press the button", "reach the goal", "press the button"], cpu)
    assert features.shape[0] == padding_mask.shape[0] == 3
    assert list(encoder._cache) == ["reach the goal", "press the button"]  # least recently used first
    again, _ = encoder(["open the drawer"], cpu)  # evicted, then encoded anew to the same features
    assert torch.equal(again, first)
    assert list(encoder._cache) == ["press the button", "open the drawer"]
