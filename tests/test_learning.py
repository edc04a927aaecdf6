"""SkillDiffuser learns: on a toy task whose action depends on the instruction and is visible in the
frames, a short CPU training makes plans far better than the mean action and skills tied to the task.

The toy world: a bright 3x3 square on a dark 16x16 frame; "move left/right/up/down" move it one
pixel a step. The action (dx, dy) is constant within an episode, so the mean action of a mixed batch
predicts nothing: a plan beats it only if its skill carries the instruction, and its inverse
dynamics only if the latents carry the square's position.
"""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_skilldiffuser.configuration_skilldiffuser import SkillDiffuserConfig
from lerobot_skilldiffuser.diagnostics import plan_quality
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from tiny_setup import IMAGE_KEY, TINY_POLICY_OVERRIDES

MOVES = {"move left": (-1, 0), "move right": (1, 0), "move up": (0, -1), "move down": (0, 1)}
SIZE, SQUARE = 16, 3
TRAIN_STEPS = 1000  # past the step (400-600 here, later on other CPUs) where the skills split by instruction
BATCH = 32

# The fixes of configs/mt10_cpu.json on the tiny test model.
LEARNING_OVERRIDES = {
    **TINY_POLICY_OVERRIDES,
    "image_size": SIZE,
    "image_encoder_init": "kaiming",
    "num_train_timesteps": 50,
    "prediction_type": "sample",
    "condition_on_current_state": True,
    "skill_predictor_dropout": 0.0,
    "codebook_dead_code_ratio": 0.1,
    "codebook_decay": 0.9,
    "num_skills": 8,
    "planner_ema_decay": 0.0,
    "diffusion_loss_weight": 1.0,
    "skill_predictor_lr": 1e-3,
    "observation_encoder_lr": 1e-3,
    "scheduler_warmup_steps": 0,
    "plan_quality_every": 0,
}


def toy_chunks(batch_size: int, horizon: int, generator: torch.Generator) -> dict:
    """Chunks of `horizon` frames (B, H, 3, S, S), the actions between them (B, H - 1, 2), the task."""
    names = list(MOVES)
    task = torch.randint(len(names), (batch_size,), generator=generator)
    move = torch.tensor([MOVES[names[i]] for i in task.tolist()])  # (B, 2)
    margin = horizon  # room for the whole chunk inside the frame
    start = torch.randint(margin, SIZE - SQUARE - margin, (batch_size, 2), generator=generator)
    frames = torch.zeros(batch_size, horizon, 3, SIZE, SIZE)
    for b in range(batch_size):
        for t in range(horizon):
            x, y = (start[b] + t * move[b]).tolist()
            frames[b, t, :, y : y + SQUARE, x : x + SQUARE] = 1.0
    return {
        IMAGE_KEY: frames,
        "action": move[:, None].float().expand(batch_size, horizon - 1, 2).clone(),
        "task": [names[i] for i in task.tolist()],
    }


def toy_policy(text_encoder) -> SkillDiffuserPolicy:
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=str(text_encoder),
        input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        **LEARNING_OVERRIDES,
    )
    return SkillDiffuserPolicy(config)


@pytest.mark.timeout(300)
def test_short_training_gives_informative_plans_and_skills(text_encoder):
    torch.manual_seed(0)
    policy = toy_policy(text_encoder)
    config = policy.config
    optimizer = torch.optim.Adam(policy.get_optim_params(), lr=config.planner_lr)
    data = torch.Generator().manual_seed(0)
    held_out = toy_chunks(128, config.horizon, torch.Generator().manual_seed(1))
    before = plan_quality(policy.model, held_out, generator=torch.Generator().manual_seed(0))

    policy.train()
    for _ in range(TRAIN_STEPS):
        loss, _ = policy.forward(toy_chunks(BATCH, config.horizon, data))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        policy.update()

    after = plan_quality(policy.model, held_out, generator=torch.Generator().manual_seed(0))
    assert before.plan > 0.8, before  # untrained: no better than the mean action
    assert after.inverse_dynamics < 0.1, after  # the latents carry the square's motion
    assert after.plan < 0.3, after  # the plans carry the action
    assert after.skill_task_mutual_information > 1.0, after  # the skills carry the instruction (max log 4)
