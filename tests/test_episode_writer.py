"""EpisodeWriter writes what lerobot's own add_frame / save_episode path writes, from memory."""

import json

import numpy as np
import pandas as pd
import PIL.Image
import pytest
from lerobot.datasets.compute_stats import compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_contents import dataset_contents
from dataset_conversion.episode_writer import EpisodeWriter, PixelStats, image_stats
from dataset_conversion.output import WRITE_ONLY_VIDEO_BACKEND
from dataset_conversion.parts import FrameCountError, check_episode_lengths

FPS = 10
FEATURES = {
    "observation.image": {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (4,), "names": ["a", "b", "c", "d"]},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
}
LENGTHS = (30, 17, 30, 5, 30, 30)
DATA_FILE_MB = 1  # random 64x64 frames: about 12 KB each as PNG, so these episodes fill two 1 MB files


def episodes() -> list[tuple[dict[str, np.ndarray], str]]:
    rng = np.random.default_rng(0)
    return [
        (
            {
                "observation.image": rng.integers(0, 256, (length, 64, 64, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
                "action": rng.normal(size=(length, 2)).astype(np.float32),
            },
            f"task {index % 3}",
        )
        for index, length in enumerate(LENGTHS)
    ]


@pytest.fixture(scope="module")
def both_writers(tmp_path_factory):
    """The same episodes written by lerobot's LeRobotDataset and by EpisodeWriter."""
    root = tmp_path_factory.mktemp("writers")
    lerobot = LeRobotDataset.create(
        "test/writer",
        fps=FPS,
        features=FEATURES,
        root=root / "lerobot",
        robot_type="sawyer",
        use_videos=False,
        video_backend=WRITE_ONLY_VIDEO_BACKEND,
        data_files_size_in_mb=DATA_FILE_MB,
    )
    ours = EpisodeWriter("test/writer", root / "ours", FPS, FEATURES, "sawyer", data_files_size_in_mb=DATA_FILE_MB)
    for frames, task in episodes():
        for step in range(len(frames["action"])):
            lerobot.add_frame({key: value[step] for key, value in frames.items()} | {"task": task})
        lerobot.save_episode()
        ours.add_episode(frames, task)
    lerobot.finalize()
    ours.finalize()
    return root / "lerobot", root / "ours"


def test_metadata_equals_lerobots(both_writers):
    lerobot, ours = both_writers
    for name in ("info.json", "stats.json"):
        assert json.loads((ours / "meta" / name).read_text()) == json.loads((lerobot / "meta" / name).read_text())
    pd.testing.assert_frame_equal(
        pd.read_parquet(ours / "meta" / "tasks.parquet"), pd.read_parquet(lerobot / "meta" / "tasks.parquet")
    )
    episodes_file = "meta/episodes/chunk-000/file-000.parquet"
    pd.testing.assert_frame_equal(pd.read_parquet(ours / episodes_file), pd.read_parquet(lerobot / episodes_file))


def test_data_files_equal_lerobots(both_writers):
    lerobot, ours = both_writers
    files = sorted(path.relative_to(lerobot) for path in (lerobot / "data").rglob("*.parquet"))
    assert len(files) > 1  # the episodes rolled over into a second data file
    assert sorted(path.relative_to(ours) for path in (ours / "data").rglob("*.parquet")) == files
    assert dataset_contents(ours) == dataset_contents(lerobot)


def test_lerobot_reads_every_frame_back(both_writers):
    _, ours = both_writers
    dataset = LeRobotDataset("test/writer", root=ours, video_backend=WRITE_ONLY_VIDEO_BACKEND)
    assert dataset.meta.total_frames == sum(LENGTHS)
    frames, task = episodes()[3]
    start = sum(LENGTHS[:3])
    for step in range(LENGTHS[3]):
        item = dataset[start + step]
        image = (item["observation.image"] * 255).round().byte().permute(1, 2, 0).numpy()
        assert np.array_equal(image, frames["observation.image"][step])
        assert np.array_equal(item["observation.state"].numpy(), frames["observation.state"][step])
        assert item["task"] == task and item["frame_index"].item() == step


def test_png_compress_level_changes_the_bytes_not_the_frames(tmp_path):
    sizes = {}
    for level in (0, 9):
        writer = EpisodeWriter("test/writer", tmp_path / str(level), FPS, FEATURES, None, png_compress_level=level)
        for frames, task in episodes()[:2]:
            smooth = np.cumsum(frames["observation.image"] // 64, axis=2).astype(np.uint8)  # noise does not compress
            writer.add_episode({**frames, "observation.image": smooth}, task)
        writer.finalize()
        sizes[level] = sum(path.stat().st_size for path in (tmp_path / str(level) / "data").rglob("*.parquet"))
    assert dataset_contents(tmp_path / "0") == dataset_contents(tmp_path / "9")
    assert sizes[0] > sizes[9]


def test_frame_count_check_names_the_short_episode(both_writers):
    _, ours = both_writers
    check_episode_lengths(ours, LENGTHS)  # the true counts pass
    claimed = list(LENGTHS)
    claimed[4] += 1
    with pytest.raises(FrameCountError, match="episode 4 has 30, expected 31"):
        check_episode_lengths(ours, claimed)
    with pytest.raises(FrameCountError, match="cover 6 episodes, expected 7"):
        check_episode_lengths(ours, [*LENGTHS, 1])


def test_episode_writer_refuses_videos_and_ragged_episodes(tmp_path):
    with pytest.raises(ValueError, match="not videos"):
        EpisodeWriter(
            "test/writer", tmp_path / "v", FPS, {"cam": {**FEATURES["observation.image"], "dtype": "video"}}, None
        )
    writer = EpisodeWriter("test/writer", tmp_path / "r", FPS, FEATURES, None)
    frames, task = episodes()[0]
    with pytest.raises(ValueError, match="missing the features"):
        writer.add_episode({"action": frames["action"]}, task)
    with pytest.raises(ValueError, match="'action' has 29 frames, expected 30"):
        writer.add_episode({**frames, "action": frames["action"][:-1]}, task)


def _lerobots_image_stats(frames: np.ndarray, directory) -> dict[str, np.ndarray]:
    """lerobot's compute_episode_stats of an image feature, from the frames as PNG files."""
    paths = []
    for index, frame in enumerate(frames):
        paths.append(str(directory / f"frame-{index:06d}.png"))
        PIL.Image.fromarray(frame).save(paths[-1])
    feature = {"dtype": "image", "shape": frames.shape[1:], "names": ["height", "width", "channels"]}
    return compute_episode_stats({"image": paths}, {"image": feature})["image"]


def _frame_sets() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    gradient = np.linspace(0, 255, 64)[None, None, :, None]
    return {
        "camera-like": (rng.integers(0, 30, (20, 64, 64, 3)) + gradient * 0.8).astype(np.uint8),
        # channel sums above 2**24, where float32 sums round: the order of the additions matters
        "bright": rng.integers(230, 256, (40, 64, 64, 3), dtype=np.uint8),
        "constant": np.full((7, 16, 16, 3), 128, dtype=np.uint8),
        "black and white": rng.choice(np.array([0, 255], dtype=np.uint8), (3, 8, 8, 3)),
        "more frames than sampled": rng.integers(0, 256, (700, 8, 8, 3), dtype=np.uint8),
        "downsampled": rng.integers(0, 256, (2, 320, 320, 3), dtype=np.uint8),
    }


@pytest.mark.parametrize("name", list(_frame_sets()))
def test_image_stats_equal_lerobots_to_the_bit(name, tmp_path):
    frames = _frame_sets()[name]
    ours, lerobots = image_stats(frames), _lerobots_image_stats(frames, tmp_path)
    assert list(ours) == list(lerobots)
    for stat, value in lerobots.items():
        assert ours[stat].dtype == value.dtype and ours[stat].shape == value.shape, stat
        assert np.array_equal(ours[stat], value), stat


def test_pixel_stats_take_one_batch_of_uint8_pixels():
    with pytest.raises(ValueError, match="uint8"):
        PixelStats().update_pixels(np.zeros((3, 10), dtype=np.float32))
    stats = PixelStats()
    stats.update_pixels(np.zeros((3, 10), dtype=np.uint8))
    with pytest.raises(ValueError, match="one batch"):
        stats.update_pixels(np.zeros((3, 10), dtype=np.uint8))
