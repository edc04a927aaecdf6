"""`skilldiffuser-convert mt10`: Meta-World MT10 scripted-expert demos to a LeRobotDataset v3.

Each episode is one rollout of metaworld's scripted expert, observed as lerobot's MetaworldEnv
observes it (see lerobot_skilldiffuser/envs/mt10_rendering.py), up to and including the action that solved the task:
    observation.image   (S, S, 3) uint8, camera corner2, S = --image_size
    observation.state   (4,) float32, agent_pos: hand x, y, z, gripper opening
    observation.environment_state   (6,) float32, the task's goal x, y, z, then its object's x, y, z in that
                        frame ((3,), the goal only, with --object_state=false; none with --goal_state=false)
    action              (4,) float32 in [-1, 1]: hand dx, dy, dz, gripper (+1 closes)
    task                the task's instruction, from --instructions
"""

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.envs.metaworld import TASK_POLICY_MAPPING
from lerobot.utils.constants import OBS_ENV_STATE
from metaworld.sawyer_xyz_env import SawyerXYZEnv

from dataset_conversion.configs import Mt10ConvertConfig
from dataset_conversion.episode_writer import make_episode_writer
from dataset_conversion.errors import ConversionInputError
from dataset_conversion.mt10_rollout import Episode, SlotSpec, collect_slot
from dataset_conversion.output import (
    CARD_DESCRIPTION,
    HUB_TAGS,
    REPORT_FILE,
    check_output_root,
    push_dataset,
    write_report,
)
from dataset_conversion.parts import (
    EPISODE_LENGTHS,
    Part,
    convert_parts,
    default_workers,
    merge_parts,
    output_options,
    part_ranges,
    parted_output,
    publish,
    shard_range,
)
from lerobot_skilldiffuser.envs.mt10_rendering import CAMERA_NAME, CORNER2_POSITION, make_env
from lerobot_skilldiffuser.envs.mt10_tasks import FPS, MAX_EPISODE_STEPS, MT10_TASKS, instruction, parse_tasks

logger = logging.getLogger(__name__)

ALL_TASKS = "all"
ROBOT_TYPE = "sawyer"
IMAGE_NAMES = ["height", "width", "channels"]
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
GOAL_NAMES = ["goal_x", "goal_y", "goal_z"]
OBJECT_NAMES = ["object_x", "object_y", "object_z"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper"]
MT10_HUB_TAGS = ["metaworld", "mt10"]


@dataclass
class TaskTally:
    attempts: int = 0
    successes: int = 0
    episodes: int = 0  # kept
    slots_given_up: int = 0

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts


@dataclass
class Collection:
    tallies: dict[str, TaskTally]  # per task
    episodes: list[dict]  # per LeRobot episode: its task, slot and env seed


def resolve_tasks(tasks: str) -> list[str]:
    try:
        return parse_tasks(tasks, ALL_TASKS)
    except ValueError as error:
        raise ConversionInputError(f"--tasks={tasks}: {error}") from None


def mt10_features(image_size: int, use_videos: bool, goal_state: bool, object_state: bool) -> dict[str, dict]:
    features = {
        "observation.image": {
            "dtype": "video" if use_videos else "image",
            "shape": (image_size, image_size, 3),
            "names": IMAGE_NAMES,
        },
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES},
    }
    if goal_state:
        names = GOAL_NAMES + (OBJECT_NAMES if object_state else [])
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (len(names),), "names": names}
    return features


def environment_state(episode: Episode, object_state: bool) -> np.ndarray:
    """(T, 3) the goal before each action; with `object_state` (T, 6): then the object's position."""
    if not object_state:
        return episode.goals
    return np.concatenate([episode.goals, episode.objects], axis=1)


def slot_specs(cfg: Mt10ConvertConfig, tasks: list[str]) -> list[SlotSpec]:
    return [
        SlotSpec(
            task=task,
            task_index=MT10_TASKS.index(task),
            slot=slot,
            seed=cfg.seed,
            expert=TASK_POLICY_MAPPING[task],
            max_steps=cfg.max_episode_steps,
            max_attempts=cfg.attempts_per_episode,
            keep_failed=cfg.keep_failed,
            action_noise=cfg.action_noise,
        )
        for task in tasks
        for slot in range(cfg.episodes_per_task)
    ]


@dataclass(frozen=True)
class Mt10Part:
    """One part's work: a range of episode slots."""

    cfg: Mt10ConvertConfig
    specs: list[SlotSpec]


def convert_mt10(cfg: Mt10ConvertConfig) -> None:
    check_output_root(cfg.root, cfg.overwrite)
    tasks = resolve_tasks(cfg.tasks)
    if cfg.max_episode_steps > MAX_EPISODE_STEPS:
        raise ConversionInputError(
            f"--max_episode_steps={cfg.max_episode_steps}: metaworld allows at most {MAX_EPISODE_STEPS}"
        )
    specs = slot_specs(cfg, tasks)
    start, stop = shard_range(len(specs), cfg.num_shards, cfg.shard_index)
    tasks = list(dict.fromkeys(spec.task for spec in specs[start:stop]))  # this shard's
    parts = [
        Part(index, Mt10Part(cfg, specs[first:last]))
        for index, (first, last) in enumerate(part_ranges(start, stop, cfg.part_episodes))
    ]

    begin = time.perf_counter()
    run = {"converter": "mt10", "options": output_options(cfg)}
    with parted_output(cfg.root, run) as work_dir:
        reports = convert_parts(work_dir, parts, write_mt10_part, cfg.workers or default_workers())
        collection = _merge_collections(tasks, reports)
        if not collection.episodes:
            raise ConversionInputError(
                "no rollout succeeded; raise --attempts_per_episode or --max_episode_steps, or pass --keep_failed"
            )
        dataset_root = merge_parts(work_dir, parts, reports, cfg.repo_id, cfg.root.name)
        write_report(dataset_root, _report(cfg, tasks, (start, stop), collection))
        publish(dataset_root, cfg.root, cfg.overwrite, work_dir)
    minutes = (time.perf_counter() - begin) / 60
    _log_tallies(collection.tallies)
    num_frames = sum(length for report in reports for length in report[EPISODE_LENGTHS])
    logger.info(
        "Wrote %d episodes, %d frames, to %s in %.1f min (%.1f episodes/min)",
        len(collection.episodes),
        num_frames,
        cfg.root,
        minutes,
        len(collection.episodes) / minutes,
    )
    if cfg.push_to_hub:
        description = card_description(cfg, collection.tallies)
        push_dataset(cfg.repo_id, cfg.root, description, MT10_HUB_TAGS, cfg.license, cfg.private)


def write_mt10_part(part: Mt10Part, dataset_root: Path) -> dict:
    """Roll out the part's slots and write the kept episodes at `dataset_root`; return the part's report."""
    cfg = part.cfg
    writer = make_episode_writer(
        cfg.repo_id,
        dataset_root,
        FPS,
        mt10_features(cfg.image_size, cfg.use_videos, cfg.goal_state, cfg.object_state),
        ROBOT_TYPE,
        cfg.image_writer_threads,
        cfg.png_compress_level,
    )
    tallies: dict[str, TaskTally] = {}
    episodes, lengths = [], []
    # The part's envs, one per task (building one takes about a second), all closed at the end:
    # closing one MuJoCo renderer leaves the others rendering black frames.
    envs: dict[str, SawyerXYZEnv] = {}
    try:
        for spec in part.specs:
            if spec.task not in envs:
                envs[spec.task] = make_env(
                    spec.task, cfg.image_size, cfg.fast_rendering, cfg.multisampling, cfg.supersampling
                )
            result = collect_slot(spec, envs[spec.task])
            tally = tallies.setdefault(spec.task, TaskTally())
            tally.attempts += result.attempts
            tally.successes += result.successes
            if result.episode is None:
                tally.slots_given_up += 1
                continue
            frames = {
                "observation.image": result.episode.images,
                "observation.state": result.episode.states,
                "action": result.episode.actions,
            }
            if cfg.goal_state:
                frames[OBS_ENV_STATE] = environment_state(result.episode, cfg.object_state)
            writer.add_episode(frames, instruction(spec.task, cfg.instructions))
            tally.episodes += 1
            episodes.append({"task": spec.task, "slot": spec.slot, "seed": result.episode.seed})
            lengths.append(len(result.episode.actions))
    finally:  # on errors too: it stops lerobot's image-writer threads
        writer.finalize()
        for env in envs.values():
            env.close()
    return {
        "tallies": {task: dataclasses.asdict(tally) for task, tally in tallies.items()},
        "episodes": episodes,
        EPISODE_LENGTHS: lengths,
    }


def _merge_collections(tasks: list[str], reports: list[dict]) -> Collection:
    collection = Collection(tallies={task: TaskTally() for task in tasks}, episodes=[])
    for report in reports:
        for task, counts in report["tallies"].items():
            tally = collection.tallies[task]
            for name, count in counts.items():
                setattr(tally, name, getattr(tally, name) + count)
        collection.episodes.extend(report["episodes"])
    return collection


def _log_tallies(tallies: dict[str, TaskTally]) -> None:
    logger.info("Scripted-expert success rate per task (successful rollouts / rollouts):")
    for task, tally in tallies.items():
        given_up = f", {tally.slots_given_up} slots given up" if tally.slots_given_up else ""
        logger.info(
            "  %-24s %5.1f%% (%d/%d), %d episodes kept%s",
            task,
            100 * tally.success_rate,
            tally.successes,
            tally.attempts,
            tally.episodes,
            given_up,
        )


def _rendering(cfg: Mt10ConvertConfig) -> str:
    if not cfg.fast_rendering:
        quality = "the scenes' own shadows (4096 shadow map) and 4x multisampling"
    elif cfg.multisampling:
        quality = "the shadows off (`model.vis.quality.shadowsize = 0`) and the scenes' 4x multisampling"
    else:
        quality = "shadows and multisampling off (`model.vis.quality.shadowsize = 0`, `offsamples = 0`)"
    if cfg.supersampling > 1:
        size = cfg.image_size * cfg.supersampling
        quality += f", drawn at {size}x{size} and averaged over {cfg.supersampling}x{cfg.supersampling} blocks"
    return (
        f"camera `{CAMERA_NAME}` moved to {CORNER2_POSITION} and flipped on both axes as in lerobot's "
        f"MetaworldEnv, rendered at {cfg.image_size}x{cfg.image_size} with {quality}"
    )


def _report(cfg: Mt10ConvertConfig, tasks: list[str], shard: tuple[int, int], collection: Collection) -> dict:
    return {
        "converter": "skilldiffuser-convert mt10",
        "options": dataclasses.asdict(cfg),
        "shard_slots": list(shard),  # [start, stop) of this shard's episode slots, task by task
        "fps": FPS,
        "rendering": _rendering(cfg),
        "instructions": {task: instruction(task, cfg.instructions) for task in tasks},
        "rollout_seed": "numpy SeedSequence([seed, MT10 task index, slot, attempt]).generate_state(1)[0]",
        "tasks": {
            task: {**dataclasses.asdict(tally), "success_rate": tally.success_rate}
            for task, tally in collection.tallies.items()
        },
        "episodes": collection.episodes,
        CARD_DESCRIPTION: card_description(cfg, collection.tallies),
        HUB_TAGS: MT10_HUB_TAGS,
    }


def _noise_note(cfg: Mt10ConvertConfig) -> str:
    if cfg.action_noise == 0:
        return ""
    return (
        f" The env executed each action with Gaussian noise of std {cfg.action_noise} added (`--action_noise`, "
        "clipped to [-1, 1]); the dataset records the expert's own action at every state, off its path too (DART)."
    )


def _goal_note(cfg: Mt10ConvertConfig) -> str:
    if not cfg.goal_state:
        return ""
    objects = (
        ", then the task's object's position in the same frame (Meta-World's observation[4:7], read from the "
        "scene; `--env.object_state=true` as well)"
        if cfg.object_state
        else ""
    )
    return (
        " `observation.environment_state` is the task's goal position (x, y, z; Meta-World's observation[36:39])"
        f"{objects}, which `lerobot-eval --env.type=mt10 --env.goal_state=true` observes too. SkillDiffuser's "
        "configs/mt10_cpu.json learns to estimate it from the first frame and reads only frames at evaluation; "
        "a policy that reads it as an input needs `--env.goal_state=true`."
    )


def card_description(cfg: Mt10ConvertConfig, tallies: dict[str, TaskTally]) -> str:
    """The dataset card's description: source, rendering, filtering, expert success rates."""
    if cfg.keep_failed:
        kept = "every first rollout, successful or not"
    else:
        kept = (
            "successful rollouts only; a failed rollout was retried with a new seed, "
            f"up to {cfg.attempts_per_episode} rollouts per episode"
        )
    source = "SkillDiffuser's Table 8" if cfg.instructions == "paper" else "lerobot's TASK_DESCRIPTIONS"
    rows = [
        f"| {task} | {instruction(task, cfg.instructions)} | {100 * tally.success_rate:.1f}% "
        f"({tally.successes}/{tally.attempts}) | {tally.episodes} |"
        for task, tally in tallies.items()
    ]
    return "\n".join(
        [
            "Meta-World MT10 demonstrations by metaworld 3's scripted experts (`metaworld.policies`), "
            "collected with `skilldiffuser-convert mt10` from the SkillDiffuser LeRobot plugin.",
            "",
            f"- **Observations**: {_rendering(cfg)}; `observation.state` is agent_pos (hand xyz, gripper "
            f"opening).{_goal_note(cfg)} `lerobot-eval --env.type=metaworld` observes the same way but at "
            "480x480 with shadows and multisampling: a policy resizes its inputs, and only "
            "`--fast_rendering=false` data share that lighting.",
            "- **Actions**: the expert's 4-d action clipped to [-1, 1], as the env clips it." + _noise_note(cfg),
            f"- **Episodes**: {cfg.episodes_per_task} per task, at most {cfg.max_episode_steps} steps each, "
            f"ending with the action that solved the task; {kept}. `{REPORT_FILE}` gives each episode's "
            "task, slot and env seed.",
            f"- **Instructions**: `--instructions={cfg.instructions}` ({source}).",
            f"- **Seeds**: every rollout's env seed derives from `--seed={cfg.seed}`, the task, the slot and "
            "the attempt, whatever the number of workers.",
            f"- **fps**: {FPS} (metaworld's 5 MuJoCo steps of 2.5 ms per action).",
            "",
            "| task | instruction | expert success rate (successes/rollouts) | episodes |",
            "|---|---|---|---|",
            *rows,
        ]
    )
