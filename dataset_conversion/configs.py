"""Command-line configs of `skilldiffuser-convert`, one dataclass per subcommand.

draccus builds each subcommand's `--help` from these fields and the comment above each one. The
module imports nothing heavy, so that `--help` and option errors come back at once.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from lerobot_skilldiffuser.envs.mt10_tasks import Instructions, default_supersampling

# Type aliases, not inline `Literal[...]`: draccus only finds a field's help comment when the
# annotation has no quotes in it.
Robot = Literal["sawyer", "franka"]


# zlib level of the converters' PNG frames (lerobot's own writer uses 6 for "image" features).
DEFAULT_PNG_COMPRESS_LEVEL = 1


def _check_repo_id(repo_id: str) -> None:
    owner, _, name = repo_id.partition("/")
    if not owner or not name or "/" in name:
        raise ValueError(f"--repo_id={repo_id!r}: expected USER/NAME, for example me/lorel_sawyer")


def _check_positive(option: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise ValueError(f"--{option}={value}: expected a positive integer")


def _check_png_compress_level(level: int) -> None:
    if not 0 <= level <= 9:
        raise ValueError(f"--png_compress_level={level}: expected a zlib level from 0 to 9")


def _check_shards(num_shards: int, shard_index: int, push_to_hub: bool) -> None:
    _check_positive("num_shards", num_shards)
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard_index={shard_index}: expected 0 to --num_shards - 1 = {num_shards - 1}")
    if push_to_hub and num_shards > 1:
        raise ValueError(
            "--push_to_hub with --num_shards > 1: push the merged dataset instead"
            " (`skilldiffuser-convert aggregate --push_to_hub`)"
        )


@dataclass
class LorelConvertConfig:
    """Convert the LOReL dataset (data.hdf5 + labels.csv) into a LeRobotDataset v3."""

    # LOReL HDF5 file with the keys sim/ims, sim/actions and sim/state.
    hdf5: Path
    # LOReL labels.csv: `Episode Number` and `Text Description` (franka: `Text Description 1`, `... 2`).
    labels: Path
    # Dataset id USER/NAME, stored in the metadata and used by --push_to_hub.
    repo_id: str
    # Output directory. It must not exist, unless --overwrite is given.
    root: Path
    # Source robot: sawyer (simulated, RGB) or franka (real, 4 RGB views stacked in 12 channels).
    robot: Robot = "sawyer"
    # Keep the episodes labelled NaN/empty, "...nothing..." or "...wave..." that are dropped by default.
    keep_all_labels: bool = False
    # Store frames as AV1 videos (smaller, lossy) instead of lossless PNG frames in the parquet files.
    use_videos: bool = False
    # zlib level of the PNG frames (0-9; without --use_videos). Lossless at every level: it trades
    # encoding time for size (rendered 64x64 frames: level 1 takes half the time of 6, for 0.4
    # percent more bytes).
    png_compress_level: int = DEFAULT_PNG_COMPRESS_LEVEL
    # Read only the first N source episodes (before label filtering). Default: all.
    max_episodes: int | None = None
    # Source episodes read from the HDF5 file at a time; peak memory grows with it, not with file size.
    chunk_episodes: int = 32
    # Processes converting parts in parallel. Default: this machine's cores.
    workers: int | None = None
    # Source episodes per part: the unit of parallel work and of resuming after an interruption.
    part_episodes: int = 500
    # Split the source episodes into this many contiguous shards and convert only --shard_index
    # (one machine's share); `skilldiffuser-convert aggregate` merges the shards' datasets.
    num_shards: int = 1
    # The shard to convert, in [0, --num_shards).
    shard_index: int = 0
    # Threads writing temporary frames for the video encoder (--use_videos only; 0: in the main thread).
    image_writer_threads: int = 4
    # Replace an existing LeRobot dataset at --root (only once the new one is complete).
    overwrite: bool = False
    # Upload the dataset and its dataset card to the Hugging Face Hub under --repo_id.
    push_to_hub: bool = False
    # Create the Hub repository as private.
    private: bool = False
    # License id written to the dataset card. The LOReL release states no license.
    license: str = "other"

    def __post_init__(self):
        _check_repo_id(self.repo_id)
        _check_positive("max_episodes", self.max_episodes)
        _check_positive("chunk_episodes", self.chunk_episodes)
        _check_positive("workers", self.workers)
        _check_positive("part_episodes", self.part_episodes)
        _check_shards(self.num_shards, self.shard_index, self.push_to_hub)
        _check_png_compress_level(self.png_compress_level)
        if self.image_writer_threads < 0:
            raise ValueError(f"--image_writer_threads={self.image_writer_threads}: expected 0 or more")


@dataclass
class Mt10ConvertConfig:
    """Collect Meta-World MT10 demos from metaworld's scripted experts into a LeRobotDataset v3."""

    # Dataset id USER/NAME, stored in the metadata and used by --push_to_hub.
    repo_id: str
    # Output directory. It must not exist, unless --overwrite is given.
    root: Path
    # "all" for the ten MT10 tasks, or a comma-separated list of them (e.g. reach-v3,push-v3).
    tasks: str = "all"
    # Episodes kept per task.
    episodes_per_task: int = 100
    # Height and width of the stored camera frames.
    image_size: int = 128
    # Task strings: "paper" (SkillDiffuser's Table 8) or "lerobot" (what lerobot-eval feeds the policy).
    instructions: Instructions = "paper"
    # Seed from which every rollout's seed is derived; the dataset does not depend on --workers.
    seed: int = 0
    # Processes rolling out and writing parts in parallel. Default: this machine's cores.
    workers: int | None = None
    # Episode slots per part: the unit of parallel work and of resuming after an interruption.
    part_episodes: int = 10
    # Split the episode slots (task by task) into this many contiguous shards and collect only
    # --shard_index (one machine's share); `skilldiffuser-convert aggregate` merges the shards' datasets.
    num_shards: int = 1
    # The shard to collect, in [0, --num_shards).
    shard_index: int = 0
    # Steps after which a rollout stops and counts as failed (metaworld allows at most 500).
    max_episode_steps: int = 500
    # Rollouts tried, each with its own seed, before an episode slot is given up.
    attempts_per_episode: int = 5
    # Keep every first rollout, successful or not, instead of retrying failures.
    keep_failed: bool = False
    # Std of Gaussian noise added to every action the env executes (0: none); the dataset records the
    # expert's own action, so the demos also show how to come back to the expert's path (DART).
    action_noise: float = 0.0
    # Record `observation.environment_state`: the task's goal position (x, y, z), which Meta-World's
    # observation carries and the frames show only as a 2 cm marker (0-1 pixel at 32 px) or not at all.
    # configs/mt10_cpu.json learns to estimate it from the first frame (its training target only); a
    # policy that reads it as an input needs `lerobot-eval --env.goal_state=true`. false: frames and agent_pos only.
    goal_state: bool = True
    # With --goal_state, record after the goal the position (x, y, z) of the task's object (puck, peg,
    # handle, button; Meta-World's observation[4:7]) in each frame: configs/mt10_cpu.json's estimator learns
    # to find its start in the first frame beside the goal. false: the goal only.
    object_state: bool = True
    # Render without shadows and multisampling: several times faster on a CPU renderer.
    fast_rendering: bool = True
    # With --fast_rendering, keep the scene's 4x multisampling: without it the goal marker, smaller
    # than a pixel at 32 px, is drawn whole or not at all (at 32 px it costs the env about 45 percent of its speed).
    multisampling: bool = False
    # Draw every frame at this many times --image_size and average each block into a pixel (1: off):
    # the goal marker then shades its pixels by how much of them it covers; 4 renders 128 px frames
    # for 32 px data, faster than --multisampling at 32 px. Unset: the largest factor that keeps the
    # drawn frames within 128 px (4 at 32 px, 1 from 65 px on), what `--env.type=mt10` does by default.
    supersampling: int | None = None
    # Store frames as AV1 videos (smaller, lossy) instead of lossless PNG frames in the parquet files.
    use_videos: bool = False
    # zlib level of the PNG frames (0-9; without --use_videos), as for `lorel`.
    png_compress_level: int = DEFAULT_PNG_COMPRESS_LEVEL
    # Threads writing temporary frames for the video encoder (--use_videos only; 0: in the main thread).
    image_writer_threads: int = 4
    # Replace an existing LeRobot dataset at --root (only once the new one is complete).
    overwrite: bool = False
    # Upload the dataset and its dataset card to the Hugging Face Hub under --repo_id.
    push_to_hub: bool = False
    # Create the Hub repository as private.
    private: bool = False
    # License id written to the dataset card (Meta-World is MIT-licensed).
    license: str = "mit"

    def __post_init__(self):
        _check_repo_id(self.repo_id)
        _check_positive("episodes_per_task", self.episodes_per_task)
        _check_positive("image_size", self.image_size)
        if self.supersampling is None:
            self.supersampling = default_supersampling(self.image_size)
        _check_positive("supersampling", self.supersampling)
        _check_positive("workers", self.workers)
        _check_positive("part_episodes", self.part_episodes)
        _check_shards(self.num_shards, self.shard_index, self.push_to_hub)
        _check_positive("max_episode_steps", self.max_episode_steps)
        _check_positive("attempts_per_episode", self.attempts_per_episode)
        _check_png_compress_level(self.png_compress_level)
        if self.seed < 0:
            raise ValueError(f"--seed={self.seed}: expected 0 or more")
        if self.action_noise < 0:
            raise ValueError(f"--action_noise={self.action_noise}: expected 0 or more")
        if self.image_writer_threads < 0:
            raise ValueError(f"--image_writer_threads={self.image_writer_threads}: expected 0 or more")


@dataclass
class AggregateConfig:
    """Merge datasets converted as shards (--num_shards, --shard_index) into one LeRobotDataset v3."""

    # Comma-separated roots of the shards' datasets, in shard order (e.g. out/shard-0,out/shard-1).
    shards: str
    # Dataset id USER/NAME of the merged dataset, stored in the metadata and used by --push_to_hub.
    repo_id: str
    # Output directory. It must not exist, unless --overwrite is given.
    root: Path
    # Replace an existing LeRobot dataset at --root (only once the merged one is complete).
    overwrite: bool = False
    # Upload the merged dataset and its dataset card to the Hugging Face Hub under --repo_id.
    push_to_hub: bool = False
    # Create the Hub repository as private.
    private: bool = False
    # License id written to the dataset card.
    license: str = "other"

    def __post_init__(self):
        _check_repo_id(self.repo_id)
        if not self.shard_roots():
            raise ValueError(f"--shards={self.shards!r}: expected a comma-separated list of dataset roots")

    def shard_roots(self) -> list[Path]:
        return [Path(shard) for shard in self.shards.split(",") if shard.strip()]


@dataclass
class LorelCollectConfig:
    """Roll out random actions in the rebuilt LOReL Sawyer env and write LOReL-format files."""

    # Number of episodes (of 20 steps) to collect.
    episodes: int
    # Output directory for data.hdf5, labels.csv and label_stats.json. It must not exist, unless --overwrite.
    out: Path
    # Base seed: episode i is reset with a seed drawn from (seed, i).
    seed: int = 0
    # Worker processes rolling out episodes in parallel (1: in this process).
    workers: int = 1
    # Render without the shadow map and multisampling (faster, less faithful frames).
    fast_rendering: bool = False
    # gzip level of the HDF5 datasets (0: uncompressed).
    compression: int = 4
    # Replace an existing --out directory.
    overwrite: bool = False

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"--episodes={self.episodes}: expected a positive integer")
        if self.workers < 1:
            raise ValueError(f"--workers={self.workers}: expected a positive integer")
        if not 0 <= self.compression <= 9:
            raise ValueError(f"--compression={self.compression}: expected 0 to 9")
