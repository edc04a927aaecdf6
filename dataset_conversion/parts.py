"""Resumable, parallel conversion: parts written by worker processes, merged by lerobot.

A converter cuts its source into parts (LOReL: ranges of source episodes; MT10: ranges of episode
slots). Each part becomes a small, complete LeRobotDataset, written by a worker process, and once
every part is finished lerobot's `aggregate_datasets` merges them, in part order, into the
dataset. Everything happens in a work directory beside `--root`:

    .<name>.partial/run.json          what is converted: converter, options, source files
    .<name>.partial/parts/part-00007  a finished part: `dataset/` and `part.json` (its report)
    .<name>.partial/parts/.part-00007.tmp   a part being written
    .<name>.partial/merged/<name>     the merge in progress

A part is finished when its directory is renamed from `.tmp`, after its episodes' frame counts
were checked, so a `kill -9` at any moment leaves finished parts and at most one half-written
part per worker. Rerunning the same command (same `run.json`) keeps the finished parts and
converts the others; with other options it starts over. The dataset appears at `--root` only when
the merged dataset, checked again, is renamed there; the work directory is then deleted. Two
conversions into the same `--root` must therefore not run at the same time.
"""

import dataclasses
import functools
import json
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets
import pyarrow.parquet as pq
from datasets.table import embed_table_storage
from lerobot.datasets import io_utils
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.io_utils import load_episodes, load_info
from tqdm import tqdm

from dataset_conversion.episode_writer import datasets_progress_bars_off
from dataset_conversion.errors import ConversionInputError

logger = logging.getLogger(__name__)

WORK_DIR_SUFFIX = ".partial"
RUN_FILE = "run.json"
PARTS_DIR = "parts"
PART_DATASET = "dataset"
PART_REPORT = "part.json"
MERGED_DIR = "merged"
DATASETS_CACHE_DIR = "datasets_cache"
TMP_SUFFIX = ".tmp"
REPLACED_DIR = "replaced"  # where publish() moves the dataset it replaces, inside the work dir
EPISODE_LENGTHS = "episode_lengths"  # the key of a part's report that lists its episodes' frame counts
# Rows per call of the image embedding in a merge (see `batched_image_embedding`).
EMBED_BATCH_ROWS = 100
# Options that change how a conversion runs or what happens to its result, not the dataset itself.
RUN_ONLY_OPTIONS = ("workers", "overwrite", "push_to_hub", "private", "license", "image_writer_threads")


class FrameCountError(RuntimeError):
    """A written episode does not have the frames its source has."""


@dataclass(frozen=True)
class Part:
    index: int
    work: Any  # what the converter's part writer needs (picklable: it goes to a worker process)


# Writes the part's episodes as a finalized LeRobotDataset at the given root and returns the part's
# report, a JSON-able dict with EPISODE_LENGTHS: the source's frame count of each episode written.
PartWriter = Callable[[Any, Path], dict]


def default_workers() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0))


def source_identity(*paths: Path) -> dict[str, list[int]]:
    """Size and modification time of each source file: a changed file means a fresh start."""
    return {str(path.absolute()): [path.stat().st_size, path.stat().st_mtime_ns] for path in paths}


def shard_range(num_items: int, num_shards: int, shard_index: int) -> tuple[int, int]:
    """Items [start, stop) of shard `shard_index` of `num_shards` contiguous, near-equal shards."""
    return num_items * shard_index // num_shards, num_items * (shard_index + 1) // num_shards


def part_ranges(start: int, stop: int, part_size: int) -> list[tuple[int, int]]:
    """[start, stop) cut into ranges of `part_size` items (the last one may be shorter)."""
    return [(first, min(first + part_size, stop)) for first in range(start, stop, part_size)]


def output_options(cfg: Any) -> dict:
    """The options of a conversion config that shape its dataset: a resumed run must have the same."""
    return {key: value for key, value in dataclasses.asdict(cfg).items() if key not in RUN_ONLY_OPTIONS}


@contextmanager
def parted_output(root: Path, run: dict) -> Iterator[Path]:
    """The work directory of a conversion (see the module docstring), kept for a resume on the way out.

    The exceptions: a ConversionInputError deletes it (the input must change, and with it `run`),
    and so does the conversion's success, through `publish`.
    """
    work_dir = open_work_dir(root, run)
    try:
        yield work_dir
    except ConversionInputError:
        shutil.rmtree(work_dir, ignore_errors=True)
        raise
    except BaseException:
        logger.error("Interrupted; the finished parts stay in %s: rerun the same command to resume", work_dir)
        raise


def work_dir_of(root: Path) -> Path:
    root = root.absolute()
    return root.parent / f".{root.name}{WORK_DIR_SUFFIX}"


def open_work_dir(root: Path, run: dict) -> Path:
    """The work directory of `root`, resumed if an earlier run of the same `run` left it, else fresh."""
    work_dir = work_dir_of(root)
    run_file = work_dir / RUN_FILE
    if work_dir.exists():
        if run_file.is_file() and json.loads(run_file.read_text()) == _as_json(run):
            logger.info("Resuming the interrupted conversion in %s", work_dir)
            return work_dir
        logger.info("Removing %s, left by an interrupted conversion with other options", work_dir)
        shutil.rmtree(work_dir)
    (work_dir / PARTS_DIR).mkdir(parents=True)
    _write_json_atomically(run_file, _as_json(run))
    return work_dir


def convert_parts(work_dir: Path, parts: Sequence[Part], write_part: PartWriter, workers: int) -> list[dict]:
    """Write every part not finished by an earlier run; return the reports of all parts, in order."""
    parts_dir = work_dir / PARTS_DIR
    for stale in parts_dir.glob(f".*{TMP_SUFFIX}"):
        shutil.rmtree(stale)
    pending = [part for part in parts if not _part_dir(parts_dir, part.index).is_dir()]
    if len(pending) < len(parts):
        logger.info("%d of %d parts were finished by an earlier run", len(parts) - len(pending), len(parts))
    run_part = functools.partial(_write_checked_part, parts_dir=parts_dir, write_part=write_part)
    with tqdm(total=len(parts), initial=len(parts) - len(pending), unit="part", desc="Converting") as progress:
        if workers == 1 or len(pending) <= 1:
            for part in pending:
                run_part(part)
                progress.update()
        else:
            # Forked from a fork server, not from this process (which may hold torch's threads): the
            # server imports the part writer's module (torch and lerobot, ~850 MB a process) once and
            # its workers share those pages. Workers ignore Ctrl-C; the pool is terminated on the way
            # out, so only this process reports the interruption.
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload([write_part.__module__])
            with context.Pool(min(workers, len(pending)), initializer=_ignore_sigint) as pool:
                for _ in pool.imap_unordered(run_part, pending):
                    progress.update()
                pool.close()  # let the workers exit on their own; leaving the block terminates them
                pool.join()
            stop_fork_server()
    return [json.loads((_part_dir(parts_dir, part.index) / PART_REPORT).read_text()) for part in parts]


def stop_fork_server() -> None:
    """Stop this process's fork server, whose imports would otherwise stay in memory through the merge.

    `multiprocessing` has no public call for it (the server lives until this process exits); its
    `ForkServer._stop` is what CPython's own tests use. Without it (another Python) the server stays.
    """
    stop = getattr(multiprocessing.forkserver._forkserver, "_stop", None)
    if stop is not None:
        stop()


def merge_parts(work_dir: Path, parts: Sequence[Part], reports: Sequence[dict], repo_id: str, root_name: str) -> Path:
    """Merge the finished parts that hold episodes, in order; return the merged dataset's root."""
    kept = [(part, report) for part, report in zip(parts, reports, strict=True) if report[EPISODE_LENGTHS]]
    roots = [_part_dir(work_dir / PARTS_DIR, part.index) / PART_DATASET for part, _ in kept]
    lengths = [length for _, report in kept for length in report[EPISODE_LENGTHS]]
    return merge_datasets(work_dir, roots, repo_id, root_name, lengths)


def merge_datasets(
    work_dir: Path, roots: Sequence[Path], repo_id: str, root_name: str, expected_lengths: Sequence[int]
) -> Path:
    """Merge `roots`, in order, with lerobot's aggregate_datasets into `work_dir`; check its episodes.

    Each source keeps its own data file (`concatenate_data=False`): appending sources into one file
    makes lerobot re-read and rewrite that file for every source, quadratic in their number.
    """
    merged = work_dir / MERGED_DIR / root_name
    shutil.rmtree(merged.parent, ignore_errors=True)
    merged.parent.mkdir(parents=True)
    start = time.perf_counter()
    with datasets_cache_in(work_dir / DATASETS_CACHE_DIR), datasets_progress_bars_off(), batched_image_embedding():
        aggregate_datasets([repo_id] * len(roots), repo_id, roots=list(roots), aggr_root=merged, concatenate_data=False)
    logger.info("Merged %d datasets in %.1f s", len(roots), time.perf_counter() - start)
    check_episode_lengths(merged, expected_lengths)
    return merged


def episode_lengths(dataset_root: Path) -> list[int]:
    """The frame count of each episode, from the dataset's metadata."""
    return list(load_episodes(dataset_root)["length"])


def publish(dataset_root: Path, root: Path, overwrite: bool, work_dir: Path) -> None:
    """Move the finished dataset to `root` (replacing a dataset there with `overwrite`); drop the work dir."""
    root = root.absolute()
    if overwrite and root.exists():  # the old dataset goes only now that the new one is complete
        root.rename(work_dir / REPLACED_DIR)
    dataset_root.rename(root)
    shutil.rmtree(work_dir)


def check_episode_lengths(dataset_root: Path, expected: Sequence[int]) -> None:
    """Every episode has its source's frame count: in the metadata, the data files and the videos."""
    info, episodes = load_info(dataset_root), load_episodes(dataset_root)
    lengths = list(episodes["length"])
    if lengths != list(expected):
        raise FrameCountError(f"{dataset_root}: episode frame counts {_mismatch(lengths, expected)}")
    rows = [0] * len(lengths)
    for path in sorted((dataset_root / "data").glob("*/*.parquet")):
        for episode in pq.read_table(path, columns=["episode_index"]).column(0).to_pylist():
            rows[episode] += 1
    if rows != lengths:
        raise FrameCountError(f"{dataset_root}: data rows per episode {_mismatch(rows, lengths)}")
    for key in (key for key, feature in info.features.items() if feature["dtype"] == "video"):
        start, end = episodes[f"videos/{key}/from_timestamp"], episodes[f"videos/{key}/to_timestamp"]
        frames = [round((stop - begin) * info.fps) for begin, stop in zip(start, end, strict=True)]
        if frames != lengths:
            raise FrameCountError(f"{dataset_root}: {key} video frames per episode {_mismatch(frames, lengths)}")


def _embed_images_in_batches(dataset: datasets.Dataset) -> datasets.Dataset:
    """lerobot's `io_utils.embed_images`, on `EMBED_BATCH_ROWS` rows per call instead of one."""
    dataset_format = dataset.format
    embedded = dataset.with_format("arrow").map(embed_table_storage, batched=True, batch_size=EMBED_BATCH_ROWS)
    return embedded.with_format(**dataset_format)


@contextmanager
def batched_image_embedding() -> Iterator[None]:
    """lerobot's `embed_images` runs `embed_table_storage` in batches for the block.

    lerobot's aggregation writes every data file of an image dataset through `embed_images`, which
    maps `embed_table_storage` over the rows one at a time (`batched=False`): about 0.85 ms a frame,
    most of a merge. The same function over batches of rows gives the same table (the tests
    compare) about 40 times faster. No lerobot option does this; the swap is undone on leaving.
    """
    original = io_utils.embed_images
    io_utils.embed_images = _embed_images_in_batches
    try:
        yield
    finally:
        io_utils.embed_images = original


@contextmanager
def datasets_cache_in(cache_dir: Path) -> Iterator[None]:
    """Point the `datasets` cache at `cache_dir` for the block, then delete it.

    lerobot's aggregation reads every part through `datasets.Dataset.from_parquet`, which copies it
    into that cache: a second copy of the whole dataset that would otherwise stay in the user's cache.
    """
    previous = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = cache_dir
    try:
        yield
    finally:
        datasets.config.HF_DATASETS_CACHE = previous
        shutil.rmtree(cache_dir, ignore_errors=True)


def _write_checked_part(part: Part, parts_dir: Path, write_part: PartWriter) -> None:
    tmp = parts_dir / f".{_part_dir(parts_dir, part.index).name}{TMP_SUFFIX}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    report = write_part(part.work, tmp / PART_DATASET)
    if report[EPISODE_LENGTHS]:  # a part may keep no episode (MT10: every rollout failed)
        check_episode_lengths(tmp / PART_DATASET, report[EPISODE_LENGTHS])
    _write_json_atomically(tmp / PART_REPORT, report)
    tmp.rename(_part_dir(parts_dir, part.index))  # the commit: the part is finished


def _part_dir(parts_dir: Path, index: int) -> Path:
    return parts_dir / f"part-{index:05d}"


def _mismatch(found: Sequence[int], expected: Sequence[int]) -> str:
    if len(found) != len(expected):
        return f"cover {len(found)} episodes, expected {len(expected)}"
    episode = next(index for index, (a, b) in enumerate(zip(found, expected, strict=True)) if a != b)
    return f"differ from the source's: episode {episode} has {found[episode]}, expected {expected[episode]}"


def _as_json(value: dict) -> dict:
    return json.loads(json.dumps(value, default=str))


def _write_json_atomically(path: Path, value: dict) -> None:
    tmp = path.with_name(f".{path.name}{TMP_SUFFIX}")
    tmp.write_text(json.dumps(value, indent=2, default=str))
    tmp.rename(path)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
