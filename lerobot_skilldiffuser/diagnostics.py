"""Offline measures of whether a SkillDiffuser learned: plan quality and skill informativeness.

- **Plan quality**: the mean squared error of the actions decoded from sampled plans against the
  dataset's actions, divided by the error of always predicting the mean action of the same chunks
  (normalized actions). 1 means the plans carry no information about the action; 0 is perfect.
  The same ratio for actions decoded from the true next latents gives the floor a plan can reach.
- **Skill informativeness**: the mutual information (nats) between the skill chosen in eval mode
  and the instruction. 0 means the skill says nothing about the task.

`SkillDiffuserModel.compute_loss` logs both on a slice of the training batch every
`plan_quality_every` steps; `dataset_plan_quality` measures them on any LeRobotDataset.
"""

import math
from dataclasses import asdict, dataclass

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION
from torch import Tensor, nn
from torch.utils.data import DataLoader, Subset

from .nn_utils import evaluation_mode
from .skill_statistics import skill_instruction_purity


@dataclass
class TaskPlanQuality:
    """The plan-quality ratios of a set of chunks against the mean action of those chunks.

    Per instruction, 1 means the plans say no more than which task it is. NaN where the chunks'
    actions never vary (their mean action is already exact).
    """

    # MSE of the planned actions / MSE of the mean action, over every action of every plan.
    plan: float
    # The same for the first action of each plan, the one a rollout executes first.
    first_action: float
    # The same for actions decoded by the inverse dynamics from the true latent states.
    inverse_dynamics: float
    chunks: int


@dataclass
class PlanQuality(TaskPlanQuality):
    """The ratios over all chunks, the skills' informativeness, and the ratios per instruction."""

    # Mutual information (nats) between the eval-mode skill and the instruction.
    skill_task_mutual_information: float
    # Distinct skills chosen.
    skills_used: int
    # The ratios per instruction, each against its own mean action.
    per_task: dict[str, TaskPlanQuality]


@dataclass
class _PlanOutputs:
    planned: Tensor  # (B, H - 1, A) actions decoded from sampled plans
    decoded: Tensor  # (B, H - 1, A) actions decoded from the true latent states
    target: Tensor  # (B, H - 1, A) dataset actions
    valid: Tensor  # (B, H - 1) 1.0 where the action is not padding
    skills: list[int]
    tasks: list[str]


@torch.no_grad()
def _plan_outputs(model: nn.Module, batch: dict, generator: torch.Generator | None) -> _PlanOutputs:
    config = model.config
    with evaluation_mode(model):
        observations, episode_start, _ = model.with_env_state_estimate(
            model.observations_from_batch(batch), model.episode_start_from_batch(batch)
        )
        history = {key: frames[:, : config.n_obs_steps] for key, frames in observations.items()}
        tasks = list(batch["task"])
        planned, skills = model.plan_actions(history, tasks, generator=generator, episode_start=episode_start)
        states = model.encode_states(observations, ema=True)[:, config.n_obs_steps - 1 :]  # (B, H, hidden)
        decoded = model.decode_actions(model.to_latent(states), ema=True)
    target = batch[ACTION]
    is_pad = batch.get(f"{ACTION}_is_pad")
    valid = torch.ones(target.shape[:2], device=target.device) if is_pad is None else (~is_pad).float()
    return _PlanOutputs(planned, decoded, target, valid, skills.tolist(), list(batch["task"]))


def _error_ratio(prediction: Tensor, target: Tensor, valid: Tensor, baseline: Tensor) -> float:
    """Squared error of `prediction` over that of `baseline`, summed over the valid steps (B, T).

    NaN where the baseline has no error to compare with (chunks whose actions never vary, up to
    rounding), rather than a ratio to rounding noise.
    """
    error = ((prediction - target) ** 2).mean(dim=-1)  # (B, T)
    reference = ((baseline - target) ** 2).mean(dim=-1)
    reference_total = (reference * valid).sum()
    scale = ((target**2).mean(dim=-1) * valid).sum()
    if reference_total <= torch.finfo(reference.dtype).eps * scale:
        return math.nan
    return float((error * valid).sum() / reference_total)


def _ratios(planned: Tensor, decoded: Tensor, target: Tensor, valid: Tensor) -> TaskPlanQuality:
    """The three ratios of chunks (B, H - 1, A) against the mean action of those chunks."""
    mean_action = (target * valid[..., None]).sum(dim=(0, 1)) / valid.sum().clamp_min(1.0)  # (A,)
    return TaskPlanQuality(
        plan=_error_ratio(planned, target, valid, mean_action),
        first_action=_error_ratio(planned[:, :1], target[:, :1], valid[:, :1], mean_action),
        inverse_dynamics=_error_ratio(decoded, target, valid, mean_action),
        chunks=len(target),
    )


def _quality(out: _PlanOutputs) -> PlanQuality:
    overall = _ratios(out.planned, out.decoded, out.target, out.valid)
    per_task = {}
    for task in sorted(set(out.tasks)):
        chunks = torch.tensor([chunk_task == task for chunk_task in out.tasks], device=out.target.device)
        per_task[task] = _ratios(out.planned[chunks], out.decoded[chunks], out.target[chunks], out.valid[chunks])
    purity = skill_instruction_purity(out.skills, out.tasks)
    return PlanQuality(
        **asdict(overall),
        skill_task_mutual_information=purity.mutual_information,
        skills_used=len(set(out.skills)),
        per_task=per_task,
    )


def plan_quality(model: nn.Module, batch: dict, generator: torch.Generator | None = None) -> PlanQuality:
    """Plan quality of `model` (a SkillDiffuserModel, planning with its EMA networks) on one batch.

    Args:
        batch: preprocessed, in the format `compute_loss` takes: frames (B, n_obs_steps + H - 1, ...),
            `action` (B, H - 1, action_dim), optional `action_is_pad`, `task`.
        generator: makes the sampled plans reproducible without touching the global RNG.
    """
    return _quality(_plan_outputs(model, batch, generator))


def dataset_plan_quality(
    policy: nn.Module,
    preprocessor: PolicyProcessorPipeline,
    repo_id: str,
    root: str | None,
    num_chunks: int = 512,
    batch_size: int = 64,
    seed: int = 0,
) -> PlanQuality:
    """Plan quality of a SkillDiffuserPolicy on `num_chunks` random chunks of a LeRobotDataset.

    Chunks are loaded as lerobot-train loads them (the policy's delta indices, whole plans only)
    and normalized by the policy's own preprocessor.
    """
    config = policy.config
    meta = LeRobotDataset(repo_id, root=root).meta
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
    # Frames with a whole plan after them, as lerobot-train samples them (drop_n_last_frames).
    frame_index = torch.stack(list(dataset.hf_dataset["frame_index"]))
    episode_index = torch.stack(list(dataset.hf_dataset["episode_index"]))
    lengths = torch.as_tensor(meta.episodes["length"])[episode_index]
    candidates = torch.nonzero(frame_index < lengths - config.drop_n_last_frames).flatten()
    generator = torch.Generator().manual_seed(seed)
    chosen = candidates[torch.randperm(len(candidates), generator=generator)[:num_chunks]].tolist()
    outputs = [
        _plan_outputs(policy.model, preprocessor(batch), generator)
        for batch in DataLoader(Subset(dataset, chosen), batch_size=batch_size, shuffle=False)
    ]
    return _quality(
        _PlanOutputs(
            planned=torch.cat([o.planned for o in outputs]),
            decoded=torch.cat([o.decoded for o in outputs]),
            target=torch.cat([o.target for o in outputs]),
            valid=torch.cat([o.valid for o in outputs]),
            skills=[s for o in outputs for s in o.skills],
            tasks=[t for o in outputs for t in o.tasks],
        )
    )
