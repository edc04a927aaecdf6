"""Write whole in-memory episodes into a LeRobotDataset v3 whose camera features are PNG images.

Written by hand because lerobot's `LeRobotDataset.add_frame` / `save_episode` path costs about
250 ms for a 20-frame 64x64 LOReL episode (measured with cProfile): every frame goes to a
temporary PNG file, and every episode builds a `datasets.Dataset`, fingerprints it and re-reads
the PNG files (`embed_images`), then reads them a third time for its statistics. This writer
produces the same files from memory: the data parquet files with lerobot's schema (one row group
per episode, rolled over at the dataset's `data_files_size_in_mb`), while everything else, the
episode metadata, tasks, info.json and stats.json, is written by lerobot's own
`LeRobotDatasetMetadata`; the episode statistics are lerobot's: `compute_episode_stats` for the
numeric features and, for the images, lerobot's image sampling and `RunningQuantileStats`, filled
from pixel counts (`PixelStats`). `tests/test_episode_writer.py` checks that a dataset written here
equals the one lerobot's own path writes from the same frames.
"""

import io
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import datasets
import numpy as np
import PIL.Image
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import (
    RunningQuantileStats,
    aggregate_stats,
    auto_downsample_height_width,
    compute_episode_stats,
    sample_indices,
)
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import get_file_size_in_mb, write_info, write_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import update_chunk_file_indices
from lerobot.utils.utils import flatten_dict

from dataset_conversion.output import WRITE_ONLY_VIDEO_BACKEND

# lerobot's compression level for "image" features (LeRobotDataset.add_frame); PNG is lossless at
# every level, so the level trades encoding time for file size only.
LEROBOT_PNG_COMPRESS_LEVEL = 6
# Episodes of metadata lerobot buffers before it writes them to meta/episodes/.
METADATA_BUFFER_EPISODES = 100
IMAGE_CHANNEL_SCALE = 255.0  # lerobot's image statistics are in [0, 1]
UINT8_LEVELS = 256
HISTOGRAM_PADDING = 1e-10  # RunningQuantileStats widens its first histogram's range by this on both sides
# Columns lerobot fills in itself (LeRobotDataset.add_frame / save_episode).
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
IMAGE_FILE_NAME = "frame-{:06d}.png"  # the name lerobot's writer gives a frame's image


@contextmanager
def datasets_progress_bars_off() -> Iterator[None]:
    """No `datasets` progress bar in the block (lerobot's SuppressProgressBars calls a function that
    datasets 4 no longer has, so it suppresses nothing)."""
    were_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if were_on:
            datasets.enable_progress_bars()


def encode_png(image: np.ndarray, compress_level: int) -> bytes:
    """(H, W, 3) uint8 to PNG bytes."""
    buffer = io.BytesIO()
    PIL.Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="png", compress_level=compress_level)
    return buffer.getvalue()


class PixelStats(RunningQuantileStats):
    """lerobot's `RunningQuantileStats` of one batch of uint8 pixels, computed without sorting them.

    For an image, lerobot's `get_feature_stats` feeds every sampled pixel, as a (pixels, channels)
    float32 array, to `RunningQuantileStats.update`: six float32 reductions over the pixel axis
    and, per channel, a histogram that sorts the pixels (about a third of a LOReL part's writing
    time). `update_pixels` sets the same state from the channels' contiguous rows: the means as the
    same sequential float32 sums (numpy reduces that axis one row after the other; `accumulate`
    adds in the same order), and the histograms from counts of the 256 possible values, each
    binned by the comparison `np.histogram` makes. The statistics (`get_statistics`, lerobot's) are
    then lerobot's to the bit; `tests/test_episode_writer.py` compares them.
    """

    def update_pixels(self, pixels: np.ndarray) -> None:
        """`pixels`: (channels, N) uint8, each row in the order lerobot's batch holds them."""
        if self._count != 0:
            raise ValueError("PixelStats takes one batch of pixels")
        if pixels.dtype != np.uint8:
            raise ValueError(f"PixelStats counts uint8 pixels, got {pixels.dtype}")
        values = pixels.astype(np.float32)  # (C, N)
        count = values.shape[1]
        self._count = count
        self._mean = np.add.accumulate(values, axis=1)[:, -1] / count
        self._mean_of_squares = np.add.accumulate(values * values, axis=1)[:, -1] / count
        self._min = pixels.min(axis=1).astype(np.float32)
        self._max = pixels.max(axis=1).astype(np.float32)
        # lerobot's bin edges, from the same float32 extremes.
        self._bin_edges = [
            np.linspace(self._min[i] - HISTOGRAM_PADDING, self._max[i] + HISTOGRAM_PADDING, self._num_quantile_bins + 1)
            for i in range(len(values))
        ]
        levels = np.arange(UINT8_LEVELS, dtype=np.float32)
        self._histograms = []
        for channel, edges in zip(pixels, self._bin_edges, strict=True):
            # np.histogram's bin of a value v: edges[k] <= v < edges[k + 1], the last bin closed.
            bins = np.clip(np.searchsorted(edges, levels, side="right") - 1, 0, self._num_quantile_bins - 1)
            level_counts = np.bincount(channel, minlength=UINT8_LEVELS)
            self._histograms.append(np.bincount(bins, weights=level_counts, minlength=self._num_quantile_bins))


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's statistics of an image feature, (T, H, W, 3) uint8 frames, as `compute_episode_stats`
    computes them from image files: the same sampled frames, per channel, scaled to [0, 1]."""
    sampled = frames[sample_indices(len(frames))].transpose(0, 3, 1, 2)  # (S, 3, H, W)
    sampled = np.stack([auto_downsample_height_width(image) for image in sampled])
    channels = sampled.shape[1]
    # lerobot's batch is (S, H, W, C) flattened to (S * H * W, C); its columns, as rows:
    pixels = np.ascontiguousarray(sampled.transpose(1, 0, 2, 3)).reshape(channels, -1)
    running = PixelStats()
    running.update_pixels(pixels)
    stats = running.get_statistics() | {"count": np.array([len(sampled)])}
    return {
        name: value if name == "count" else value.reshape(channels, 1, 1) / IMAGE_CHANNEL_SCALE
        for name, value in stats.items()
    }


class EpisodeWriter:
    """Creates a dataset at `root` and appends episodes to it; `finalize()` makes it readable.

    Every feature of `features` must be an "image" feature ((H, W, 3) uint8) or a numeric vector.
    """

    def __init__(
        self,
        repo_id: str,
        root: Path,
        fps: int,
        features: dict[str, dict],
        robot_type: str | None,
        data_files_size_in_mb: int | None = None,  # None: lerobot's default
        png_compress_level: int = LEROBOT_PNG_COMPRESS_LEVEL,
    ):
        if any(feature["dtype"] == "video" for feature in features.values()):
            raise ValueError("EpisodeWriter stores camera frames as PNG images, not videos")
        self.meta = LeRobotDatasetMetadata.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            robot_type=robot_type,
            root=root,
            use_videos=False,
            metadata_buffer_size=METADATA_BUFFER_EPISODES,
            data_files_size_in_mb=data_files_size_in_mb,
        )
        self._png_compress_level = png_compress_level
        self._schema = get_hf_features_from_features(self.meta.features).arrow_schema
        self._image_keys = set(self.meta.image_keys)
        self._writer: pq.ParquetWriter | None = None
        self._chunk_index = 0
        self._file_index = 0
        self._file_first_frame = 0

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> None:
        """Append one episode: `frames` maps every user feature of the dataset to its (T, ...) array."""
        missing = set(self.meta.features) - set(frames) - set(INDEX_COLUMNS)
        if missing:
            raise ValueError(f"episode is missing the features {sorted(missing)}")
        length = len(next(iter(frames.values())))
        episode_index = self.meta.total_episodes
        first_frame = self.meta.total_frames
        self.meta.save_episode_tasks([task])
        frame_index = np.arange(length, dtype=np.int64)
        columns = {
            **{key: np.asarray(value) for key, value in frames.items()},
            "timestamp": frame_index / self.meta.fps,  # float64 for the statistics, as lerobot's
            "frame_index": frame_index,
            "episode_index": np.full(length, episode_index, dtype=np.int64),
            "index": np.arange(first_frame, first_frame + length, dtype=np.int64),
            "task_index": np.full(length, self.meta.get_task_index(task), dtype=np.int64),
        }
        for key, value in columns.items():
            if len(value) != length:
                raise ValueError(f"episode feature {key!r} has {len(value)} frames, expected {length}")

        numeric = {key: value for key, value in columns.items() if key not in self._image_keys}
        numeric_stats = compute_episode_stats(numeric, self.meta.features)
        stats = {  # in the features' order, as lerobot's
            key: image_stats(columns[key]) if key in self._image_keys else numeric_stats[key]
            for key in self.meta.features
        }
        location = self._write_data(columns, length)
        self._save_episode_metadata(
            episode_index,
            length,
            task,
            stats,
            {**location, "dataset_from_index": first_frame, "dataset_to_index": first_frame + length},
        )

    def finalize(self) -> None:
        """Close the data file, write info.json and stats.json, flush lerobot's metadata. Idempotent."""
        self._close_data_file()
        write_info(self.meta.info, self.meta.root)
        if self.meta.stats is not None:
            write_stats(self.meta.stats, self.meta.root)
        self.meta.finalize()

    def _save_episode_metadata(
        self, episode_index: int, length: int, task: str, stats: dict[str, dict], location: dict[str, int]
    ) -> None:
        """`LeRobotDatasetMetadata.save_episode` without its two JSON writes, which `finalize` makes once.

        lerobot rewrites info.json and stats.json after every episode: about a tenth of a LOReL
        worker's time (1,900 writes per 950 episodes, in a cProfile of 2026-12-17). Nothing reads a
        dataset before it is finalized, so the counts and statistics stay in memory until then.
        """
        episode = {"episode_index": episode_index, "tasks": [task], "length": length, **location}
        self.meta._save_episode_metadata(episode | flatten_dict({"stats": stats}))
        info = self.meta.info
        info.total_episodes += 1
        info.total_frames += length
        info.total_tasks = len(self.meta.tasks)
        info.splits = {"train": f"0:{info.total_episodes}"}
        self.meta.stats = stats if self.meta.stats is None else aggregate_stats([self.meta.stats, stats])

    def _write_data(self, columns: dict[str, np.ndarray], length: int) -> dict[str, int]:
        if self._writer is not None and self._file_is_full(length):
            self._close_data_file()
            self._chunk_index, self._file_index = update_chunk_file_indices(
                self._chunk_index, self._file_index, self.meta.chunks_size
            )
            self._file_first_frame = self.meta.total_frames
        if self._writer is None:
            path = self._data_path()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, schema=self._schema, compression="snappy", use_dictionary=True)
        arrays = [self._arrow_column(name, columns[name]) for name in self._schema.names]
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self._schema))  # one row group
        return {"data/chunk_index": self._chunk_index, "data/file_index": self._file_index}

    def _arrow_column(self, name: str, values: np.ndarray) -> pa.Array:
        field_type = self._schema.field(name).type
        if name in self._image_keys:  # datasets' Image storage: struct<bytes, path>, named as lerobot names them
            images = [
                {"bytes": encode_png(image, self._png_compress_level), "path": IMAGE_FILE_NAME.format(frame)}
                for frame, image in enumerate(values)
            ]
            return pa.array(images, type=field_type)
        if pa.types.is_fixed_size_list(field_type):
            flat = pa.array(values.reshape(-1).astype(field_type.value_type.to_pandas_dtype()))
            return pa.FixedSizeListArray.from_arrays(flat, field_type.list_size)
        return pa.array(values.reshape(-1).astype(field_type.to_pandas_dtype()))

    def _file_is_full(self, length: int) -> bool:
        """lerobot's rule: start a new file when this episode would take the current one past the limit."""
        size_mb = get_file_size_in_mb(self._data_path())
        frames_in_file = self.meta.total_frames - self._file_first_frame
        per_frame_mb = size_mb / frames_in_file if frames_in_file else 0.0
        return size_mb + per_frame_mb * length >= self.meta.data_files_size_in_mb

    def _data_path(self) -> Path:
        return self.meta.root / self.meta.data_path.format(chunk_index=self._chunk_index, file_index=self._file_index)

    def _close_data_file(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class VideoEpisodeWriter:
    """EpisodeWriter's interface over lerobot's own writer, for datasets with video features."""

    def __init__(
        self,
        repo_id: str,
        root: Path,
        fps: int,
        features: dict[str, dict],
        robot_type: str | None,
        image_writer_threads: int,
    ):
        self.dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            root=root,
            robot_type=robot_type,
            use_videos=True,
            image_writer_threads=image_writer_threads,
            video_backend=WRITE_ONLY_VIDEO_BACKEND,
        )

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> None:
        length = len(next(iter(frames.values())))
        with datasets_progress_bars_off():  # a `datasets` bar per episode
            for step in range(length):
                self.dataset.add_frame({key: value[step] for key, value in frames.items()} | {"task": task})
            self.dataset.save_episode()

    def finalize(self) -> None:
        self.dataset.finalize()


def make_episode_writer(
    repo_id: str,
    root: Path,
    fps: int,
    features: dict[str, dict],
    robot_type: str | None,
    image_writer_threads: int,
    png_compress_level: int,
) -> EpisodeWriter | VideoEpisodeWriter:
    """EpisodeWriter for PNG frames; lerobot's own writer (through VideoEpisodeWriter) for videos."""
    if any(feature["dtype"] == "video" for feature in features.values()):
        return VideoEpisodeWriter(repo_id, root, fps, features, robot_type, image_writer_threads)
    return EpisodeWriter(repo_id, root, fps, features, robot_type, png_compress_level=png_compress_level)
