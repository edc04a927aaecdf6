"""Benchmark `skilldiffuser-convert`: LOReL frames/s and peak memory per worker count, kill-and-resume, MT10.

LOReL frames are camera frames: `skilldiffuser-convert lorel-collect` renders `--source_episodes`
episodes in the rebuilt Sawyer env (shadows and multisampling on, as the LOReL release), which
are then tiled into a LOReL-format file of `--lorel_episodes` episodes (PNG encoding costs the same
for a repeated frame; random noise would not compress like a render). Each conversion runs as its
own `skilldiffuser-convert` process with its default options except `--workers`; memory is the
peak, over the run, of the summed proportional set size (PSS) of that process and its workers,
sampled every second. The resume row kills (SIGKILL) a 2-worker conversion once 60% of its parts are finished
and times the rerun of the same command. The MT10 row collects scripted-expert demos.

Examples:

```shell
python benchmarks/bench_conversion.py                                  # the README's table
python benchmarks/bench_conversion.py --lorel_episodes=500,2000 --mt10_episodes_per_task=2
```
"""

import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import h5py
import pandas as pd
import psutil

from dataset_conversion.configs import LorelConvertConfig
from dataset_conversion.parts import PARTS_DIR, part_ranges, work_dir_of
from lerobot_skilldiffuser.envs.lorel.data_format import (
    ACTIONS_KEY,
    EPISODE_COLUMN,
    HDF5_FILE,
    IMAGES_KEY,
    LABEL_COLUMNS,
    LABELS_FILE,
    STATES_KEY,
)

MIB = 1024 * 1024
# Reading a process's PSS walks its page tables: 15-40 ms per process here, so sampling the converter
# and its 2 workers 5 times a second took about a fifth of a core from the run being measured.
SAMPLE_EVERY_S = 1.0
RESUME_KILL_FRACTION = 0.6
MEMORY_COLUMN = "peak memory MiB (PSS, all processes)"
LOREL_WROTE = re.compile(r"Wrote (\d+) episodes, (\d+) frames, .* in ([\d.]+) s \((\d+) frames/s\)")
MERGED = re.compile(r"Merged (\d+) datasets in ([\d.]+) s")
MT10_WROTE = re.compile(r"Wrote (\d+) episodes, (\d+) frames, .* \(([\d.]+) episodes/min\)")
(LABEL_COLUMN,) = LABEL_COLUMNS["sawyer"]
DEFAULT_PART_EPISODES = next(f.default for f in dataclasses.fields(LorelConvertConfig) if f.name == "part_episodes")


@dataclass
class BenchConfig:
    # Scratch directory for the generated files and the converted datasets.
    work_dir: Path = Path("outputs/bench_conversion")
    # Episodes rendered by lorel-collect, the frames every LOReL file is tiled from.
    source_episodes: int = 20
    # Comma-separated LOReL file sizes, in episodes of 20 frames (0 skips the LOReL part).
    lorel_episodes: str = "1000,4000"
    # Comma-separated worker counts, each run on every LOReL size.
    workers: str = "1,2"
    # Also time a conversion of the largest file killed at 60 percent of the way and resumed.
    resume: bool = True
    # Episodes per MT10 task (0 skips the MT10 part).
    mt10_episodes_per_task: int = 5
    # --image_size of the MT10 collector.
    mt10_image_size: int = 128
    # --workers of the MT10 collector.
    mt10_workers: int = 2
    # Keep the generated files and datasets instead of deleting them.
    keep: bool = False


@dataclass
class Run:
    stderr: str
    wall_s: float
    peak_pss_mib: float


def render_source(directory: Path, episodes: int) -> Path:
    """`episodes` LOReL-format episodes rendered in the rebuilt env."""
    if not (directory / HDF5_FILE).is_file():
        shutil.rmtree(directory, ignore_errors=True)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "dataset_conversion.cli",
                "lorel-collect",
                f"--episodes={episodes}",
                f"--out={directory}",
                "--workers=2",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    return directory


def tile_lorel(source: Path, directory: Path, num_episodes: int) -> tuple[Path, Path]:
    """A LOReL file of `num_episodes` episodes cycling through the source's, with their labels."""
    hdf5, labels = directory / HDF5_FILE, directory / LABELS_FILE
    directory.mkdir(parents=True, exist_ok=True)
    source_labels = pd.read_csv(source / LABELS_FILE)[LABEL_COLUMN].fillna("").tolist()
    with h5py.File(source / HDF5_FILE) as original, h5py.File(hdf5, "w") as tiled:
        for key in (IMAGES_KEY, ACTIONS_KEY, STATES_KEY):
            values = original[key][:]  # (S, T, ...)
            target = tiled.create_dataset(
                key, (num_episodes, *values.shape[1:]), values.dtype, chunks=(1, *values.shape[1:])
            )
            for first in range(0, num_episodes, len(values)):
                count = min(len(values), num_episodes - first)
                target[first : first + count] = values[:count]
    pd.DataFrame(
        {
            EPISODE_COLUMN: range(num_episodes),
            LABEL_COLUMN: [source_labels[e % len(source_labels)] for e in range(num_episodes)],
        }
    ).to_csv(labels, index=False)
    return hdf5, labels


def start_cli(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dataset_conversion.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def tree_pss(process: psutil.Process) -> int:
    """Proportional set size of `process` and its descendants (the workers), in bytes.

    PSS, not RSS: every worker maps the same torch and lerobot libraries, and a summed RSS would
    count those shared pages once per process.
    """
    total = 0
    for member in [process, *process.children(recursive=True)]:
        try:
            total += member.memory_full_info().pss
        except psutil.NoSuchProcess:  # a worker that exited between the listing and the read
            pass
    return total


def run_cli(args: list[str], stop_when=None) -> Run:
    """Run skilldiffuser-convert, sampling its process tree's memory; `stop_when()` true kills it."""
    start = time.perf_counter()
    process = start_cli(args)
    watched = psutil.Process(process.pid)
    peak = 0
    while process.poll() is None:
        try:
            peak = max(peak, tree_pss(watched))
        except psutil.NoSuchProcess:
            break
        if stop_when is not None and stop_when():
            _kill_tree(watched)
            break
        time.sleep(SAMPLE_EVERY_S)
    stderr = process.communicate()[1]
    wall_s = time.perf_counter() - start
    if stop_when is None and process.returncode != 0:
        raise RuntimeError(f"skilldiffuser-convert {' '.join(args)} failed:\n{stderr[-2000:]}")
    return Run(stderr=stderr, wall_s=wall_s, peak_pss_mib=peak / MIB)


def _kill_tree(process: psutil.Process) -> None:
    """kill -9 the converter and its workers, as an out-of-memory kill or a lost machine would."""
    for member in [*process.children(recursive=True), process]:
        try:
            member.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass


def lorel_args(hdf5: Path, labels: Path, root: Path, workers: int) -> list[str]:
    return [
        "lorel",
        f"--hdf5={hdf5}",
        f"--labels={labels}",
        "--repo_id=bench/lorel",
        f"--root={root}",
        f"--workers={workers}",
    ]


def lorel_row(run: Run, num_episodes: int, workers: int, label: str) -> str:
    _, frames, convert_s, frames_per_s = LOREL_WROTE.search(run.stderr).groups()
    merge_s = MERGED.search(run.stderr).group(2)
    return (
        f"| {label} | {num_episodes} | {frames} | {workers} | {frames_per_s} | {run.wall_s:.0f} | {merge_s} "
        f"| {run.peak_pss_mib:.0f} |"
    )


def bench_lorel(cfg: BenchConfig, source: Path) -> list[str]:
    rows = []
    sizes = [int(size) for size in cfg.lorel_episodes.split(",") if int(size) > 0]
    worker_counts = [int(workers) for workers in cfg.workers.split(",")]
    full_wall: dict[tuple[int, int], float] = {}
    for num_episodes in sizes:
        hdf5, labels = tile_lorel(source, cfg.work_dir / f"lorel_{num_episodes}", num_episodes)
        for workers in worker_counts:
            root = cfg.work_dir / f"lorel_{num_episodes}" / f"dataset_w{workers}"
            shutil.rmtree(root, ignore_errors=True)
            run = run_cli(lorel_args(hdf5, labels, root, workers))
            full_wall[num_episodes, workers] = run.wall_s
            rows.append(lorel_row(run, num_episodes, workers, "full run"))
            print(rows[-1], flush=True)
            shutil.rmtree(root)
    if cfg.resume:
        num_episodes, workers = sizes[-1], max(worker_counts)
        hdf5, labels = tile_lorel(source, cfg.work_dir / f"lorel_{num_episodes}", num_episodes)
        root = cfg.work_dir / f"lorel_{num_episodes}" / "dataset_resumed"
        shutil.rmtree(root, ignore_errors=True)
        parts_dir = work_dir_of(root) / PARTS_DIR
        num_parts = len(part_ranges(0, num_episodes, DEFAULT_PART_EPISODES))
        killed = run_cli(
            lorel_args(hdf5, labels, root, workers),
            stop_when=lambda: len(list(parts_dir.glob("part-*"))) >= RESUME_KILL_FRACTION * num_parts,
        )
        resumed = run_cli(lorel_args(hdf5, labels, root, workers))
        ratio = resumed.wall_s / full_wall[num_episodes, workers]
        rows.append(lorel_row(resumed, num_episodes, workers, f"resumed after kill -9 at {killed.wall_s:.0f} s"))
        rows.append(f"\nResumed run / full run (same size and workers): {ratio:.2f}x")
        print("\n".join(rows[-2:]), flush=True)
        shutil.rmtree(root)
    return rows


def bench_mt10(cfg: BenchConfig) -> str:
    root = cfg.work_dir / "mt10"
    shutil.rmtree(root, ignore_errors=True)
    run = run_cli(
        [
            "mt10",
            "--repo_id=bench/mt10",
            f"--root={root}",
            f"--episodes_per_task={cfg.mt10_episodes_per_task}",
            f"--image_size={cfg.mt10_image_size}",
            f"--workers={cfg.mt10_workers}",
        ]
    )
    episodes, frames, per_min = MT10_WROTE.search(run.stderr).groups()
    return (
        f"| {episodes} | {frames} | {cfg.mt10_image_size} | {cfg.mt10_workers} | {per_min} | {run.wall_s:.0f} "
        f"| {run.peak_pss_mib:.0f} |"
    )


def main(cfg: BenchConfig) -> None:
    cfg.work_dir.mkdir(parents=True, exist_ok=True)
    if cfg.lorel_episodes.strip("0,"):
        source = render_source(cfg.work_dir / "source", cfg.source_episodes)
        print(f"LOReL: {cfg.source_episodes} rendered episodes tiled; {os.cpu_count()} CPUs\n")
        print(f"| run | episodes | frames | workers | frames/s | wall s | merge s | {MEMORY_COLUMN} |")
        print("|---|---|---|---|---|---|---|---|")
        bench_lorel(cfg, source)
    if cfg.mt10_episodes_per_task > 0:
        print()
        print(f"| MT10 episodes | frames | image size | workers | episodes/min | wall s | {MEMORY_COLUMN} |")
        print("|---|---|---|---|---|---|---|")
        print(bench_mt10(cfg), flush=True)
    if not cfg.keep:
        shutil.rmtree(cfg.work_dir)


if __name__ == "__main__":
    main(draccus.parse(config_class=BenchConfig))
