"""Skill-conditioned diffusion planner over latent states: a temporal U-Net and its sampler."""

import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler, UniPCMultistepScheduler
from diffusers.schedulers.scheduling_utils import SchedulerMixin
from einops import rearrange
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConv1dBlock, DiffusionSinusoidalPosEmb
from torch import Tensor, nn

from .configuration_skilldiffuser import SkillDiffuserConfig


def make_noise_scheduler(config: SkillDiffuserConfig) -> DDPMScheduler:
    """The forward (noising) process the planner is trained on; every sampler shares its betas."""
    return DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        clip_sample_range=config.clip_sample_range,
        prediction_type=config.prediction_type,
    )


def make_sampler(config: SkillDiffuserConfig) -> SchedulerMixin:
    """The diffusers scheduler that samples plans (`noise_scheduler_type`), built on the training betas.

    DDPM and DDIM clip the predicted clean plan at `clip_sample_range`. DPM-Solver++ and UniPC have
    no such clip; their dynamic thresholding at ratio 1 with a maximum of 1 is the same clip to
    [-1, 1] (`SkillDiffuserConfig` requires that range with them).
    """
    common = {
        "num_train_timesteps": config.num_train_timesteps,
        "beta_schedule": config.beta_schedule,
        "prediction_type": config.prediction_type,
        "timestep_spacing": config.timestep_spacing,
    }
    clip = {"clip_sample": config.clip_sample, "clip_sample_range": config.clip_sample_range}
    threshold = {"thresholding": config.clip_sample, "dynamic_thresholding_ratio": 1.0, "sample_max_value": 1.0}
    if config.noise_scheduler_type == "DDPM":
        return DDPMScheduler(**common, **clip)
    if config.noise_scheduler_type == "DDIM":
        return DDIMScheduler(**common, **clip)
    if config.noise_scheduler_type == "DPMSolver":
        return DPMSolverMultistepScheduler(**common, **threshold, algorithm_type="dpmsolver++", solver_order=2)
    return UniPCMultistepScheduler(**common, **threshold, solver_order=2)


class ResidualTemporalBlock(nn.Module):
    """Two (Conv1d, GroupNorm, Mish) blocks; time and skill embeddings added after the first."""

    def __init__(self, in_channels: int, out_channels: int, embed_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv1 = DiffusionConv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.conv2 = DiffusionConv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.time_projection = nn.Linear(embed_dim, out_channels)
        self.skill_projection = nn.Linear(embed_dim, out_channels)
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: Tensor, time_embed: Tensor, skill_embed: Tensor) -> Tensor:
        """x (B, C_in, H); embeddings (B, embed_dim) -> (B, C_out, H)."""
        out = self.conv1(x)
        out = out + (self.time_projection(time_embed) + self.skill_projection(skill_embed)).unsqueeze(-1)
        return self.conv2(out) + self.residual(x)


class TemporalUnet(nn.Module):
    """Janner et al.'s temporal U-Net: 1D convs over the planning horizon, latent dims as channels."""

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        dim, kernel, groups = config.unet_dim, config.unet_kernel_size, config.unet_n_groups
        channels = [config.hidden_dim] + [dim * m for m in config.unet_dim_mults]
        levels = list(zip(channels[:-1], channels[1:], strict=True))
        self.time_mlp = nn.Sequential(
            DiffusionSinusoidalPosEmb(dim), nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim)
        )

        def block(c_in: int, c_out: int) -> ResidualTemporalBlock:
            return ResidualTemporalBlock(c_in, c_out, dim, kernel, groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), resample]))
        mid = channels[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):
            self.up.append(
                nn.ModuleList(
                    [block(c_out * 2, c_in), block(c_in, c_in), nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)]
                )
            )
        self.final = nn.Sequential(  # the up path ends at the first level's channels
            DiffusionConv1dBlock(channels[1], dim, kernel, groups), nn.Conv1d(dim, config.hidden_dim, 1)
        )

    def forward(self, x: Tensor, timestep: Tensor, skill_embed: Tensor, state_embed: Tensor | None = None) -> Tensor:
        """x (B, H, D), timestep (B,), skill_embed and state_embed (B, unet_dim) -> prediction (B, H, D).

        `state_embed`, an embedding of the current state, is added to the time embedding.
        """
        x = rearrange(x, "b h d -> b d h")
        time_embed = self.time_mlp(timestep)  # (B, unet_dim)
        if state_embed is not None:
            time_embed = time_embed + state_embed
        skips = []
        for block1, block2, downsample in self.down:
            x = block2(block1(x, time_embed, skill_embed), time_embed, skill_embed)
            skips.append(x)
            x = downsample(x)
        for mid_block in self.mid:
            x = mid_block(x, time_embed, skill_embed)
        for block1, block2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)  # (B, 2C, H)
            x = upsample(block2(block1(x, time_embed, skill_embed), time_embed, skill_embed))
        return rearrange(self.final(x), "b d h -> b h d")


class SkillConditionedPlanner(nn.Module):
    """Noise prediction for latent plans, conditioned on a skill through an MLP.

    Classifier-free guidance drops the condition by zeroing the skill embedding, in training
    (with probability `condition_dropout`) and for the unconditional branch at sampling time.
    """

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        self.condition_mlp = nn.Sequential(
            nn.Linear(config.hidden_dim, config.condition_mlp_dim),
            nn.Mish(),
            nn.Linear(config.condition_mlp_dim, config.unet_dim),
        )
        # The current latent, and beside it the episode's first with `condition_on_episode_start`.
        self.condition_on_episode_start = config.condition_on_episode_start
        state_inputs = config.hidden_dim * (1 + config.episode_start_frames)
        self.state_mlp = (
            nn.Sequential(
                nn.Linear(state_inputs, config.condition_mlp_dim),
                nn.Mish(),
                nn.Linear(config.condition_mlp_dim, config.unet_dim),
            )
            if config.condition_on_current_state
            else None
        )
        self.unet = TemporalUnet(config)

    def forward(
        self,
        noisy_plan: Tensor,
        timestep: Tensor,
        skill: Tensor,
        keep_condition: Tensor,
        current_state: Tensor,
        episode_start: Tensor | None = None,
    ) -> Tensor:
        """
        Args:
            noisy_plan: (B, H, D) noisy latent states.
            timestep: (B,) diffusion step.
            skill: (B, hidden) quantized skill vector.
            keep_condition: (B,) 1.0 to condition on the skill, 0.0 to drop it.
            current_state: (B, D) the current latent state, a global condition when
                `condition_on_current_state` (classifier-free guidance never drops it).
            episode_start: (B, D) the latent of the episode's first frame, part of that condition;
                required with `condition_on_episode_start`, ignored without.
        Returns:
            (B, H, D) the prediction (`prediction_type`).
        """
        skill_embed = self.condition_mlp(skill) * keep_condition[:, None]
        state_embed = None
        if self.state_mlp is not None:
            state = current_state
            if self.condition_on_episode_start:
                if episode_start is None:
                    raise ValueError("This planner is conditioned on the episode's first latent: pass `episode_start`.")
                state = torch.cat([current_state, episode_start], dim=-1)  # (B, 2D)
            state_embed = self.state_mlp(state)
        return self.unet(noisy_plan, timestep, skill_embed, state_embed)

