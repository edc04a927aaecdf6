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
- the frozen text encoder gets no gradient (its features are cached per instruction).
"""

import copy
from collections import deque

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import NormalizationMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .configuration_skilldiffuser import SkillDiffuserConfig
from .hub import build_model_card
from .nn_utils import make_mlp
from .planner import SkillConditionedPlanner, make_noise_scheduler
from .skills import SkillCodebook, SkillPredictor
from .text_encoder import FrozenTextEncoder, instruction_list
from .vision import ObservationEncoder

TASK = "task"


class SkillDiffuserPolicy(PreTrainedPolicy):
    """SkillDiffuser as a lerobot policy.

    Rollouts: every `replan_every` steps the policy picks a skill from the instruction and the
    observation history, samples a latent plan with the EMA planner and queues the inverse-dynamics
    actions of that plan. `current_skill` holds the skill index (B,) of the plan being executed.
    """

    config_class = SkillDiffuserConfig
    name = "skilldiffuser"

    def __init__(self, config: SkillDiffuserConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = SkillDiffuserModel(config)
        self.current_skill: Tensor | None = None
        self.reset()

    def get_optim_params(self) -> list[dict]:
        return self.model.optim_groups()

    def reset(self):
        """Clear the observation history and the action queue. Call it on `env.reset()`."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self._observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.replan_every)
        self.current_skill = None

    @property
    def _observation_keys(self) -> list[str]:
        keys = list(self.config.image_features)
        if self.config.use_state:
            keys.append(OBS_STATE)
        return keys

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """A SkillDiffuser card (paper, data, command, codebook usage, eval results), rendered offline."""
        return build_model_card(self, cfg=cfg, dataset_meta=dataset_meta)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a batch of chunks; see `SkillDiffuserModel.compute_loss` for shapes."""
        return self.model.compute_loss(batch)

    def update(self):
        """Called by lerobot-train after each optimizer step: advances the planner's EMA copy."""
        self.model.update_planner_ema()

    @torch.no_grad()
    def predict_skill(self, batch: dict[str, Tensor | list[str]]) -> Tensor:
        """Skill index (B,) for `task` and observation histories (B, n_obs_steps, ...), current last.

        Stateless: it neither reads nor changes the rollout history.
        """
        return self.model.predict_skill(batch, _tasks(batch))

    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor | list[str]], noise: Tensor | None = None, skill_index: Tensor | None = None
    ) -> Tensor:
        """Plan from current observations (B, ...) and return its actions (B, horizon - 1, action_dim).

        Args:
            batch: current observations and `task` strings; pushed onto the observation history.
            noise: optional initial plan noise (B, horizon, hidden_dim).
            skill_index: optional (B,) skill indices to plan with instead of the predicted skill.
        """
        history = self._push_history(batch)
        return self._plan(history, _tasks(batch), noise, skill_index)

    @torch.no_grad()
    def select_action(
        self, batch: dict[str, Tensor | list[str]], noise: Tensor | None = None, skill_index: Tensor | None = None
    ) -> Tensor:
        """Next action (B, action_dim); replans when the queue of the current plan is empty.

        Args:
            batch: current observations and `task` strings; pushed onto the observation history.
            noise: optional initial plan noise (B, horizon, hidden_dim) for a new plan.
            skill_index: optional (B,) skill indices that a new plan uses instead of the predicted
                skill; passing them at every step forces the skill of every plan of the episode.
        """
        history = self._push_history(batch)
        if len(self._queues[ACTION]) == 0:
            actions = self._plan(history, _tasks(batch), noise, skill_index)  # (B, H - 1, A)
            self._queues[ACTION].extend(actions[:, : self.config.replan_every].transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _push_history(self, batch: dict[str, Tensor | list[str]]) -> dict[str, Tensor]:
        missing = [key for key in self._observation_keys if key not in batch]
        if missing:
            raise ValueError(f"SkillDiffuser needs the observation keys {missing}, absent from the batch.")
        self._queues = populate_queues(self._queues, {key: batch[key] for key in self._observation_keys})
        return {key: torch.stack(list(self._queues[key]), dim=1) for key in self._observation_keys}

    def _plan(
        self, history: dict[str, Tensor], tasks: list[str], noise: Tensor | None, skill_index: Tensor | None
    ) -> Tensor:
        actions, skills = self.model.plan(history, tasks, noise=noise, skill_index=skill_index)
        self.current_skill = skills
        return actions


class SkillDiffuserModel(nn.Module):
    """The networks, the training loss and the planner's sampling loop."""

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        self.config = config
        self.text_encoder = FrozenTextEncoder(config.text_encoder_name, config.tokenizer_max_length)
        self.observation_encoder = ObservationEncoder(config)
        self.skill_predictor = SkillPredictor(config, text_dim=self.text_encoder.hidden_size)
        self.codebook = SkillCodebook(config)
        self.planner = SkillConditionedPlanner(config)
        self.ema_planner = copy.deepcopy(self.planner).requires_grad_(False)
        self.inverse_dynamics = make_mlp(
            [2 * config.hidden_dim, *config.inverse_dynamics_hidden_dims, config.action_feature.shape[0]]
        )
        self.noise_scheduler = make_noise_scheduler(config)
        # Optimizer steps seen by the EMA; a buffer, so that it survives checkpoints.
        self.register_buffer("planner_ema_step", torch.zeros((), dtype=torch.long))

    def optim_groups(self) -> list[dict]:
        skill_modules = [self.observation_encoder, self.skill_predictor, self.codebook]
        return [
            {"params": _trainable(*skill_modules), "lr": self.config.skill_predictor_lr},
            {"params": _trainable(self.planner), "lr": self.config.planner_lr},
            {"params": _trainable(self.inverse_dynamics), "lr": self.config.inverse_dynamics_lr},
        ]

    # Latent states and skills.

    def encode_states(self, observations: dict[str, Tensor]) -> Tensor:
        """Observations (B, T, ...) -> state embeddings (B, T, hidden)."""
        return self.observation_encoder(observations)

    @staticmethod
    def to_latent(state_embeddings: Tensor) -> Tensor:
        """The planner's latent states: LayerNorm'd state embeddings squashed into (-1, 1)."""
        return torch.tanh(F.layer_norm(state_embeddings, state_embeddings.shape[-1:]))

    def skill_vector(self, state_history: Tensor, tasks: list[str]) -> Tensor:
        """State history (B, n_obs_steps, hidden) and instructions -> unquantized skill (B, hidden)."""
        text_features, text_padding = self.text_encoder(tasks, state_history.device)
        return self.skill_predictor(text_features, text_padding, state_history)

    def predict_skill(self, observations: dict[str, Tensor], tasks: list[str]) -> Tensor:
        """Observation history (B, n_obs_steps, ...) -> skill index (B,)."""
        _, indices, _ = self.codebook(self.skill_vector(self.encode_states(observations), tasks))
        return indices

    # Training.

    def compute_loss(self, batch: dict) -> tuple[Tensor, dict[str, float]]:
        """
        Args:
            batch: `task` (list[str] of length B); per camera frames (B, n_obs_steps + H - 1, C, h, w)
                (`observation.state` alike when `use_state`), the history first, then the current
                frame and the H - 1 frames after it; `action` (B, H - 1, action_dim); lerobot's
                `*_is_pad` masks when present.
        Returns:
            The total loss and a dict of floats: each loss term and the codebook usage of the batch.
        """
        config = self.config
        tasks = _tasks(batch)
        n_obs, horizon = config.n_obs_steps, config.horizon
        expected_frames = n_obs + horizon - 1
        observations = {}
        for key in self.observation_encoder.image_keys + ([OBS_STATE] if config.use_state else []):
            if key not in batch:
                raise ValueError(f"SkillDiffuser needs `{key}` in the training batch.")
            if batch[key].shape[1] != expected_frames:
                raise ValueError(
                    f"`{key}` has {batch[key].shape[1]} frames per sample, expected n_obs_steps + horizon - 1 = "
                    f"{expected_frames}: load the dataset with the policy's `observation_delta_indices`."
                )
            observations[key] = batch[key]
        if ACTION not in batch:
            raise ValueError("SkillDiffuser needs `action` in the training batch.")

        states = self.encode_states(observations)  # (B, n_obs + H - 1, hidden)
        skill = self.skill_vector(states[:, :n_obs], tasks)  # (B, hidden)
        quantized, indices, commitment_loss = self.codebook(skill)
        latents = self.to_latent(states[:, n_obs - 1 :])  # (B, H, hidden)

        plan_is_pad = _padding_mask(batch, self.observation_encoder.image_keys[0], latents.shape[:2], n_obs - 1)
        diffusion_loss = self._diffusion_loss(latents.detach(), quantized, plan_is_pad)

        predicted_actions = self.inverse_dynamics(torch.cat([latents[:, :-1], latents[:, 1:]], dim=-1))
        action_is_pad = batch.get(f"{ACTION}_is_pad")
        inverse_dynamics_loss = _masked_mse(predicted_actions, batch[ACTION], action_is_pad)

        loss = commitment_loss + config.diffusion_loss_weight * diffusion_loss + inverse_dynamics_loss
        info = {
            "commitment_loss": commitment_loss.item(),
            "diffusion_loss": diffusion_loss.item(),
            "inverse_dynamics_loss": inverse_dynamics_loss.item(),
            **self.codebook.usage(indices),
        }
        return loss, info

    def _diffusion_loss(self, latents: Tensor, skill: Tensor, plan_is_pad: Tensor | None) -> Tensor:
        """Epsilon-prediction loss on latent plans (B, H, D); the first state is given, not denoised."""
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
        predicted = self.planner(noisy, timestep, skill, keep_condition)
        is_pad = torch.zeros_like(latents[..., 0], dtype=torch.bool) if plan_is_pad is None else plan_is_pad
        return _masked_mse(predicted[:, 1:], noise[:, 1:], is_pad[:, 1:])

    @torch.no_grad()
    def update_planner_ema(self) -> None:
        self.planner_ema_step += 1
        step = int(self.planner_ema_step)
        if step % self.config.planner_ema_update_every != 0:
            return
        for ema_tensor, tensor in _paired_tensors(self.ema_planner, self.planner):
            if step < self.config.planner_ema_start_step:
                ema_tensor.copy_(tensor)
            else:
                ema_tensor.lerp_(tensor, 1.0 - self.config.planner_ema_decay)

    # Planning.

    def guided_noise(self, noisy_plan: Tensor, timestep: Tensor, skill: Tensor) -> Tensor:
        """Classifier-free guidance with the EMA planner: eps_u + w * (eps_c - eps_u), shapes (B, H, D)."""
        batch_size = noisy_plan.shape[0]
        keep = torch.cat([torch.ones(batch_size), torch.zeros(batch_size)]).to(noisy_plan.device)
        eps = self.ema_planner(
            noisy_plan.repeat(2, 1, 1), timestep.repeat(2), skill.repeat(2, 1), keep
        )
        eps_conditional, eps_unconditional = eps.chunk(2)
        return eps_unconditional + self.config.guidance_weight * (eps_conditional - eps_unconditional)

    def sample_plan(self, current_latent: Tensor, skill: Tensor, noise: Tensor | None = None) -> Tensor:
        """Denoise a latent plan (B, H, D) whose first state is `current_latent` (B, D)."""
        batch_size, dim = current_latent.shape
        scheduler = self.noise_scheduler
        scheduler.set_timesteps(self.config.num_inference_steps or self.config.num_train_timesteps)
        # 1. Start from Gaussian noise.
        plan = noise if noise is not None else torch.randn(
            batch_size, self.config.horizon, dim, device=current_latent.device
        )
        for t in scheduler.timesteps:
            # 2. Fix the first state to the current latent (inpainting).
            plan = torch.cat([current_latent[:, None], plan[:, 1:]], dim=1)
            # 3. Predict the noise with classifier-free guidance and step back.
            timestep = torch.full((batch_size,), int(t), dtype=torch.long, device=plan.device)
            eps = self.guided_noise(plan, timestep, skill)
            plan = scheduler.step(eps, t, plan).prev_sample
        return torch.cat([current_latent[:, None], plan[:, 1:]], dim=1)

    def plan(
        self,
        observations: dict[str, Tensor],
        tasks: list[str],
        noise: Tensor | None = None,
        skill_index: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Observation history (B, n_obs_steps, ...) -> actions (B, H - 1, action_dim) and skill indices (B,).

        With `skill_index` (B,) the plan uses those codebook entries instead of the predicted skill.
        Actions are in the normalized space, clamped to [-1, 1] when actions are min-max normalized.
        """
        states = self.encode_states(observations)  # (B, n_obs, hidden)
        if skill_index is None:
            skill, skill_index, _ = self.codebook(self.skill_vector(states, tasks))
        else:
            skill = self.codebook.embed(skill_index.to(states.device))
        latent_plan = self.sample_plan(self.to_latent(states[:, -1]), skill, noise)  # (B, H, hidden)
        actions = self.inverse_dynamics(torch.cat([latent_plan[:, :-1], latent_plan[:, 1:]], dim=-1))
        if self.config.normalization_mapping["ACTION"] == NormalizationMode.MIN_MAX:
            actions = actions.clamp(-1.0, 1.0)
        return actions, skill_index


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


def _paired_tensors(target: nn.Module, source: nn.Module):
    yield from zip(target.parameters(), source.parameters(), strict=True)
    yield from zip(target.buffers(), source.buffers(), strict=True)
