"""Skill predictor (a small transformer) and the vector-quantized skill codebook."""

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from vector_quantize_pytorch import VectorQuantize

from .configuration_skilldiffuser import SkillDiffuserConfig
from .skill_statistics import codebook_usage


class SkillPredictor(nn.Module):
    """GPT-2-style transformer over [language tokens ; state history], read out at the current state.

    The paper adds timestep embeddings to the state embeddings and no positional embedding; here
    the states carry a learned embedding of their place in the `n_obs_steps` history, which is
    known in training and in rollouts alike (the absolute episode step is not given by the env).
    """

    def __init__(self, config: SkillDiffuserConfig, text_dim: int):
        super().__init__()
        hidden = config.hidden_dim
        self.language_projection = nn.Linear(text_dim, hidden)
        self.history_position = nn.Embedding(config.n_obs_steps, hidden)
        self.embed_norm = nn.LayerNorm(hidden)
        self.embed_dropout = nn.Dropout(config.skill_predictor_dropout)
        layer = nn.TransformerEncoderLayer(
            d_model=hidden,
            nhead=config.skill_predictor_heads,
            dim_feedforward=config.skill_predictor_mlp_dim,
            dropout=config.skill_predictor_dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(
            layer, num_layers=config.skill_predictor_layers, enable_nested_tensor=False
        )
        self.final_norm = nn.LayerNorm(hidden)
        self.readout = nn.Linear(hidden, hidden)

    def forward(self, text_features: Tensor, text_padding_mask: Tensor, state_history: Tensor) -> Tensor:
        """
        Args:
            text_features: (B, L, text_dim) frozen token features.
            text_padding_mask: (B, L), True at padding tokens.
            state_history: (B, n_obs_steps, hidden) state embeddings, the current one last.
        Returns:
            (B, hidden) skill vector before quantization.
        """
        n_obs = state_history.shape[1]
        positions = self.history_position(torch.arange(n_obs, device=state_history.device))  # (n_obs, hidden)
        tokens = torch.cat([self.language_projection(text_features), state_history + positions], dim=1)
        state_mask = torch.zeros(state_history.shape[:2], dtype=torch.bool, device=state_history.device)
        padding_mask = torch.cat([text_padding_mask, state_mask], dim=1)  # (B, L + n_obs)
        x = self.transformer(self.embed_dropout(self.embed_norm(tokens)), src_key_padding_mask=padding_mask)
        return self.readout(self.final_norm(x[:, -1]))  # (B, hidden)


class SkillCodebook(nn.Module):
    """K skill codes updated by EMA (not by gradients), with a straight-through estimator.

    Built on lucidrains' `vector-quantize-pytorch`: k-means initialisation, EMA updates (only in
    training mode) and, when torch.distributed is initialised before the policy is built (as
    `lerobot-train` under `accelerate launch` does), codebook statistics all-reduced across ranks
    so that every rank keeps the same codebook.
    """

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        self.num_skills = config.num_skills
        self.vq = VectorQuantize(
            dim=config.hidden_dim,
            codebook_size=config.num_skills,
            codebook_dim=config.skill_code_dim,
            decay=config.codebook_decay,
            kmeans_init=config.codebook_kmeans_init,
            kmeans_iters=config.codebook_kmeans_iters,
            commitment_weight=config.commitment_weight,
            dead_code_threshold_ratio=config.codebook_dead_code_ratio,
            # The paper's plain straight-through estimator, not the library's default rotation trick.
            rotation_trick=False,
        )

    def forward(self, skill: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, hidden) -> quantized skill (B, hidden), skill index (B,), weighted commitment loss ().

        In training mode the library quantizes, initialises the codebook on its first batch and
        updates it by EMA. In eval mode the codebook is only read: nearest code, no state change.
        """
        if self.training:
            quantized, indices, commitment_loss = self.vq(skill.unsqueeze(1))
            return quantized[:, 0], indices[:, 0], commitment_loss.sum()
        projected = self.vq.project_in(skill)  # (B, code_dim)
        indices = torch.cdist(projected, self.codes).argmin(dim=-1)  # (B,)
        commitment_loss = self.vq.commitment_weight * F.mse_loss(self.codes[indices], projected)
        return self.embed(indices), indices, commitment_loss

    def embed(self, indices: Tensor) -> Tensor:
        """Skill index (B,) -> its quantized skill vector (B, hidden)."""
        return self.vq.get_output_from_indices(indices)

    @property
    def codes(self) -> Tensor:
        """(K, code_dim) current codebook."""
        return self.vq.codebook

    def assignment_shares(self) -> list[float]:
        """Share of the EMA-counted assignments held by each skill (sums to 1 once trained)."""
        cluster_size = self.vq._codebook.cluster_size.flatten().clamp_min(0)  # (K,)
        total = cluster_size.sum()
        return (cluster_size / total if total > 0 else cluster_size).tolist()

    def usage(self, indices: Tensor) -> dict[str, float]:
        """Perplexity and number of used codes among the given skill indices (B,)."""
        usage = codebook_usage(indices.flatten().tolist(), self.num_skills)
        return {"codebook_perplexity": usage.perplexity, "codebook_codes_used": usage.codes_used}
