"""`skilldiffuser-convert lorel` on small synthetic LOReL files, read back with LeRobotDataset."""

import json
import logging
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import psutil
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_contents import dataset_contents, saved_rerun_recording
from dataset_conversion.cli import EXIT_INTERRUPTED, EXIT_USER_ERROR, main
from dataset_conversion.episode_writer import EpisodeWriter
from dataset_conversion.lorel import FPS, SAWYER_ACTION_NAMES, SAWYER_STATE_NAMES, plan_episodes
from dataset_conversion.lorel_hdf5 import to_uint8_image
from dataset_conversion.output import REPORT_FILE
from dataset_conversion.parts import PARTS_DIR, FrameCountError, merge_parts, work_dir_of
from tiny_setup import LEROBOT_TRAIN, lerobot_train_args, run_command, tiny_policy_cli_args

REPO_ID = "test/lorel"
HDF5, CSV = "data.hdf5", "labels.csv"
STEPS = 20
HEIGHT, WIDTH = 24, 20  # not square, so a swapped height and width would show
# Trailing spaces, a NaN, "do nothing", "wave", a duplicate task and a blank label.
LABELS = [
    "close drawer ",
    "do nothing",
    None,
    "turn faucet left  ",
    "Wave at the camera",
    "close drawer",
    "   ",
]
KEPT = {0: "close drawer", 3: "turn faucet left", 5: "close drawer"}  # source episode -> task
CHUNK_EPISODES = 3  # does not divide the 7 episodes


@dataclass
class LorelFiles:
    hdf5: Path
    labels: Path
    frames: np.ndarray  # (N, T, H, W, 3 * views) uint8, stored in the file as frames / 255
    actions: np.ndarray  # (N, T, 5) float32
    states: np.ndarray  # (N, T, 15) float32


def write_lorel_files(
    directory: Path,
    labels: dict[str, list[str | None]],
    steps: int = STEPS,
    height: int = HEIGHT,
    width: int = WIDTH,
    views: int = 1,
) -> LorelFiles:
    """A LOReL-format data.hdf5 + labels.csv with random frames, one label column per dict entry."""
    num_episodes = len(next(iter(labels.values())))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(num_episodes, steps, height, width, 3 * views), dtype=np.uint8)
    actions = rng.uniform(-1, 1, size=(num_episodes, steps, 5)).astype(np.float32)
    states = rng.normal(size=(num_episodes, steps, 15)).astype(np.float32)
    files = LorelFiles(directory / HDF5, directory / CSV, frames, actions, states)
    write_hdf5(files.hdf5, {"sim/ims": frames / np.float32(255), "sim/actions": actions, "sim/state": states})
    pd.DataFrame({"Episode Number": range(num_episodes), **labels}).to_csv(files.labels, index=False)
    return files


def write_hdf5(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with h5py.File(path, "w") as file:
        for key, array in arrays.items():
            file[key] = array


def valid_arrays(num_episodes: int = 3, steps: int = 4) -> dict[str, np.ndarray]:
    """The arrays of a small well-formed Sawyer file, for one test at a time to break."""
    rng = np.random.default_rng(0)
    return {
        "sim/ims": rng.uniform(0, 1, size=(num_episodes, steps, 8, 8, 3)).astype(np.float32),
        "sim/actions": rng.uniform(-1, 1, size=(num_episodes, steps, 5)).astype(np.float32),
        "sim/state": rng.normal(size=(num_episodes, steps, 15)).astype(np.float32),
    }


def valid_labels(num_episodes: int = 3) -> pd.DataFrame:
    return pd.DataFrame({"Episode Number": range(num_episodes), "Text Description": ["close drawer"] * num_episodes})


def lorel_args(files: LorelFiles, root: Path, *options: str) -> list[str]:
    return [
        "lorel",
        f"--hdf5={files.hdf5}",
        f"--labels={files.labels}",
        f"--repo_id={REPO_ID}",
        f"--root={root}",
        *options,
    ]


def uint8_hwc(image: torch.Tensor) -> np.ndarray:
    """LeRobotDataset's (C, H, W) float image in [0, 1] back to the stored (H, W, C) uint8 frame."""
    return (image * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()


def episode_items(dataset: LeRobotDataset, episode: int) -> list[dict]:
    start = dataset.meta.episodes[episode]["dataset_from_index"]
    stop = dataset.meta.episodes[episode]["dataset_to_index"]
    return [dataset[index] for index in range(start, stop)]


# Rounding rule.


def test_to_uint8_image_rounds_half_to_even():
    # Values whose float32 product with 255 is exactly k + 0.5: half to even rounds them to the
    # even neighbour (half up would give k + 1 for even k, truncation k for odd k).
    below = np.arange(255)
    candidates = np.float32((below + 0.5) / 255)
    exact = candidates * np.float32(255) == below + 0.5
    halves, below = candidates[exact], below[exact]
    assert len(halves) > 10 and {0, 1} <= set(below % 2)
    assert np.array_equal(to_uint8_image(halves), below + below % 2)
    assert to_uint8_image(np.float32([0.0, 1.0])).tolist() == [0, 255]


def test_to_uint8_image_inverts_division_by_255():
    values = np.arange(256, dtype=np.uint8)
    assert np.array_equal(to_uint8_image(values / np.float32(255)), values)


# Conversion.


def test_convert_sawyer_round_trip(tmp_path, capsys):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS})
    root = tmp_path / "out"

    assert main(lorel_args(files, root, f"--chunk_episodes={CHUNK_EPISODES}")) == 0

    dataset = LeRobotDataset(REPO_ID, root=root)
    assert dataset.fps == FPS == 80
    assert dataset.meta.total_episodes == len(KEPT)
    assert dataset.meta.total_frames == len(KEPT) * STEPS
    assert dataset.features["observation.image"]["dtype"] == "image"
    assert tuple(dataset.features["observation.image"]["shape"]) == (HEIGHT, WIDTH, 3)
    assert dataset.features["observation.state"]["names"] == SAWYER_STATE_NAMES
    assert dataset.features["action"]["names"] == SAWYER_ACTION_NAMES
    for episode, (source, task) in enumerate(KEPT.items()):
        items = episode_items(dataset, episode)
        assert len(items) == STEPS
        for step, item in enumerate(items):
            image = uint8_hwc(item["observation.image"])
            assert np.array_equal(image, files.frames[source, step])
            assert np.array_equal(image, to_uint8_image(files.frames[source, step] / np.float32(255)))
            assert np.array_equal(item["observation.state"].numpy(), files.states[source, step])
            assert np.array_equal(item["action"].numpy(), files.actions[source, step])
            assert item["task"] == task

    kept_actions = files.actions[list(KEPT)].reshape(-1, 5)
    stats = dataset.meta.stats
    assert {"observation.image", "observation.state", "action"} <= set(stats)
    np.testing.assert_allclose(stats["action"]["mean"], kept_actions.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["max"], kept_actions.max(axis=0))
    assert np.asarray(stats["observation.image"]["mean"]).shape == (3, 1, 1)

    report = json.loads((root / REPORT_FILE).read_text())
    assert report["source_episode_of_episode"] == list(KEPT)
    assert report["dropped_labels"]["Text Description"] == {
        "contains 'nothing'": [1],
        "NaN/empty label": [2, 6],
        "contains 'wave'": [4],
    }
    # What the user reads: lerobot's import had already configured the root logger, so these lines
    # reach stderr only because the CLI reconfigures it.
    err = capsys.readouterr().err
    assert "Kept 3 of 7 source episodes, dropped 4" in err
    assert "1 contains 'nothing', 2 NaN/empty label, 1 contains 'wave'" in err
    assert f"Wrote 3 episodes, 60 frames, to {root}" in err
    assert not work_dir_of(root).exists()


def test_convert_keep_all_labels_and_max_episodes(tmp_path):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS})

    assert main(lorel_args(files, tmp_path / "all", "--keep_all_labels")) == 0
    assert main(lorel_args(files, tmp_path / "first4", "--max_episodes=4")) == 0

    every = LeRobotDataset(REPO_ID, root=tmp_path / "all")
    tasks = [episode_items(every, episode)[0]["task"] for episode in range(len(LABELS))]
    assert tasks == [(label or "").strip() for label in LABELS]
    first4 = LeRobotDataset(REPO_ID, root=tmp_path / "first4")
    assert json.loads((tmp_path / "first4" / REPORT_FILE).read_text())["source_episode_of_episode"] == [0, 3]
    assert first4.meta.total_episodes == 2


def test_convert_franka_one_episode_per_label_and_four_views(tmp_path):
    labels = {
        "Text Description 1": ["open the drawer ", "pick up the cup", None],
        "Text Description 2": [None, " grab the cup", None],
    }
    files = write_lorel_files(tmp_path, labels, steps=3, height=8, width=10, views=4)
    root = tmp_path / "out"

    assert main(lorel_args(files, root, "--robot=franka")) == 0

    dataset = LeRobotDataset(REPO_ID, root=root)
    views = [f"observation.images.view{view}" for view in range(4)]
    assert [key for key in dataset.features if key.startswith("observation.images")] == views
    expected = [(0, "open the drawer"), (1, "pick up the cup"), (1, "grab the cup")]
    assert dataset.meta.total_episodes == len(expected)
    assert dataset.meta.robot_type == "franka"
    for episode, (source, task) in enumerate(expected):
        for step, item in enumerate(episode_items(dataset, episode)):
            assert item["task"] == task
            for view, key in enumerate(views):
                assert np.array_equal(uint8_hwc(item[key]), files.frames[source, step, :, :, 3 * view : 3 * view + 3])


def test_keep_all_labels_keeps_every_non_empty_label():
    columns = ("Text Description 1", "Text Description 2")
    labels = [("open the drawer", ""), ("", ""), ("do nothing", "wave at the camera")]

    kept_all = plan_episodes(labels, columns, keep_all=True)
    filtered = plan_episodes(labels, columns, keep_all=False)

    assert kept_all.tasks_of_episode == {
        0: ["open the drawer"],
        1: [""],
        2: ["do nothing", "wave at the camera"],
    }
    assert kept_all.dropped == {}
    assert filtered.tasks_of_episode == {0: ["open the drawer"]}
    assert filtered.dropped == {
        "Text Description 1": {"NaN/empty label": [1], "contains 'nothing'": [2]},
        "Text Description 2": {"NaN/empty label": [0, 1], "contains 'wave'": [2]},
    }


def test_convert_with_videos_stores_av1_videos_close_to_the_source(tmp_path):
    # Smooth frames, which lossy AV1 keeps close (random noise would not survive it).
    size, steps = 32, 4
    ramp = np.linspace(0, 1, size, dtype=np.float32)
    rows, cols = np.meshgrid(ramp, ramp, indexing="ij")
    frame = np.stack([rows, cols, np.full_like(rows, 0.5)], axis=-1)  # (H, W, 3)
    images = np.broadcast_to(frame, (2, steps, size, size, 3)).astype(np.float32)
    arrays = {**valid_arrays(num_episodes=2, steps=steps), "sim/ims": images}
    write_hdf5(tmp_path / HDF5, arrays)
    valid_labels(2).to_csv(tmp_path / CSV, index=False)
    root = tmp_path / "out"

    assert (
        main(
            [
                "lorel",
                f"--hdf5={tmp_path / HDF5}",
                f"--labels={tmp_path / CSV}",
                f"--repo_id={REPO_ID}",
                f"--root={root}",
                "--use_videos",
            ]
        )
        == 0
    )

    dataset = LeRobotDataset(REPO_ID, root=root, video_backend="pyav")
    assert dataset.features["observation.image"]["dtype"] == "video"
    assert list(root.glob("videos/observation.image/*/*.mp4"))
    decoded = uint8_hwc(dataset[steps + 1]["observation.image"]).astype(int)
    assert np.abs(decoded - to_uint8_image(frame)).mean() < 5  # 2.8 when measured


# Bad input: one line on stderr, exit status 2, nothing written.


def _edited(arrays: dict, key: str, index: tuple, value: float) -> dict:
    arrays[key][index] = value
    return arrays


def _renamed(arrays: dict, old: str, new: str) -> dict:
    arrays[new] = arrays.pop(old)
    return arrays


# case id -> (arrays, labels, the file and a fragment the error line must name)
MALFORMED = {
    "misnamed key": (
        _renamed(valid_arrays(), "sim/ims", "sim/images"),
        valid_labels(),
        HDF5,
        "missing key 'sim/ims'",
    ),
    "wrong rank": (
        {**valid_arrays(), "sim/actions": np.zeros((3, 4), np.float32)},
        valid_labels(),
        HDF5,
        "key 'sim/actions' has shape (3, 4); expected (N, T, 5)",
    ),
    "wrong state size": (
        {**valid_arrays(), "sim/state": np.zeros((3, 4, 14), np.float32)},
        valid_labels(),
        HDF5,
        "key 'sim/state' has shape (3, 4, 14); expected (N, T, 15)",
    ),
    "episode count differs between keys": (
        {**valid_arrays(), "sim/actions": np.zeros((2, 4, 5), np.float32)},
        valid_labels(),
        HDF5,
        "key 'sim/actions' has (episodes, steps) = (2, 4); expected (3, 4)",
    ),
    "label count": (valid_arrays(), valid_labels(2), CSV, "2 label rows for 3 episodes"),
    "duplicate episode numbers": (
        valid_arrays(),
        valid_labels().assign(**{"Episode Number": [0, 1, 1]}),
        CSV,
        "Episode Number 1 appears on lines 3 and 4",
    ),
    "episode number out of range": (
        valid_arrays(),
        valid_labels().assign(**{"Episode Number": [1, 2, 3]}),
        CSV,
        "line 4: Episode Number 3 is out of range; expected 0-based episode indices 0..2",
    ),
    "missing label column": (
        valid_arrays(),
        valid_labels().rename(columns={"Text Description": "Text"}),
        CSV,
        "missing column(s) ['Text Description']",
    ),
    "NaN action": (
        _edited(valid_arrays(), "sim/actions", (2, 1, 0), np.nan),
        valid_labels(),
        HDF5,
        "key 'sim/actions', episode 2, step 1",
    ),
    "inf state": (
        _edited(valid_arrays(), "sim/state", (1, 3, 4), np.inf),
        valid_labels(),
        HDF5,
        "key 'sim/state', episode 1, step 3",
    ),
    "image dtype": (
        {**valid_arrays(), "sim/ims": np.zeros((3, 4, 8, 8, 3), np.uint8)},
        valid_labels(),
        HDF5,
        "key 'sim/ims' has dtype uint8; expected float32 in [0, 1]",
    ),
    "image range": (
        _edited(valid_arrays(), "sim/ims", (1, 2, 3, 4, 0), 255.0),
        valid_labels(),
        HDF5,
        "key 'sim/ims', episode 1: values in [",
    ),
    "NaN image": (
        _edited(valid_arrays(), "sim/ims", (2, 0, 0, 0, 1), np.nan),
        valid_labels(),
        HDF5,
        "key 'sim/ims', episode 2: NaN; expected float32 in [0, 1]",
    ),
}


def _assert_one_line_error(capsys, fragment: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("skilldiffuser-convert: error: ")
    assert fragment in last, last
    return last


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_input_fails_with_one_line(tmp_path, capsys, case):
    arrays, labels, file_name, fragment = MALFORMED[case]
    write_hdf5(tmp_path / HDF5, arrays)
    labels.to_csv(tmp_path / CSV, index=False)
    root = tmp_path / "out"
    args = ["lorel", f"--hdf5={tmp_path / HDF5}", f"--labels={tmp_path / CSV}"]

    assert main([*args, f"--repo_id={REPO_ID}", f"--root={root}"]) == EXIT_USER_ERROR

    line = _assert_one_line_error(capsys, fragment)
    assert f"{tmp_path / file_name}" in line
    assert not root.exists() and not work_dir_of(root).exists()


@pytest.mark.parametrize(
    ("damage", "file_name", "fragment"),
    [
        ("truncated HDF5", HDF5, "not a readable HDF5 file"),
        ("empty labels file", CSV, "not a readable CSV file (No columns to parse from file)"),
    ],
)
def test_damaged_file_fails_with_one_line(tmp_path, capsys, damage, file_name, fragment):
    write_hdf5(tmp_path / HDF5, valid_arrays())
    valid_labels().to_csv(tmp_path / CSV, index=False)
    damaged = tmp_path / file_name
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2] if damage == "truncated HDF5" else b"")
    root = tmp_path / "out"
    args = ["lorel", f"--hdf5={tmp_path / HDF5}", f"--labels={tmp_path / CSV}", f"--repo_id={REPO_ID}"]

    assert main([*args, f"--root={root}"]) == EXIT_USER_ERROR

    line = _assert_one_line_error(capsys, fragment)
    assert f"{damaged}" in line
    assert not root.exists() and not work_dir_of(root).exists()


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ("--hdf5", "missing.hdf5: no such file (--hdf5)"),
        ("--labels", "missing.csv: no such file (--labels)"),
    ],
)
def test_missing_file_fails_with_one_line(tmp_path, capsys, option, fragment):
    files = write_lorel_files(tmp_path, {"Text Description": ["close drawer"]}, steps=2, height=4, width=4)
    missing = tmp_path / ("missing.hdf5" if option == "--hdf5" else "missing.csv")

    assert main([*lorel_args(files, tmp_path / "out"), f"{option}={missing}"]) == EXIT_USER_ERROR

    _assert_one_line_error(capsys, fragment)


def test_bad_option_fails_with_one_line(tmp_path, capsys):
    files = write_lorel_files(tmp_path, {"Text Description": ["close drawer"]}, steps=2, height=4, width=4)

    assert main(lorel_args(files, tmp_path / "out", "--max_episodes=0")) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "--max_episodes=0: expected a positive integer")
    assert main(lorel_args(files, tmp_path / "out", "--repo_id=no_slash")) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "--repo_id='no_slash': expected USER/NAME")
    assert main(lorel_args(files, tmp_path / "out", "--png_compress_level=10")) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "--png_compress_level=10: expected a zlib level from 0 to 9")


# Output safety.


def test_main_logs_to_the_console_and_puts_the_root_logger_back(tmp_path, capsys):
    # A handler left on the root logger writes to this test's stderr capture after pytest closed it
    # ("--- Logging error ---" in every later test of the process that logs).
    files = write_lorel_files(tmp_path, {"Text Description": LABELS}, steps=2, height=4, width=4)
    root_logger = logging.getLogger()
    handlers, level = root_logger.handlers[:], root_logger.level
    assert main(lorel_args(files, tmp_path / "out")) == 0
    assert (root_logger.handlers, root_logger.level) == (handlers, level)
    assert f"{len(KEPT)} episodes" in capsys.readouterr().err


def test_existing_root_needs_overwrite(tmp_path, capsys):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS}, steps=2, height=4, width=4)
    root = tmp_path / "out"
    assert main(lorel_args(files, root)) == 0
    before = {path: path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}

    assert main(lorel_args(files, root, "--keep_all_labels")) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "already exists; pass --overwrite to replace it")
    assert {path: path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()} == before  # untouched
    assert LeRobotDataset(REPO_ID, root=root).meta.total_episodes == len(KEPT)

    assert main(lorel_args(files, root, "--keep_all_labels", "--overwrite")) == 0
    assert LeRobotDataset(REPO_ID, root=root).meta.total_episodes == len(LABELS)

    not_a_dataset = tmp_path / "notes"
    not_a_dataset.mkdir()
    (not_a_dataset / "todo.txt").write_text("keep me")
    capsys.readouterr()  # drop lerobot's torchcodec warning (with its traceback) from the loads above
    assert main(lorel_args(files, not_a_dataset, "--overwrite")) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "is not a LeRobot dataset")
    assert (not_a_dataset / "todo.txt").read_text() == "keep me"


def _start_conversion(files: LorelFiles, root: Path, *options: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dataset_conversion.cli", *lorel_args(files, root, *options)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        # A shell starts background jobs with SIGINT ignored, and children inherit that; Python
        # then never raises KeyboardInterrupt. Give the CLI the default, as in a terminal.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _finished_parts(root: Path) -> list[Path]:
    return sorted((work_dir_of(root) / PARTS_DIR).glob("part-*"))


def _wait_for_parts(root: Path, count: int, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + 120
    while len(_finished_parts(root)) < count and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(_finished_parts(root)) >= count, f"no {count} parts finished: {process.communicate()[1]!r}"


# 60 episodes in parts of 2: seconds of work in 30 parts, so a signal always lands mid-way.
MANY_LABELS = {"Text Description": ["close drawer", "turn faucet left"] * 30}
IN_PARTS = ("--part_episodes=2", "--workers=1")


def test_killed_conversion_resumes_into_the_uninterrupted_dataset(tmp_path, capsys):
    files = write_lorel_files(tmp_path, MANY_LABELS, height=8, width=8)
    root = tmp_path / "out"
    process = _start_conversion(files, root, *IN_PARTS)
    _wait_for_parts(root, 3, process)

    process.send_signal(signal.SIGKILL)
    process.wait()

    assert not root.exists()  # nothing at --root, complete or not
    finished = len(_finished_parts(root))
    assert 3 <= finished < 30
    assert main(lorel_args(files, root, *IN_PARTS)) == 0
    assert f"{finished} of 30 parts were finished by an earlier run" in capsys.readouterr().err
    assert not work_dir_of(root).exists()
    uninterrupted = tmp_path / "uninterrupted"
    assert main(lorel_args(files, uninterrupted, *IN_PARTS)) == 0
    assert dataset_contents(root) == dataset_contents(uninterrupted)
    assert LeRobotDataset(REPO_ID, root=root).meta.total_frames == 60 * STEPS


def test_ctrl_c_keeps_the_finished_parts_and_other_options_start_over(tmp_path, capsys):
    files = write_lorel_files(tmp_path, MANY_LABELS, height=8, width=8)
    root = tmp_path / "out"
    process = _start_conversion(files, root, *IN_PARTS)
    _wait_for_parts(root, 1, process)

    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)

    assert process.returncode == EXIT_INTERRUPTED
    assert b"interrupted" in err and b"the same command resumes" in err and b"Traceback" not in err
    assert not root.exists() and _finished_parts(root)
    assert main(lorel_args(files, root, *IN_PARTS, "--max_episodes=5")) == 0
    assert "with other options" in capsys.readouterr().err
    assert LeRobotDataset(REPO_ID, root=root).meta.total_episodes == 5


def test_the_workers_fork_server_is_stopped_before_the_merge(tmp_path, monkeypatch):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS * 2}, height=8, width=8)
    servers_at_merge = []

    def merge_and_record(*args, **kwargs):
        servers_at_merge.append(_fork_servers())
        return merge_parts(*args, **kwargs)

    monkeypatch.setattr("dataset_conversion.lorel.merge_parts", merge_and_record)
    assert main(lorel_args(files, tmp_path / "out", "--part_episodes=4", "--workers=2")) == 0
    assert servers_at_merge == [[]]
    assert LeRobotDataset(REPO_ID, root=tmp_path / "out").meta.total_episodes == 2 * len(KEPT)


def _fork_servers() -> list[int]:
    """Pids of the live `multiprocessing` fork servers started by this process."""
    return [
        child.pid
        for child in psutil.Process().children()
        if child.is_running() and child.status() != psutil.STATUS_ZOMBIE and "forkserver" in " ".join(child.cmdline())
    ]


def test_shards_aggregate_into_the_single_run_dataset(tmp_path):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS * 3}, height=8, width=8)
    single = tmp_path / "single"
    assert main(lorel_args(files, single, "--part_episodes=4", "--workers=2")) == 0
    shards = [tmp_path / f"shard-{index}" for index in range(2)]
    for index, shard in enumerate(shards):  # as separate processes, as on separate machines
        options = ("--num_shards=2", f"--shard_index={index}", "--part_episodes=3", "--workers=1")
        run_command([sys.executable, "-m", "dataset_conversion.cli", *lorel_args(files, shard, *options)])
    merged = tmp_path / "merged"

    assert main(["aggregate", f"--shards={shards[0]},{shards[1]}", f"--repo_id={REPO_ID}", f"--root={merged}"]) == 0

    assert dataset_contents(merged) == dataset_contents(single)
    assert len(dataset_contents(single)["lengths"]) == 3 * len(KEPT)
    report = json.loads((merged / REPORT_FILE).read_text())
    assert [shard["shard_source_episodes"] for shard in report["shard_reports"]] == [[0, 10], [10, 21]]
    single_report = json.loads((single / REPORT_FILE).read_text())
    sources = [episode for shard in report["shard_reports"] for episode in shard["source_episode_of_episode"]]
    assert sources == single_report["source_episode_of_episode"]


def test_lerobot_dataset_viz_saves_a_recording_of_a_lorel_episode(tmp_path):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS}, height=8, width=8)
    root = tmp_path / "out"
    assert main(lorel_args(files, root)) == 0
    recording = saved_rerun_recording(REPO_ID, root, episode=2, output_dir=tmp_path / "viz")
    assert {"/observation.image", "/action", "/state"} <= set(recording["entities"])
    assert any("frame_index" in timeline for timeline in recording["timelines"])


def test_a_lost_frame_fails_loudly(tmp_path, monkeypatch):
    files = write_lorel_files(tmp_path, {"Text Description": LABELS}, height=8, width=8)
    add_episode = EpisodeWriter.add_episode
    monkeypatch.setattr(
        EpisodeWriter,
        "add_episode",
        lambda self, frames, task: add_episode(self, {k: v[:-1] for k, v in frames.items()}, task),
    )
    root = tmp_path / "out"
    with pytest.raises(FrameCountError, match=f"episode 0 has {STEPS - 1}, expected {STEPS}"):
        main(lorel_args(files, root, "--workers=1"))
    assert not root.exists()


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        (("--num_shards=2", "--shard_index=2"), "--shard_index=2: expected 0 to --num_shards - 1 = 1"),
        (("--num_shards=2", "--push_to_hub"), "push the merged dataset instead"),
        (("--workers=0",), "--workers=0: expected a positive integer"),
        (("--part_episodes=0",), "--part_episodes=0: expected a positive integer"),
    ],
)
def test_bad_parallel_options_fail_with_one_line(tmp_path, capsys, options, fragment):
    files = write_lorel_files(tmp_path, {"Text Description": ["close drawer"]}, steps=2, height=4, width=4)
    assert main(lorel_args(files, tmp_path / "out", *options)) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, fragment)


def test_aggregate_refuses_a_shard_that_is_not_a_dataset(tmp_path, capsys):
    (tmp_path / "notes").mkdir()
    args = ["aggregate", f"--shards={tmp_path / 'notes'}", f"--repo_id={REPO_ID}", f"--root={tmp_path / 'out'}"]
    assert main(args) == EXIT_USER_ERROR
    _assert_one_line_error(capsys, "is not a LeRobot dataset (no meta/info.json)")
    assert not (tmp_path / "out").exists()


# Hub.


def test_push_to_hub_uploads_the_dataset_with_its_card(tmp_path, monkeypatch):
    import huggingface_hub
    from huggingface_hub import DatasetCard

    calls: dict[str, list] = {"upload_folder": [], "card": []}
    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", lambda self, **kwargs: None)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", lambda self, **kw: calls["upload_folder"].append(kw))
    monkeypatch.setattr(huggingface_hub.HfApi, "delete_tag", lambda self, *args, **kwargs: None)
    monkeypatch.setattr(huggingface_hub.HfApi, "create_tag", lambda self, *args, **kwargs: None)
    monkeypatch.setattr(DatasetCard, "push_to_hub", lambda card, **kwargs: calls["card"].append(str(card)))
    files = write_lorel_files(tmp_path, {"Text Description": LABELS}, steps=2, height=4, width=4)
    root = tmp_path / "out"

    assert main(lorel_args(files, root, "--push_to_hub")) == 0

    (upload,) = calls["upload_folder"]
    assert upload["repo_id"] == REPO_ID and Path(upload["folder_path"]) == root
    (card,) = calls["card"]
    assert "The LOReL sawyer dataset" in card
    assert "`data.hdf5` (7 episodes of 2 steps, 7 read) and `labels.csv`" in card
    assert "rint(x * 255) in float32, rounding half to even" in card
    assert "1 / (frame_skip 5 x timestep 0.0025 s) = 80" in card
    assert "3 of 7 source episodes kept" in card
    assert "1 contains 'nothing', 2 NaN/empty label, 1 contains 'wave'" in card
    assert "license: other" in card


# Command line.


def test_help_lists_subcommands_and_options(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "lorel" in out and "mt10" in out and "aggregate" in out

    with pytest.raises(SystemExit) as exit_info:
        main(["lorel", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for option in (
        "--hdf5",
        "--labels",
        "--repo_id",
        "--root",
        "--robot",
        "--keep_all_labels",
        "--push_to_hub",
        "--workers",
        "--part_episodes",
        "--num_shards",
        "--shard_index",
        "--png_compress_level",
    ):
        assert option in out
    assert "Keep the episodes labelled NaN/empty" in out
    assert "'dest':" not in out  # argparse prints an option's raw dict when its help text breaks "%" formatting

    with pytest.raises(SystemExit) as exit_info:
        main(["mt10", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--png_compress_level" in out and "'dest':" not in out

    with pytest.raises(SystemExit) as exit_info:
        main(["aggregate", "--help"])
    assert exit_info.value.code == 0
    assert "Comma-separated roots of the shards' datasets" in capsys.readouterr().out


def test_unknown_subcommand_fails_with_one_line(capsys):
    assert main(["lorel-convert"]) == EXIT_USER_ERROR
    expected = "expected one of: lorel, mt10, aggregate, lorel-collect"
    _assert_one_line_error(capsys, f"unknown subcommand 'lorel-convert'; {expected}")


def test_converted_lorel_dataset_trains_under_lerobot_train(tmp_path, text_encoder):
    files = write_lorel_files(tmp_path, {"Text Description": list(LABELS)})
    root = tmp_path / "lorel"
    assert main(lorel_args(files, root)) == 0
    output_dir = tmp_path / "train"
    run_command(
        [
            LEROBOT_TRAIN,
            "--policy.type=skilldiffuser",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            *lerobot_train_args(root, output_dir, steps=2, repo_id=REPO_ID),
            *tiny_policy_cli_args(text_encoder),
        ]
    )
    config = json.loads((output_dir / "checkpoints" / "000002" / "pretrained_model" / "config.json").read_text())
    assert config["input_features"]["observation.image"]["shape"] == [3, HEIGHT, WIDTH]
    assert config["input_features"]["observation.state"]["shape"] == [15]
    assert config["output_features"]["action"]["shape"] == [5]
