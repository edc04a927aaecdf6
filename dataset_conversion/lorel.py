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

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES, OBS_STATE
from lerobot.utils.utils import SuppressProgressBars
from tqdm import tqdm

from dataset_conversion.configs import LorelConvertConfig, Robot
from dataset_conversion.errors import ConversionInputError
from dataset_conversion.lorel_hdf5 import (
    LorelLayout,
    check_values,
    inspect_layout,
    iter_chunks,
    to_uint8_image,
)
from dataset_conversion.lorel_labels import DROPPED_WORDS, drop_reason, read_labels
from dataset_conversion.output import (
    REPORT_FILE,
    WRITE_ONLY_VIDEO_BACKEND,
    check_output_root,
    push_dataset,
    staged_output,
    write_report,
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


def convert_lorel(cfg: LorelConvertConfig) -> None:
    check_output_root(cfg.root, cfg.overwrite)
    layout = inspect_layout(cfg.hdf5, cfg.robot)
    labels = read_labels(cfg.labels, cfg.robot, layout.num_episodes)
    num_read = min(cfg.max_episodes or layout.num_episodes, layout.num_episodes)
    plan = plan_episodes(labels[:num_read], LABEL_COLUMNS[cfg.robot], cfg.keep_all_labels)
    _log_plan(plan, num_read, cfg.keep_all_labels)
    if plan.num_episodes == 0:
        raise ConversionInputError(f"{cfg.labels}: no episode left to convert after label filtering")
    check_values(cfg.hdf5, num_read, cfg.chunk_episodes)

    start = time.perf_counter()
    with staged_output(cfg.root, cfg.overwrite) as dataset_root:
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id,
            fps=FPS,
            features=lorel_features(cfg.robot, layout, cfg.use_videos),
            root=dataset_root,
            robot_type=cfg.robot,
            use_videos=cfg.use_videos,
            image_writer_threads=cfg.image_writer_threads,
            video_backend=WRITE_ONLY_VIDEO_BACKEND,
        )
        try:
            with SuppressProgressBars():  # one `datasets` bar per saved episode would drown ours
                source_episodes = _write_episodes(dataset, cfg, layout, plan, num_read)
        finally:  # on errors and Ctrl-C too: it stops the image-writer threads before staging is deleted
            dataset.finalize()
        write_report(dataset_root, _report(cfg, layout, plan, num_read, source_episodes))
    seconds = time.perf_counter() - start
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
        push_dataset(cfg.repo_id, cfg.root, description, ["lorel", cfg.robot], cfg.license, cfg.private)


def plan_episodes(labels: list[tuple[str, ...]], columns: tuple[str, ...], keep_all: bool) -> EpisodePlan:
    """One LeRobot episode per kept label of each source episode.

    By default a label is kept unless `drop_reason` names one. With `keep_all`, every non-empty
    label is kept, and an episode without any becomes one episode with the empty task.
    """
    plan = EpisodePlan(tasks_of_episode={})
    for episode, episode_labels in enumerate(labels):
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


def _write_episodes(
    dataset: LeRobotDataset, cfg: LorelConvertConfig, layout: LorelLayout, plan: EpisodePlan, num_read: int
) -> list[int]:
    """Add every planned episode; return the source episode of each LeRobot episode."""
    views = image_keys(cfg.robot, layout.num_views)
    source_episodes = []
    with tqdm(total=plan.num_episodes * layout.episode_length, unit="frame", desc="Converting") as progress:
        for chunk in iter_chunks(cfg.hdf5, num_read, cfg.chunk_episodes):
            images = to_uint8_image(chunk.images)  # (n, T, H, W, 3 * views)
            actions = chunk.actions.astype(np.float32)  # (n, T, 5)
            states = chunk.states.astype(np.float32)  # (n, T, state_dim)
            for offset in range(len(images)):
                episode = chunk.first_episode + offset
                for task in plan.tasks_of_episode.get(episode, []):
                    for step in range(layout.episode_length):
                        frame = {
                            key: np.ascontiguousarray(
                                images[offset, step, :, :, view * RGB_CHANNELS : (view + 1) * RGB_CHANNELS]
                            )  # (H, W, 3)
                            for view, key in enumerate(views)
                        }
                        frame[OBS_STATE] = states[offset, step]
                        frame[ACTION] = actions[offset, step]
                        frame["task"] = task
                        dataset.add_frame(frame)
                    dataset.save_episode()
                    source_episodes.append(episode)
                    progress.update(layout.episode_length)
    return source_episodes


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
    cfg: LorelConvertConfig, layout: LorelLayout, plan: EpisodePlan, num_read: int, source_episodes: list[int]
) -> dict:
    return {
        "converter": "skilldiffuser-convert lorel",
        "options": dataclasses.asdict(cfg),
        "episodes_in_file": layout.num_episodes,
        "episodes_read": num_read,
        "fps": FPS,
        "fps_derivation": FPS_DERIVATION,
        "image_rounding": ROUNDING_RULE,
        "label_filter": None if cfg.keep_all_labels else _filter_rule(),
        "dropped_labels": plan.dropped,
        "source_episode_of_episode": source_episodes,
    }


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
            f"  - `{column}`: "
            + ", ".join(f"{len(episodes)} {reason}" for reason, episodes in reasons.items())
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
