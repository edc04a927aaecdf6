"""Benchmark `skilldiffuser-convert`: LOReL frames/s and peak RSS against file size, MT10 episodes/min.

For each LOReL size it writes a synthetic LOReL-format data.hdf5 + labels.csv (64x64 float32
frames, 20 steps, like the real file), converts it in a fresh subprocess and reads that process's
peak RSS from `os.wait4`. Then it collects MT10 demos. It prints one markdown table per part.

Examples:

```shell
python benchmarks/bench_conversion.py --lorel_episodes=200,1000 --mt10_episodes_per_task=3
python benchmarks/bench_conversion.py --lorel_episodes=5000 --mt10_episodes_per_task=0 --work_dir=/scratch/bench
```
"""

import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import h5py
import numpy as np
import pandas as pd

KIB = 1024
MIB = KIB * KIB
LOREL_WROTE = re.compile(r"Wrote (\d+) episodes, (\d+) frames, .* \((\d+) frames/s\)")
MT10_WROTE = re.compile(r"Wrote (\d+) episodes, (\d+) frames, .* \(([\d.]+) episodes/min\)")
MT10_TASK_LINE = re.compile(r"^\s+(\S+-v3)\s+([\d.]+)% \((\d+)/(\d+)\)", re.MULTILINE)
LABEL = "close drawer and turn faucet left "
ACTION_DIM, STATE_DIM = 5, 15


@dataclass
class BenchConfig:
    # Scratch directory for the generated files and the converted datasets.
    work_dir: Path = Path("outputs/bench_conversion")
    # Comma-separated LOReL file sizes, in episodes (0 skips the LOReL part).
    lorel_episodes: str = "200,1000"
    # Steps per LOReL episode.
    steps: int = 20
    # Height and width of the LOReL frames.
    lorel_image_size: int = 64
    # --chunk_episodes of the converter.
    chunk_episodes: int = 32
    # MT10 tasks to collect ("all" or a comma-separated list).
    mt10_tasks: str = "all"
    # Episodes per MT10 task (0 skips the MT10 part).
    mt10_episodes_per_task: int = 3
    # --image_size of the MT10 collector.
    mt10_image_size: int = 128
    # --workers of the MT10 collector.
    workers: int = 2
    # Keep the generated files and datasets instead of deleting them.
    keep: bool = False


@dataclass
class Run:
    stderr: str
    wall_s: float
    peak_rss_mib: float


def write_synthetic_lorel(directory: Path, num_episodes: int, steps: int, size: int) -> Path:
    """A LOReL-format file, written one episode at a time so that this process stays small."""
    rng = np.random.default_rng(0)
    hdf5 = directory / "data.hdf5"
    ramp = np.linspace(0, 1, size, dtype=np.float32)
    background = np.stack(np.broadcast_arrays(ramp[:, None], ramp[None, :], 0.5 * ramp[:, None]), axis=-1)
    with h5py.File(hdf5, "w") as file:
        images = file.create_dataset(
            "sim/ims", (num_episodes, steps, size, size, 3), np.float32, chunks=(1, steps, size, size, 3)
        )
        actions = file.create_dataset("sim/actions", (num_episodes, steps, ACTION_DIM), np.float32)
        states = file.create_dataset("sim/state", (num_episodes, steps, STATE_DIM), np.float32)
        for episode in range(num_episodes):
            # A rendered-looking frame: a smooth background and a square that moves each step.
            frames = np.repeat(background[None], steps, axis=0)  # (T, H, W, 3)
            corner = rng.integers(0, size // 2, size=2)
            for step in range(steps):
                row, col = (corner + step) % (size // 2)
                frames[step, row : row + size // 4, col : col + size // 4] = rng.uniform(0, 1, size=3)
            images[episode] = np.rint(frames * 255) / np.float32(255)
            actions[episode] = rng.uniform(-1, 1, size=(steps, ACTION_DIM))
            states[episode] = rng.normal(size=(steps, STATE_DIM))
    pd.DataFrame({"Episode Number": range(num_episodes), "Text Description": LABEL}).to_csv(
        directory / "labels.csv", index=False
    )
    return hdf5


def run_cli(args: list[str]) -> Run:
    """Run skilldiffuser-convert in a subprocess; its own peak RSS comes from wait4."""
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-m", "dataset_conversion.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    stderr = process.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(process.pid, 0)
    wall_s = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"skilldiffuser-convert {' '.join(args)} failed:\n{stderr[-2000:]}")
    return Run(stderr=stderr, wall_s=wall_s, peak_rss_mib=usage.ru_maxrss * KIB / MIB)  # ru_maxrss is in KiB


def bench_lorel(cfg: BenchConfig, num_episodes: int) -> str:
    directory = cfg.work_dir / f"lorel_{num_episodes}"
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    hdf5 = write_synthetic_lorel(directory, num_episodes, cfg.steps, cfg.lorel_image_size)
    run = run_cli(
        [
            "lorel",
            f"--hdf5={hdf5}",
            f"--labels={directory / 'labels.csv'}",
            "--repo_id=bench/lorel",
            f"--root={directory / 'dataset'}",
            f"--chunk_episodes={cfg.chunk_episodes}",
        ]
    )
    _, frames, frames_per_s = LOREL_WROTE.search(run.stderr).groups()
    file_mib = hdf5.stat().st_size / MIB
    return f"| {num_episodes} | {frames} | {file_mib:.0f} | {frames_per_s} | {run.wall_s:.0f} | {run.peak_rss_mib:.0f} |"


def bench_mt10(cfg: BenchConfig) -> list[str]:
    root = cfg.work_dir / "mt10"
    shutil.rmtree(root, ignore_errors=True)
    run = run_cli(
        [
            "mt10",
            "--repo_id=bench/mt10",
            f"--root={root}",
            f"--tasks={cfg.mt10_tasks}",
            f"--episodes_per_task={cfg.mt10_episodes_per_task}",
            f"--image_size={cfg.mt10_image_size}",
            f"--workers={cfg.workers}",
        ]
    )
    episodes, frames, per_min = MT10_WROTE.search(run.stderr).groups()
    summary = (
        f"| {episodes} | {frames} | {cfg.mt10_image_size} | {cfg.workers} | {per_min} | {run.wall_s:.0f} |"
    )
    rates = [
        f"| {task} | {rate}% ({successes}/{attempts}) |"
        for task, rate, successes, attempts in MT10_TASK_LINE.findall(run.stderr)
    ]
    return [summary, "", "| task | scripted-expert success rate |", "|---|---|", *rates]


def main(cfg: BenchConfig) -> None:
    cfg.work_dir.mkdir(parents=True, exist_ok=True)
    sizes = [int(size) for size in cfg.lorel_episodes.split(",") if int(size) > 0]
    if sizes:
        print("| episodes | frames | HDF5 MiB | frames/s (writing) | wall s (end to end) | peak RSS MiB |")
        print("|---|---|---|---|---|---|")
        for num_episodes in sizes:
            print(bench_lorel(cfg, num_episodes), flush=True)
    if cfg.mt10_episodes_per_task > 0:
        print()
        print("| MT10 episodes | frames | image size | workers | episodes/min | wall s |")
        print("|---|---|---|---|---|---|")
        print("\n".join(bench_mt10(cfg)), flush=True)
    if not cfg.keep:
        shutil.rmtree(cfg.work_dir)


if __name__ == "__main__":
    main(draccus.parse(config_class=BenchConfig))
