"""The skill predictor over a dataset, at the planning points of a rollout.

A rollout plans at steps 0, replan_every, 2 * replan_every, ... of an episode, from the last
`n_obs_steps` observations, the first one repeated at the start of the episode (lerobot's
`populate_queues`). The dataset pass predicts the skill at the same frames from the same histories:
lerobot's `delta_timestamps` clamp a history to its episode, which repeats the first frame the same
way.
"""

from dataclasses import dataclass

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import OBS_PREFIX
from torch.utils.data import DataLoader, Subset

from ..load_errors import describe_load_failure
from ..modeling_skilldiffuser import TASK, SkillDiffuserPolicy
from .errors import SkillsToolError


@dataclass
class EpisodeSkills:
    """The skill chosen at each planning point of one episode."""

    episode_index: int
    task: str
    frame_indices: list[int]
    skills: list[int]


def open_planning_dataset(
    repo_id: str,
    root: str | None,
    n_obs_steps: int,
    max_episodes: int | None = None,
    revision: str | None = None,
    video_backend: str | None = None,
) -> LeRobotDataset:
    """The dataset's first `max_episodes` episodes (all if None), each observation with its history.

    Every `observation.*` feature comes as (n_obs_steps, ...), the current frame last.
    """
    try:
        meta = LeRobotDatasetMetadata(repo_id, root=root, revision=revision)
    except (OSError, ValueError) as err:  # no such local dataset or Hub repo, no access, offline
        raise SkillsToolError(
            f"--dataset.repo_id={repo_id} --dataset.root={root}: cannot open the dataset: {describe_load_failure(err)}"
        ) from err
    keys = [key for key in meta.features if key.startswith(OBS_PREFIX)]
    history = [(step - n_obs_steps + 1) / meta.fps for step in range(n_obs_steps)]
    episodes = None if max_episodes is None else list(range(min(max_episodes, meta.total_episodes)))
    return LeRobotDataset(
        repo_id,
        root=root,
        revision=revision,
        episodes=episodes,
        delta_timestamps=dict.fromkeys(keys, history),
        video_backend=video_backend,
    )


def planning_positions(dataset: LeRobotDataset, replan_every: int) -> list[int]:
    """Positions in `dataset` of the frames where a rollout plans: frame_index % replan_every == 0."""
    frame_index = torch.stack(list(dataset.select_columns("frame_index")["frame_index"]))  # (N,)
    return torch.nonzero(frame_index % replan_every == 0).flatten().tolist()


def planning_batches(
    dataset: LeRobotDataset, replan_every: int, batch_size: int, num_workers: int
) -> DataLoader:
    """Batches of planning points: `observation.*` histories (B, n_obs_steps, ...), `task`, indices (B,)."""
    return DataLoader(
        Subset(dataset, planning_positions(dataset, replan_every)),
        batch_size=batch_size,
        num_workers=num_workers,
        shuffle=False,
    )


@torch.no_grad()
def predict_dataset_skills(
    policy: SkillDiffuserPolicy,
    preprocessor: PolicyProcessorPipeline,
    dataset: LeRobotDataset,
    batch_size: int,
    num_workers: int,
) -> list[EpisodeSkills]:
    """The policy's skill at every planning point of every episode of `dataset`, in episode order."""
    policy.eval()
    observation_keys = [key for key in dataset.meta.features if key.startswith(OBS_PREFIX)]
    needed = policy.config.observation_keys
    episodes: dict[int, EpisodeSkills] = {}
    for batch in planning_batches(dataset, policy.config.replan_every, batch_size, num_workers):
        # The preprocessor renames and normalizes as in training; histories are already batched.
        try:
            processed = preprocessor({**{key: batch[key] for key in observation_keys}, TASK: batch[TASK]})
        except ValueError as err:  # the instruction check: a sample without a usable `task`
            raise SkillsToolError(f"episodes {sorted(set(batch['episode_index'].tolist()))}: {err}") from err
        missing = [key for key in needed if key not in processed]
        if missing:
            raise SkillsToolError(
                f"the dataset has no {missing}, which the policy reads; "
                f"its observation features are {observation_keys}"
            )
        skills = policy.predict_skill(processed).tolist()  # (B,)
        for episode_index, frame_index, task, skill in zip(
            batch["episode_index"].tolist(), batch["frame_index"].tolist(), batch[TASK], skills, strict=True
        ):
            episode = episodes.setdefault(episode_index, EpisodeSkills(episode_index, task, [], []))
            episode.frame_indices.append(frame_index)
            episode.skills.append(skill)
    return list(episodes.values())
