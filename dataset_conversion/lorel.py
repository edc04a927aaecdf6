"""`skilldiffuser-convert lorel`: the LOReL dataset to a LeRobotDataset v3.

One LeRobot episode per source episode and kept label (the Franka file has two label columns),
T frames each, with:
    observation.image            (H, W, 3) uint8, to_uint8_image(sim/ims)   (Franka: observation.images.view0..3)
    observation.state            (15,) float32, sim/state, named qpos       (Franka: (D,), state_0..)
    action                       (5,) float32, sim/actions, named
    task                         the label, stripped
"""

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES, OBS_STATE

from dataset_conversion.configs import LorelConvertConfig, Robot
from dataset_conversion.episode_writer import make_episode_writer
from dataset_conversion.errors import ConversionInputError
from dataset_conversion.lorel_hdf5 import (
    LorelLayout,
    check_chunk_values,
    inspect_layout,
    iter_chunks,
    to_uint8_image,
)
from dataset_conversion.lorel_labels import DROPPED_WORDS, drop_reason, read_labels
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
    source_identity,
)
from lerobot_skilldiffuser.envs.lorel.data_format import (
    FPS,
    FRAME_SKIP,
    LABEL_COLUMNS,
    RGB_CHANNELS,
    SAWYER_ACTION_NAMES,
    SAWYER_STATE_NAMES,
    TIMESTEP_S,
)

logger = logging.getLogger(__name__)

IMAGE_NAMES = ["height", "width", "channels"]
FRANKA_IMAGE_KEY = f"{OBS_IMAGES}.view{{view}}"

ROUNDING_RULE = "uint8 = rint(x * 255) in float32, rounding half to even (np.rint); x in [0, 1]"
FPS_DERIVATION = f"1 / (frame_skip {FRAME_SKIP} x timestep {TIMESTEP_S} s) = {FPS}"
PAPER = (
    "Nair et al., Learning Language-Conditioned Robot Behavior from Offline Data and Crowd-Sourced "
    "Annotation (LOReL), CoRL 2021"
)


@dataclass
class EpisodePlan:
    """Which source episodes become LeRobot episodes, under which tasks, and what was dropped."""

    tasks_of_episode: dict[int, list[str]]  # source episode -> its kept labels, in column order
    dropped: dict[str, dict[str, list[int]]] = field(default_factory=dict)  # column -> reason -> episodes

    @property
    def num_episodes(self) -> int:
        return sum(len(tasks) for tasks in self.tasks_of_episode.values())

    def tasks_between(self, start: int, stop: int) -> dict[int, list[str]]:
        """The kept labels of source episodes [start, stop)."""
        return {episode: tasks for episode, tasks in self.tasks_of_episode.items() if start <= episode < stop}


@dataclass(frozen=True)
class LorelPart:
    """One part's work: source episodes [start, stop) and the tasks each becomes."""

    cfg: LorelConvertConfig
    layout: LorelLayout
    start: int
    stop: int
    tasks_of_episode: dict[int, list[str]]


def convert_lorel(cfg: LorelConvertConfig) -> None:
    check_output_root(cfg.root, cfg.overwrite)
    layout = inspect_layout(cfg.hdf5, cfg.robot)
    labels = read_labels(cfg.labels, cfg.robot, layout.num_episodes)
    num_read = min(cfg.max_episodes or layout.num_episodes, layout.num_episodes)
    start, stop = shard_range(num_read, cfg.num_shards, cfg.shard_index)
    plan = plan_episodes(labels[:num_read], LABEL_COLUMNS[cfg.robot], cfg.keep_all_labels, start, stop)
    _log_plan(plan, stop - start, cfg.keep_all_labels)
    if plan.num_episodes == 0:
        raise ConversionInputError(f"{cfg.labels}: no episode left to convert after label filtering")

    begin = time.perf_counter()
    run = {"converter": "lorel", "options": output_options(cfg), "sources": source_identity(cfg.hdf5, cfg.labels)}
    parts = [
        Part(index, LorelPart(cfg, layout, first, last, plan.tasks_between(first, last)))
        for index, (first, last) in enumerate(part_ranges(start, stop, cfg.part_episodes))
        if plan.tasks_between(first, last)
    ]
    with parted_output(cfg.root, run) as work_dir:
        reports = convert_parts(work_dir, parts, write_lorel_part, cfg.workers or default_workers())
        dataset_root = merge_parts(work_dir, parts, reports, cfg.repo_id, cfg.root.name)
        source_episodes = [episode for report in reports for episode in report["source_episode_of_episode"]]
        write_report(dataset_root, _report(cfg, layout, plan, num_read, (start, stop), source_episodes))
        publish(dataset_root, cfg.root, cfg.overwrite, work_dir)
    seconds = time.perf_counter() - begin
    num_frames = plan.num_episodes * layout.episode_length
    logger.info(
        "Wrote %d episodes, %d frames, to %s in %.1f s (%.0f frames/s)",
        plan.num_episodes,
        num_frames,
        cfg.root,
        seconds,
        num_frames / seconds,
    )
    if cfg.push_to_hub:
        description = card_description(cfg, layout, plan, num_read)
        push_dataset(cfg.repo_id, cfg.root, description, hub_tags(cfg), cfg.license, cfg.private)


def write_lorel_part(part: LorelPart, dataset_root: Path) -> dict:
    """Convert the part's source episodes into a dataset at `dataset_root`; return the part's report."""
    cfg, layout = part.cfg, part.layout
    features = lorel_features(cfg.robot, layout, cfg.use_videos)
    writer = make_episode_writer(
        cfg.repo_id, dataset_root, FPS, features, cfg.robot, cfg.image_writer_threads, cfg.png_compress_level
    )
    views = image_keys(cfg.robot, layout.num_views)
    source_episodes = []
    try:
        for chunk in iter_chunks(cfg.hdf5, part.start, part.stop, cfg.chunk_episodes):
            check_chunk_values(cfg.hdf5, chunk)
            images = to_uint8_image(chunk.images)  # (n, T, H, W, 3 * views)
            for offset in range(len(images)):
                episode = chunk.first_episode + offset
                frames = {
                    key: images[offset, ..., view * RGB_CHANNELS : (view + 1) * RGB_CHANNELS]  # (T, H, W, 3)
                    for view, key in enumerate(views)
                }
                frames[OBS_STATE] = chunk.states[offset].astype(np.float32)  # (T, state_dim)
                frames[ACTION] = chunk.actions[offset].astype(np.float32)  # (T, 5)
                for task in part.tasks_of_episode.get(episode, []):
                    writer.add_episode(frames, task)
                    source_episodes.append(episode)
    finally:  # on errors too: it stops lerobot's image-writer threads
        writer.finalize()
    return {
        "source_episode_of_episode": source_episodes,
        EPISODE_LENGTHS: [layout.episode_length] * len(source_episodes),
    }


def plan_episodes(
    labels: list[tuple[str, ...]], columns: tuple[str, ...], keep_all: bool, start: int = 0, stop: int | None = None
) -> EpisodePlan:
    """One LeRobot episode per kept label of each source episode in [start, stop) (default: all).

    By default a label is kept unless `drop_reason` names one. With `keep_all`, every non-empty
    label is kept, and an episode without any becomes one episode with the empty task.
    """
    plan = EpisodePlan(tasks_of_episode={})
    for episode in range(start, len(labels) if stop is None else stop):
        episode_labels = labels[episode]
        if keep_all:
            plan.tasks_of_episode[episode] = [label for label in episode_labels if label] or [""]
            continue
        kept = []
        for column, label in zip(columns, episode_labels, strict=True):
            reason = drop_reason(label)
            if reason is None:
                kept.append(label)
            else:
                plan.dropped.setdefault(column, {}).setdefault(reason, []).append(episode)
        if kept:
            plan.tasks_of_episode[episode] = kept
    return plan


def image_keys(robot: Robot, num_views: int) -> list[str]:
    """One image feature per camera view, in the order the views are stacked in the channels."""
    if robot == "sawyer":
        return [OBS_IMAGE]
    return [FRANKA_IMAGE_KEY.format(view=view) for view in range(num_views)]


def lorel_features(robot: Robot, layout: LorelLayout, use_videos: bool) -> dict[str, dict]:
    height, width, _ = layout.image_shape
    image_feature = {
        "dtype": "video" if use_videos else "image",
        "shape": (height, width, RGB_CHANNELS),
        "names": IMAGE_NAMES,
    }
    features = dict.fromkeys(image_keys(robot, layout.num_views), image_feature)
    if robot == "sawyer":
        state_names, action_names = SAWYER_STATE_NAMES, SAWYER_ACTION_NAMES
    else:  # Franka: the state layout and action semantics are not documented
        state_names = [f"state_{dim}" for dim in range(layout.state_dim)]
        action_names = [f"action_{dim}" for dim in range(len(SAWYER_ACTION_NAMES))]
    features[OBS_STATE] = {"dtype": "float32", "shape": (len(state_names),), "names": state_names}
    features[ACTION] = {"dtype": "float32", "shape": (len(action_names),), "names": action_names}
    return features


def _log_plan(plan: EpisodePlan, num_read: int, keep_all: bool) -> None:
    if keep_all:
        logger.info("Keeping every label of the %d source episodes (--keep_all_labels)", num_read)
    for column, reasons in plan.dropped.items():
        counts = ", ".join(f"{len(episodes)} {reason}" for reason, episodes in reasons.items())
        logger.info("Column %r: dropped %d labels: %s", column, sum(map(len, reasons.values())), counts)
    logger.info(
        "Kept %d of %d source episodes, dropped %d; writing %d LeRobot episodes",
        len(plan.tasks_of_episode),
        num_read,
        num_read - len(plan.tasks_of_episode),
        plan.num_episodes,
    )


def _report(
    cfg: LorelConvertConfig,
    layout: LorelLayout,
    plan: EpisodePlan,
    num_read: int,
    shard: tuple[int, int],
    source_episodes: list[int],
) -> dict:
    return {
        "converter": "skilldiffuser-convert lorel",
        "options": dataclasses.asdict(cfg),
        "episodes_in_file": layout.num_episodes,
        "episodes_read": num_read,
        "shard_source_episodes": list(shard),  # [start, stop) of this shard (all with --num_shards=1)
        "fps": FPS,
        "fps_derivation": FPS_DERIVATION,
        "image_rounding": ROUNDING_RULE,
        "label_filter": None if cfg.keep_all_labels else _filter_rule(),
        "dropped_labels": plan.dropped,
        "source_episode_of_episode": source_episodes,
        CARD_DESCRIPTION: card_description(cfg, layout, plan, num_read),
        HUB_TAGS: hub_tags(cfg),
    }


def hub_tags(cfg: LorelConvertConfig) -> list[str]:
    return ["lorel", cfg.robot]


def _filter_rule() -> str:
    words = " or ".join(f"'{word}'" for word in DROPPED_WORDS)
    return f"labels that are NaN or empty after stripping, or contain {words} (case-insensitive)"


def card_description(cfg: LorelConvertConfig, layout: LorelLayout, plan: EpisodePlan, num_read: int) -> str:
    """The dataset card's description: source, conversion, filtering."""
    height, width, _ = layout.image_shape
    image_storage = "AV1 video (lossy)" if cfg.use_videos else "PNG inside the parquet files (lossless)"
    if cfg.keep_all_labels:
        filtering = "none (`--keep_all_labels`); an episode without any label has the empty task."
    else:
        dropped = [
            f"  - `{column}`: " + ", ".join(f"{len(episodes)} {reason}" for reason, episodes in reasons.items())
            for column, reasons in plan.dropped.items()
        ]
        filtering = "\n".join(
            [
                f"Dropped as LOReL, LISA and SkillDiffuser did: {_filter_rule()}. "
                f"{len(plan.tasks_of_episode)} of {num_read} source episodes kept.",
                *dropped,
            ]
        )
    return "\n".join(
        [
            f"The LOReL {cfg.robot} dataset ({PAPER}), converted to LeRobotDataset v3 with "
            "`skilldiffuser-convert lorel` from the SkillDiffuser LeRobot plugin.",
            "",
            f"- **Source**: `{cfg.hdf5.name}` ({layout.num_episodes} episodes of {layout.episode_length} steps, "
            f"{num_read} read) and `{cfg.labels.name}`.",
            f"- **Episodes**: {plan.num_episodes}, one per source episode and kept label; "
            f"`{REPORT_FILE}` maps each to its source episode and lists every dropped one.",
            f"- **Frames**: `sim/ims` float32 in [0, 1] to {height}x{width} uint8 RGB "
            f"({', '.join(f'`{key}`' for key in image_keys(cfg.robot, layout.num_views))}): {ROUNDING_RULE}; "
            f"stored as {image_storage}.",
            f"- **observation.state**: `sim/state` ({layout.state_dim}-d), **action**: `sim/actions` (5-d), "
            "both float32; **task**: the label with surrounding whitespace stripped.",
            f"- **fps**: {FPS_DERIVATION}.",
            f"- **Filtering**: {filtering}",
            "- **License**: the LOReL release states no license.",
        ]
    )
