"""SkillDiffuser: interpretable hierarchical planning via skill abstractions (Liang et al., CVPR 2024).

language + observation -> skill predictor -> vector-quantized skill -> classifier-free-guided
diffusion planner over latent states -> inverse dynamics -> actions.

Where gradients flow (one backward of commitment + lambda * diffusion + inverse dynamics):
- commitment loss: skill predictor and observation encoder; the codebook moves by EMA only.
- diffusion loss: planner; and, through the straight-through quantized skill, the skill
  predictor and observation encoder. The latent states the planner denoises are detached,
  as in the paper, so the planner cannot reshape its own targets.
- inverse-dynamics loss: inverse-dynamics MLP and the observation encoder (its latents are not
  detached: this is what makes the latent states action-predictive).
- training-only auxiliary losses, when weighted in: behavior cloning (an action chunk from its
  first latent) and goal read-out (`observation.environment_state` from each planned latent) train
  their heads and the observation encoder.
- the frozen text encoder gets no gradient (its features are cached per instruction).
"""

import copy
import inspect
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_utils import SchedulerMixin
from lerobot.configs import NormalizationMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from .configuration_skilldiffuser import SkillDiffuserConfig
from .diagnostics import plan_quality
from .fast_inference import gemm_planner, resolve_precision
from .hub import build_model_card
from .nn_utils import evaluation_mode, forward_distinct, make_mlp
from .planner import SkillConditionedPlanner, make_noise_scheduler, make_sampler
from .replay_memory import ReplayMemory
from .skills import SkillCodebook, SkillPredictor
from .text_encoder import FrozenTextEncoder, instruction_list
from .vision import EnvStateEstimator, ObservationEncoder

TASK = "task"
# The networks trained by gradient, of which the model keeps an EMA copy for planning.
EMA_NETWORKS = ("observation_encoder", "skill_predictor", "planner", "inverse_dynamics")


class SkillDiffuserPolicy(PreTrainedPolicy):
    """SkillDiffuser as a lerobot policy.

    Rollouts: every `replan_every` steps the policy picks a skill from the instruction and the
    observation history, samples a latent plan with the EMA networks and queues the inverse-dynamics
    actions of that plan. `current_skill` holds the skill index (B,) of the plan being executed.
    """

    config_class = SkillDiffuserConfig
    name = "skilldiffuser"

    def __init__(self, config: SkillDiffuserConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        if config.cpu_threads is not None and torch.device(config.device).type == "cpu":
            torch.set_num_threads(config.cpu_threads)
        self.config = config
        self.model = SkillDiffuserModel(config)
        self.current_skill: Tensor | None = None
        self.reset()

    def get_optim_params(self) -> list[dict]:
        return self.model.optim_groups()

    def reset(self):
        """Clear the observation history and the action queue. Call it on `env.reset()`."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.config.observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.replan_every)
        self.current_skill = None
        # With `condition_on_episode_start`: the first observation since the reset, per key (B, ...).
        self._episode_start: dict[str, Tensor] | None = None

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """A SkillDiffuser card (paper, data, command, codebook usage, eval results), rendered offline."""
        return build_model_card(self, cfg=cfg, dataset_meta=dataset_meta)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a batch of chunks; see `SkillDiffuserModel.compute_loss` for shapes."""
        return self.model.compute_loss(batch)

    def update(self):
        """Called by lerobot-train after each optimizer step: advances the planner's EMA copy."""
        self.model.update_planner_ema()

    # Inference. `predict_skill` and `predict_action_chunk` take the same batch: `task` and, per
    # observation key, the current observation (B, ...) or a history (B, n_obs_steps, ...), current
    # last; a current observation stands for a history of n_obs_steps copies of it.

    @torch.no_grad()
    def predict_skill(self, batch: dict[str, Tensor | list[str]]) -> Tensor:
        """Skill index (B,) for the batch's instructions and observations. Stateless."""
        return self.model.predict_skill(self._history_from_batch(batch), _tasks(batch))

    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor | list[str]], noise: Tensor | None = None, skill_index: Tensor | None = None
    ) -> Tensor:
        """Plan and return its actions (B, horizon - 1, action_dim); `current_skill` is its skill.

        As lerobot's diffusion policy: after `select_action` has filled the observation history, the
        plan starts from that history; otherwise from the batch's observations, and no history is kept.

        Args:
            noise: optional initial plan noise (B, horizon, hidden_dim).
            skill_index: optional (B,) skill indices to plan with instead of the predicted skill.
        """
        history_filled = len(self._queues[self.config.observation_keys[0]]) > 0
        history = self._history_from_queues() if history_filled else self._history_from_batch(batch)
        # Without a filled history the batch's observations stand for the episode's start too.
        episode_start = self._episode_start if history_filled else None
        actions, self.current_skill = self.model.plan_actions(
            history, _tasks(batch), noise, skill_index, episode_start=episode_start
        )
        return actions

    @torch.no_grad()
    def select_action(
        self, batch: dict[str, Tensor | list[str]], noise: Tensor | None = None, skill_index: Tensor | None = None
    ) -> Tensor:
        """Next action (B, action_dim) for the current observations (B, ...).

        Pushes the observations onto the history and, when the queue of the current plan is empty,
        plans with `predict_action_chunk` and queues its first `replan_every` actions.

        Args:
            noise: optional initial plan noise (B, horizon, hidden_dim) for a new plan.
            skill_index: optional (B,) skill indices that a new plan uses instead of the predicted
                skill; passing them at every step forces the skill of every plan of the episode.
        """
        self._check_observation_keys(batch)
        observations = {key: batch[key] for key in self.config.observation_keys}
        if self.config.condition_on_episode_start and self._episode_start is None:
            self._episode_start = observations
        self._queues = populate_queues(self._queues, observations)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, noise, skill_index)  # (B, H - 1, A)
            self._queues[ACTION].extend(actions[:, : self.config.replan_every].transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _check_observation_keys(self, batch: dict) -> None:
        missing = [key for key in self.config.observation_keys if key not in batch]
        if missing:
            # The goal position is the one key that an env observes only when asked to.
            hint = " (MT10: evaluate with `--env.goal_state=true`)" if OBS_ENV_STATE in missing else ""
            raise ValueError(f"SkillDiffuser needs the observation keys {missing}, absent from the batch{hint}.")

    def _history_from_queues(self) -> dict[str, Tensor]:
        return {key: torch.stack(list(self._queues[key]), dim=1) for key in self.config.observation_keys}

    def _history_from_batch(self, batch: dict) -> dict[str, Tensor]:
        """Per observation key a history (B, n_obs_steps, ...) from a current observation or a history."""
        self._check_observation_keys(batch)
        n_obs = self.config.n_obs_steps
        history = {}
        for key in self.config.observation_keys:
            value, frame_ndim = batch[key], len(self.config.input_features[key].shape)
            if value.ndim == frame_ndim + 1:  # (B, ...): one current observation
                value = value.unsqueeze(1).expand(-1, n_obs, *value.shape[1:])
            elif value.ndim != frame_ndim + 2 or value.shape[1] != n_obs:
                raise ValueError(
                    f"`{key}` must be a current observation (B, ...) or a history of n_obs_steps={n_obs} "
                    f"frames (B, {n_obs}, ...); got shape {tuple(value.shape)}."
                )
            history[key] = value
        return history


class SkillDiffuserModel(nn.Module):
    """The networks, the training loss and the planner's sampling loop."""

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        self.config = config
        self.text_encoder = FrozenTextEncoder(
            config.text_encoder_name, config.tokenizer_max_length, config.text_feature_cache_size
        )
        self.observation_encoder = ObservationEncoder(config)
        self.skill_predictor = SkillPredictor(config, text_dim=self.text_encoder.hidden_size)
        self.codebook = SkillCodebook(config)
        self.planner = SkillConditionedPlanner(config)
        action_dim = config.action_feature.shape[0]
        self.inverse_dynamics = make_mlp(
            [config.inverse_dynamics_window * config.hidden_dim, *config.inverse_dynamics_hidden_dims, action_dim]
        )
        # Training only (see `behavior_cloning_loss_weight`): a chunk's actions from its first latent alone.
        self.behavior_cloning_head = (
            nn.Sequential(
                make_mlp([config.hidden_dim, *config.inverse_dynamics_hidden_dims, (config.horizon - 1) * action_dim]),
                nn.Unflatten(-1, (config.horizon - 1, action_dim)),
            )
            if config.behavior_cloning_loss_weight > 0
            else None
        )
        # Training only (see `goal_readout_loss_weight`): the environment state from each latent.
        self.goal_readout_head = (
            nn.Linear(config.hidden_dim, config.env_state_feature.shape[0])
            if config.goal_readout_loss_weight > 0
            else None
        )
        # With `estimate_env_state`: the environment state from the episode's first frame. Not in the
        # EMA copy: its estimate is an input to the networks there, as the observed state would be.
        self.env_state_estimator = EnvStateEstimator(config) if config.estimate_env_state else None
        # With `env_state_estimator_replay`: the episode-start frames and states replayed to it.
        self.env_state_memory = (
            ReplayMemory(config.env_state_estimator_memory) if config.env_state_estimator_replay > 0 else None
        )
        # The EMA copy that plans: every trained network, not the planner alone. The planner's
        # targets are the encoder's latents, which move as the encoder trains; a planner averaged
        # over past steps only fits latents averaged the same way, and the inverse dynamics that
        # decodes them must come from the same average.
        self.ema = nn.ModuleDict(
            {name: copy.deepcopy(getattr(self, name)) for name in EMA_NETWORKS}
        ).requires_grad_(False)
        self.noise_scheduler = make_noise_scheduler(config)
        # Built on first use, and again when the EMA planner's weights or the precision change.
        self._sampling_planner: tuple[tuple, nn.Module] | None = None
        # Optimizer steps seen by the EMA; a buffer, so that it survives checkpoints.
        self.register_buffer("planner_ema_step", torch.zeros((), dtype=torch.long))

    def optim_groups(self) -> list[dict]:
        """One Adam group per part; the planner's comes first and takes the optimizer's own `lr`
        (`--optimizer.lr`, preset to `planner_lr`), so that lerobot-train logs the planner's rate."""
        config = self.config
        estimator_has_own_lr = config.env_state_estimator_lr is not None
        encoders = [self.observation_encoder, *self.readout_heads, *([] if estimator_has_own_lr else self.estimators)]
        groups = [
            {"params": _trainable(self.planner)},
            {"params": _trainable(*encoders), "lr": config.observation_encoder_lr},
            {"params": _trainable(self.skill_predictor, self.codebook), "lr": config.skill_predictor_lr},
            {"params": _trainable(*self.action_heads), "lr": config.inverse_dynamics_lr},
        ]
        if estimator_has_own_lr:
            groups.append({"params": _trainable(*self.estimators), "lr": config.env_state_estimator_lr})
        return groups

    @property
    def action_heads(self) -> list[nn.Module]:
        """The networks that decode actions from latents: inverse dynamics, and the cloning head when on."""
        return [head for head in (self.inverse_dynamics, self.behavior_cloning_head) if head is not None]

    @property
    def readout_heads(self) -> list[nn.Module]:
        """The training-only heads that read a non-action target out of the latents: the goal read-out when on."""
        return [] if self.goal_readout_head is None else [self.goal_readout_head]

    @property
    def estimators(self) -> list[nn.Module]:
        """The networks that estimate an input the envs do not observe: the environment state's when on."""
        return [] if self.env_state_estimator is None else [self.env_state_estimator]

    # Latent states and skills.

    def network(self, name: str, ema: bool) -> nn.Module:
        """One of `EMA_NETWORKS`: the trained copy, or with `ema` the EMA copy that plans."""
        return self.ema[name] if ema else getattr(self, name)

    def encode_states(self, observations: dict[str, Tensor], ema: bool = False) -> Tensor:
        """Observations (B, T, ...) -> state embeddings (B, T, hidden)."""
        return self.network("observation_encoder", ema)(observations)

    @staticmethod
    def to_latent(state_embeddings: Tensor) -> Tensor:
        """The planner's latent states: LayerNorm'd state embeddings squashed into (-1, 1)."""
        return torch.tanh(F.layer_norm(state_embeddings, state_embeddings.shape[-1:]))

    def skill_vector(self, state_history: Tensor, tasks: list[str], ema: bool = False) -> Tensor:
        """State history (B, n_obs_steps, hidden) and instructions -> unquantized skill (B, hidden)."""
        text_features, text_padding = self.text_encoder(tasks, state_history.device)
        return self.network("skill_predictor", ema)(text_features, text_padding, state_history)

    def predict_skill(self, observations: dict[str, Tensor], tasks: list[str]) -> Tensor:
        """Observation history (B, n_obs_steps, ...) -> skill index (B,), with the EMA networks in eval mode."""
        with evaluation_mode(self):
            observations, _, _ = self.with_env_state_estimate(observations)
            _, indices = self._planning_skill(self.encode_states(observations, ema=True), tasks)
        return indices

    def _planning_skill(self, states: Tensor, tasks: list[str]) -> tuple[Tensor, Tensor]:
        """State history (B, n_obs_steps, hidden) -> the quantized skill (B, hidden) and its index (B,)."""
        quantized, indices, _ = self.codebook(self.skill_vector(states, tasks, ema=True))
        return quantized, indices

    # Training.

    def observations_from_batch(self, batch: dict) -> dict[str, Tensor]:
        """The history and plan frames (B, n_obs_steps + H - 1, ...) of a training batch.

        The batch's frames are those of `observation_delta_indices`: with `condition_on_episode_start`
        the episode's first frame comes before them (`episode_start_from_batch`).
        """
        config = self.config
        expected_frames = config.episode_start_frames + config.n_obs_steps + config.horizon - 1
        observations = {}
        for key in config.observation_keys:
            if key not in batch:
                raise ValueError(f"SkillDiffuser needs `{key}` in the training batch.")
            if batch[key].shape[1] != expected_frames:
                raise ValueError(
                    f"`{key}` has {batch[key].shape[1]} frames per sample, expected {expected_frames} (the "
                    "episode's first frame with condition_on_episode_start, then n_obs_steps + horizon - 1): "
                    "load the dataset with the policy's `observation_delta_indices`."
                )
            observations[key] = batch[key][:, config.episode_start_frames :]
        return observations

    def episode_start_from_batch(self, batch: dict) -> dict[str, Tensor] | None:
        """Per observation key the episode's first frame (B, ...) of each training sample, or None
        without `condition_on_episode_start`."""
        if not self.config.condition_on_episode_start:
            return None
        self.observations_from_batch(batch)  # the same checks
        return {key: batch[key][:, 0] for key in self.config.observation_keys}

    def episode_start_latent(self, episode_start: dict[str, Tensor] | None, ema: bool = False) -> Tensor | None:
        """The planner's latent (B, hidden) of the episode's first observations (B, ...), or None."""
        if episode_start is None:
            return None
        frames = {key: value.unsqueeze(1) for key, value in episode_start.items()}  # (B, 1, ...)
        return self.to_latent(self.encode_states(frames, ema)[:, 0])

    def with_env_state_estimate(
        self, observations: dict[str, Tensor], episode_start: dict[str, Tensor] | None = None
    ) -> tuple[dict[str, Tensor], dict[str, Tensor] | None, Tensor | None]:
        """With `estimate_env_state`: the observations (B, T, ...) and the episode's first ones (B, ...)
        per key, each with the environment state estimated from those first frames (from the current
        ones without them) added, detached; and the estimate (B, env_dim) itself, with its gradient
        (with `env_state_estimate_per_frame` each frame's: see `_with_per_frame_env_state_estimates`).
        Otherwise the inputs unchanged and None."""
        if self.env_state_estimator is None:
            return observations, episode_start, None
        if self.config.env_state_estimate_per_frame:
            return self._with_per_frame_env_state_estimates(observations, episode_start)
        first = {key: frames[:, -1] for key, frames in observations.items()} if episode_start is None else episode_start
        estimate = self.env_state_estimator({key: first[key] for key in self.observation_encoder.image_keys})
        steps = observations[self.observation_encoder.image_keys[0]].shape[1]  # T
        observations = {**observations, OBS_ENV_STATE: estimate.detach().unsqueeze(1).expand(-1, steps, -1)}
        if episode_start is not None:
            episode_start = {**episode_start, OBS_ENV_STATE: estimate.detach()}
        return observations, episode_start, estimate

    def _with_per_frame_env_state_estimates(
        self, observations: dict[str, Tensor], episode_start: dict[str, Tensor] | None
    ) -> tuple[dict[str, Tensor], dict[str, Tensor] | None, Tensor]:
        """`with_env_state_estimate` with `env_state_estimate_per_frame`: each frame its own estimate; the
        estimates (B, 1 + T, env_dim) with the episode's first frame's first, (B, T, env_dim) without it."""
        estimates = self.estimate_env_state_per_frame(observations)  # (B, T, env_dim)
        observations = {**observations, OBS_ENV_STATE: estimates.detach()}
        if episode_start is None:
            return observations, None, estimates
        first = self.estimate_env_state_per_frame({key: value.unsqueeze(1) for key, value in episode_start.items()})
        episode_start = {**episode_start, OBS_ENV_STATE: first[:, 0].detach()}
        return observations, episode_start, torch.cat([first, estimates], dim=1)

    def estimate_env_state_per_frame(self, observations: dict[str, Tensor]) -> Tensor:
        """Observations (B, T, ...) -> the environment state estimated from each frame (B, T, env_dim), each
        dimension offset from its robot-state value with `env_state_offset_state_dims`."""
        keys = self.observation_encoder.image_keys
        batch_size = observations[keys[0]].shape[0]
        frames = {key: observations[key].flatten(0, 1) for key in keys}  # (B T, C, h, w)
        estimates = self.env_state_estimator(frames).unflatten(0, (batch_size, -1))  # (B, T, env_dim)
        dims = self.config.env_state_offset_state_dims
        return estimates if dims is None else estimates + observations[OBS_STATE][..., dims]

    def env_state_training_samples(
        self, batch: dict, episode_start: dict[str, Tensor], observations: dict[str, Tensor], estimate: Tensor
    ) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """The estimator's training samples of a batch: its estimates (N, env_dim), the camera frames
        (N, C, h, w) per key they were made from and those frames' recorded states (N, env_dim). N = B:
        each sample's episode-start frame, whose `estimate` (B, env_dim) the policy embeds; with
        `env_state_estimator_every_frame` N = 2B, each sample's current frame after them."""
        config = self.config
        keys = self.observation_encoder.image_keys
        frames = {key: episode_start[key] for key in keys}
        target = batch[OBS_ENV_STATE][:, 0]  # (B, env_dim): the episode's first frame's
        if not config.env_state_estimator_every_frame:
            return estimate, frames, target
        current = {key: observations[key][:, config.n_obs_steps - 1] for key in keys}  # (B, C, h, w)
        current_target = batch[OBS_ENV_STATE][:, config.episode_start_frames + config.n_obs_steps - 1]
        return (
            torch.cat([estimate, self.env_state_estimator(current)]),
            {key: torch.cat([frames[key], current[key]]) for key in keys},
            torch.cat([target, current_target]),
        )

    def env_state_estimate_loss(self, estimate: Tensor, frames: dict[str, Tensor], target: Tensor) -> Tensor:
        """The estimator's MSE: its estimate (N, env_dim) from the camera frames (N, C, h, w) per key
        against their recorded state (N, env_dim); with `env_state_estimator_replay`, in training, over
        those and as many more frames replayed from the memory, which first stores these."""
        if self.env_state_memory is None or not self.training:
            return F.mse_loss(estimate, target)
        self.env_state_memory.add({**frames, OBS_ENV_STATE: target})
        replayed = self.env_state_memory.sample(self.config.env_state_estimator_replay)
        replayed_target = replayed.pop(OBS_ENV_STATE)  # (replay, env_dim)
        # Drawn with replacement, the replayed frames repeat (a few hundred episodes' first frames): each
        # distinct one goes through the estimator once (the same loss and gradients), unless a random shift
        # makes the repeats differ.
        if self.config.image_random_shift == 0:
            replayed_estimates = forward_distinct(self.env_state_estimator, replayed)  # (replay, env_dim)
        else:
            replayed_estimates = self.env_state_estimator(replayed)
        estimates = torch.cat([estimate, replayed_estimates])  # (N + replay, env_dim)
        return F.mse_loss(estimates, torch.cat([target, replayed_target]))

    def compute_loss(self, batch: dict) -> tuple[Tensor, dict[str, float]]:
        """
        Args:
            batch: `task` (list[str] of length B); per camera frames (B, n_obs_steps + H - 1, C, h, w)
                (the states alike with `use_state`, `use_env_state`), the history first, then the current
                frame and the H - 1 frames after it, all after the episode's first frame with
                `condition_on_episode_start`; `action` (B, H - 1, action_dim); lerobot's `*_is_pad`
                masks when present. With `estimate_env_state` the recorded environment state is the
                estimator's target only.
        Returns:
            The total loss and a dict of floats: each loss term and the codebook usage of the batch;
            every `plan_quality_every` steps also the plan quality (see `diagnostics`).
        """
        config = self.config
        tasks = _tasks(batch)
        n_obs = config.n_obs_steps
        observations, episode_start_frames, env_state_estimate = self.with_env_state_estimate(
            self.observations_from_batch(batch), self.episode_start_from_batch(batch)
        )
        if ACTION not in batch:
            raise ValueError("SkillDiffuser needs `action` in the training batch.")

        states = self.encode_states(observations)  # (B, n_obs + H - 1, hidden)
        skill = self.skill_vector(states[:, :n_obs], tasks)  # (B, hidden)
        quantized, indices, commitment_loss = self.codebook(skill)
        latents = self.to_latent(states[:, n_obs - 1 :])  # (B, H, hidden)
        episode_start = self.episode_start_latent(episode_start_frames)  # (B, hidden) or None

        # The batch's per-frame entries (masks, goals) start with the episode's first frame when on.
        plan_offset = config.episode_start_frames + n_obs - 1
        plan_is_pad = _padding_mask(batch, self.observation_encoder.image_keys[0], latents.shape[:2], plan_offset)
        diffusion_loss = self._diffusion_loss(latents.detach(), latents[:, 0], quantized, plan_is_pad, episode_start)

        predicted_actions = self.decode_actions(latents)  # (B, H - 1, action_dim)
        action_is_pad = batch.get(f"{ACTION}_is_pad")
        inverse_dynamics_loss = _masked_mse(predicted_actions, batch[ACTION], action_is_pad)

        loss = commitment_loss + config.diffusion_loss_weight * diffusion_loss + inverse_dynamics_loss
        info = {
            "commitment_loss": commitment_loss.item(),
            "diffusion_loss": diffusion_loss.item(),
            "inverse_dynamics_loss": inverse_dynamics_loss.item(),
            **self.codebook.usage(indices),
        }
        if self.behavior_cloning_head is not None:
            cloned_actions = self.behavior_cloning_head(latents[:, 0])  # (B, H - 1, action_dim)
            behavior_cloning_loss = _masked_mse(cloned_actions, batch[ACTION], action_is_pad)
            loss = loss + config.behavior_cloning_loss_weight * behavior_cloning_loss
            info["behavior_cloning_loss"] = behavior_cloning_loss.item()
        if env_state_estimate is not None:
            if OBS_ENV_STATE not in batch:
                raise ValueError(f"`estimate_env_state` needs `{OBS_ENV_STATE}` in the training batch.")
            if config.env_state_estimate_per_frame:  # every frame's estimate against its recorded state
                estimate_loss = F.mse_loss(env_state_estimate, batch[OBS_ENV_STATE])
            else:
                estimate_loss = self.env_state_estimate_loss(
                    *self.env_state_training_samples(batch, episode_start_frames, observations, env_state_estimate)
                )
            loss = loss + estimate_loss  # unweighted: the estimator shares no parameters with the other terms
            info["env_state_estimate_loss"] = estimate_loss.item()
        if self.goal_readout_head is not None:
            if OBS_ENV_STATE not in batch:
                raise ValueError(f"`goal_readout_loss_weight` > 0 needs `{OBS_ENV_STATE}` in the training batch.")
            if config.goal_readout_latents == "episode_start":
                goal = batch[OBS_ENV_STATE][:, 0]  # (B, env_dim): the episode's first frame
                goal_readout_loss = F.mse_loss(self.goal_readout_head(episode_start), goal)
            else:
                goal = batch[OBS_ENV_STATE][:, plan_offset:]  # (B, H, env_dim): the plan's frames
                goal_readout_loss = _masked_mse(self.goal_readout_head(latents), goal, plan_is_pad)
            loss = loss + config.goal_readout_loss_weight * goal_readout_loss
            info["goal_readout_loss"] = goal_readout_loss.item()
        # `planner_ema_step` counts the optimizer steps before this one: probing on the last step of
        # each `plan_quality_every` lands the numbers in lerobot-train's log of that step.
        step = int(self.planner_ema_step)
        if config.plan_quality_every > 0 and step > 0 and (step + 1) % config.plan_quality_every == 0:
            info.update(self._plan_quality_probe(batch, seed=step))
        return loss, info

    def _plan_quality_probe(self, batch: dict, seed: int) -> dict[str, float]:
        """Plan quality on the first `plan_quality_batch_size` chunks of a training batch."""
        size = self.config.plan_quality_batch_size
        keys = [*self.config.observation_keys, ACTION, f"{ACTION}_is_pad", TASK]
        probe = {key: batch[key][:size] for key in keys if key in batch}
        generator = torch.Generator(device=batch[ACTION].device).manual_seed(seed)
        quality = plan_quality(self, probe, generator=generator)
        return {
            "plan_quality": quality.plan,
            "first_action_quality": quality.first_action,
            "skill_task_mi": quality.skill_task_mutual_information,
        }

    def _diffusion_loss(
        self,
        latents: Tensor,
        current_state: Tensor,
        skill: Tensor,
        plan_is_pad: Tensor | None,
        episode_start: Tensor | None = None,
    ) -> Tensor:
        """Denoising loss on detached latent plans (B, H, D); the first state is given, not denoised.

        `current_state` (B, D) is the plan's first latent with its gradient, and `episode_start` (B, D)
        the episode's first (with `condition_on_episode_start`): through the planner's state
        condition the diffusion loss trains the encoder to represent what the plan depends on.
        """
        batch_size = latents.shape[0]
        noise = torch.randn_like(latents)
        timestep = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (batch_size,), device=latents.device
        )
        noisy = self.noise_scheduler.add_noise(latents, noise, timestep)
        noisy = torch.cat([latents[:, :1], noisy[:, 1:]], dim=1)  # inpaint the current state
        keep_condition = torch.bernoulli(
            torch.full((batch_size,), 1.0 - self.config.condition_dropout, device=latents.device)
        )
        predicted = self.planner(noisy, timestep, skill, keep_condition, current_state, episode_start)
        target = {
            "epsilon": noise,
            "sample": latents,
            "v_prediction": self.noise_scheduler.get_velocity(latents, noise, timestep),
        }[self.config.prediction_type]
        is_pad = torch.zeros_like(latents[..., 0], dtype=torch.bool) if plan_is_pad is None else plan_is_pad
        return _masked_mse(predicted[:, 1:], target[:, 1:], is_pad[:, 1:])

    @torch.no_grad()
    def update_planner_ema(self) -> None:
        self.planner_ema_step += 1
        step = int(self.planner_ema_step)
        if step % self.config.planner_ema_update_every != 0:
            return
        averaging = step >= self.config.planner_ema_start_step
        for name in EMA_NETWORKS:
            ema_network, network = self.ema[name], getattr(self, name)
            for ema_param, param in zip(ema_network.parameters(), network.parameters(), strict=True):
                if averaging:
                    ema_param.lerp_(param, 1.0 - self.config.planner_ema_decay)
                else:
                    ema_param.copy_(param)
            # Buffers (normalization statistics, counters) are copied, not averaged.
            for ema_buffer, buffer in zip(ema_network.buffers(), network.buffers(), strict=True):
                ema_buffer.copy_(buffer)

    # Planning.

    def sampler(self) -> SchedulerMixin:
        """A fresh diffusers scheduler of `noise_scheduler_type` for one plan, its timesteps set.

        Fresh per plan (about 0.4 ms), so that it always follows the config and a multistep
        solver carries nothing over from the previous plan.
        """
        sampler = make_sampler(self.config)
        sampler.set_timesteps(self.config.num_inference_steps or self.config.num_train_timesteps)
        return sampler

    def sampling_planner(self, device: torch.device) -> nn.Module:
        """The EMA planner as it samples: a `gemm_planner` copy in the `inference_precision`.

        Rebuilt when the EMA planner's weights change: a tensor's `_version` counts its in-place
        writes, which is how both the EMA update and `load_state_dict` change them.
        """
        planner = self.ema["planner"]
        dtype = resolve_precision(self.config.inference_precision, device)
        key = (device, dtype, tuple(param._version for param in planner.parameters()))
        if self._sampling_planner is None or self._sampling_planner[0] != key:
            self._sampling_planner = (key, gemm_planner(planner, dtype))
        return self._sampling_planner[1]

    def guided_prediction(
        self,
        planner: nn.Module,
        noisy_plan: Tensor,
        timestep: Tensor,
        skill: Tensor,
        episode_start: Tensor | None = None,
    ) -> Tensor:
        """Classifier-free guidance, u + w * (c - u), shapes (B, H, D): both branches in one batch of 2B."""
        batch_size = noisy_plan.shape[0]
        keep = torch.ones(2 * batch_size, device=noisy_plan.device)
        keep[batch_size:] = 0.0
        current_state = noisy_plan[:, 0].repeat(2, 1)
        episode_start = None if episode_start is None else episode_start.repeat(2, 1)
        predictions = planner(
            noisy_plan.repeat(2, 1, 1), timestep.repeat(2), skill.repeat(2, 1), keep, current_state, episode_start
        )
        conditional, unconditional = predictions.chunk(2)
        return unconditional + self.config.guidance_weight * (conditional - unconditional)

    def sample_plan(
        self,
        current_latent: Tensor,
        skill: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        episode_start: Tensor | None = None,
    ) -> Tensor:
        """Denoise a latent plan (B, H, D) whose first state is `current_latent` (B, D).

        `noise` (B, H, D) is the initial plan; otherwise it is drawn, from `generator` when given
        (which then also draws the sampler's own noise), so that a plan can be reproduced without
        touching the global RNG. `episode_start` (B, D): the episode's first latent, which a planner
        with `condition_on_episode_start` needs.
        """
        batch_size, dim = current_latent.shape
        device = current_latent.device
        sampler, planner = self.sampler(), self.sampling_planner(device)
        # 1. Start from Gaussian noise, scaled as the sampler's first step expects (1 for these betas).
        if noise is None:
            noise = torch.randn(batch_size, self.config.horizon, dim, device=device, generator=generator)
        plan = noise * sampler.init_noise_sigma
        # The stochastic samplers draw from `generator`; UniPC draws nothing and takes no generator.
        step_noise = {"generator": generator} if "generator" in inspect.signature(sampler.step).parameters else {}
        for t in sampler.timesteps:
            # 2. Fix the first state to the current latent (inpainting).
            plan = torch.cat([current_latent[:, None], plan[:, 1:]], dim=1)
            # 3. Predict with classifier-free guidance and step back.
            timestep = torch.full((batch_size,), int(t), dtype=torch.long, device=device)
            prediction = self.guided_prediction(planner, plan, timestep, skill, episode_start)
            plan = sampler.step(prediction, t, plan, **step_noise).prev_sample
        return torch.cat([current_latent[:, None], plan[:, 1:]], dim=1)

    def decode_actions(self, latent_plan: Tensor, ema: bool = False) -> Tensor:
        """Inverse dynamics on each window of `inverse_dynamics_window` (k) consecutive latent states,
        the last state repeated past the plan's end: (B, H, D) -> (B, H - 1, action_dim)."""
        k = self.config.inverse_dynamics_window
        horizon = latent_plan.shape[1]
        padded = torch.cat([latent_plan, latent_plan[:, -1:].expand(-1, k - 2, -1)], dim=1)  # (B, H + k - 2, D)
        windows = torch.cat([padded[:, i : i + horizon - 1] for i in range(k)], dim=-1)  # (B, H - 1, k * D)
        return self.network("inverse_dynamics", ema)(windows)

    def plan_actions(
        self,
        observations: dict[str, Tensor],
        tasks: list[str],
        noise: Tensor | None = None,
        skill_index: Tensor | None = None,
        generator: torch.Generator | None = None,
        episode_start: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Observation history (B, n_obs_steps, ...) -> actions (B, H - 1, action_dim) and skill indices (B,).

        Samples a plan (`sample_plan`) with the EMA networks, in eval mode, and decodes its actions.
        With `skill_index` (B,) the plan uses those codebook entries instead of the predicted skill.
        With `condition_on_episode_start` the plan is conditioned on `episode_start`, the episode's
        first observations (B, ...) per key; without them, on the current observations. With
        `estimate_env_state` the environment state is estimated from the same frames.
        Actions are in the normalized space, clamped to [-1, 1] when actions are min-max normalized.
        """
        with evaluation_mode(self):
            observations, episode_start, _ = self.with_env_state_estimate(observations, episode_start)
            states = self.encode_states(observations, ema=True)  # (B, n_obs, hidden)
            if skill_index is None:
                skill, chosen = self._planning_skill(states, tasks)
            else:
                chosen = skill_index.to(states.device)
                skill = self.codebook.embed(chosen)
            current_latent = self.to_latent(states[:, -1])  # (B, hidden)
            start_latent = None
            if self.config.condition_on_episode_start:
                start_latent = self.episode_start_latent(episode_start, ema=True) if episode_start else current_latent
            latent_plan = self.sample_plan(current_latent, skill, noise, generator, start_latent)  # (B, H, hidden)
            actions = self.decode_actions(latent_plan, ema=True)
        if self.config.normalization_mapping["ACTION"] == NormalizationMode.MIN_MAX:
            actions = actions.clamp(-1.0, 1.0)
        return actions, chosen


def _tasks(batch: dict) -> list[str]:
    return instruction_list(batch.get(TASK))


def _padding_mask(batch: dict, key: str, shape: torch.Size, offset: int) -> Tensor | None:
    """lerobot's `{key}_is_pad` (B, T) sliced to the plan's frames (B, H), or None if absent."""
    is_pad = batch.get(f"{key}_is_pad")
    return None if is_pad is None else is_pad[:, offset : offset + shape[1]]


def _masked_mse(prediction: Tensor, target: Tensor, is_pad: Tensor | None) -> Tensor:
    """Mean squared error over the entries whose step (the first two dims) is not padding."""
    error = F.mse_loss(prediction, target, reduction="none").mean(dim=-1)  # (B, T)
    if is_pad is None:
        return error.mean()
    valid = (~is_pad).float()
    return (error * valid).sum() / valid.sum().clamp_min(1.0)


def _trainable(*modules: nn.Module) -> list[nn.Parameter]:
    return [p for module in modules for p in module.parameters() if p.requires_grad]

