"""The whole pipeline on a small built-in default, offline, on a CPU: collect, train, evaluate, report.

    skilldiffuser-quickstart                          # sized for about 15 minutes on 2 CPU cores
    skilldiffuser-quickstart --output_dir=outputs/qs --train_steps=3000 --overwrite=true

It runs the real console scripts, one after the other, and prints each command:
1. `skilldiffuser-convert mt10`: scripted-expert demos of a few MT10 tasks;
2. `lerobot-train --config_path=configs/mt10_cpu.json`: the CPU-sized SkillDiffuser of the learning
   benchmark (32x32 frames, the offline-packaged all-MiniLM-L6-v2 text encoder);
3. `lerobot-eval --env.type=mt10`: rollouts with the paper's instructions and the checkpoint's own
   inference settings;
4. `skilldiffuser-eval-summary`: the per-task success table and bar chart.
"""

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
from lerobot.utils.constants import CHECKPOINTS_DIR, LAST_CHECKPOINT_LINK, PRETRAINED_MODEL_DIR

from .eval_summary import CHART_NAME, TABLE_NAME

LOG_TAIL_LINES = 40
QUICKSTART_TRAIN_STEPS = 1600
DEFAULT_POLICY_CONFIG = Path("configs/mt10_cpu.json")


@dataclass
class QuickstartConfig:
    # Where the dataset, the training run and the evaluation go.
    output_dir: Path = Path("outputs/quickstart")
    # Replace an earlier quickstart at --output_dir.
    overwrite: bool = False
    # MT10 tasks to collect, train on and evaluate (comma list).
    tasks: str = "reach-v3,drawer-open-v3,button-press-topdown-v3"
    # Scripted-expert episodes collected per task.
    episodes_per_task: int = 30
    # Steps after which an expert rollout, and an evaluation episode, is cut.
    episode_steps: int = 200
    # Parallel collection workers.
    workers: int = 2
    # The lerobot-train config (relative paths are taken from the current directory: run it from
    # the repository root, as `make quickstart` does).
    policy_config: Path = DEFAULT_POLICY_CONFIG
    # Training steps (None: the config's, 3000 in configs/mt10_cpu.json). 1600 keeps the whole run
    # within 15 minutes on 2 CPU cores with the config's goal estimator (2026-12-24: 1600 steps took
    # 638 s and the run 13 min; 2000 steps 853 s and 16 min 40 s).
    train_steps: int | None = QUICKSTART_TRAIN_STEPS
    # Batch size (default: the config's).
    batch_size: int | None = None
    # Evaluation episodes per task.
    eval_episodes: int = 5
    # Frozen text encoder, hub id or directory (default: the config's).
    text_encoder: str | None = None
    # Torch threads per process (OMP_NUM_THREADS). One thread per core, torch's default,
    # oversubscribes a small or busy CPU: on 2 busy cores a training step took 9 s with it and 0.5 s
    # with one thread.
    threads: int = 1


def commands(cfg: QuickstartConfig) -> list[tuple[str, list[str]]]:
    """The four stages, as (name, argv) of the console scripts they run."""
    bin_dir = Path(sys.executable).parent
    dataset, train, evaluation = cfg.output_dir / "dataset", cfg.output_dir / "train", cfg.output_dir / "eval"
    checkpoint = last_checkpoint(train)
    image_size = json.loads(cfg.policy_config.read_text())["policy"]["image_size"]
    train_overrides = [
        *([f"--steps={cfg.train_steps}", f"--save_freq={cfg.train_steps}"] if cfg.train_steps else []),
        *([f"--batch_size={cfg.batch_size}"] if cfg.batch_size else []),
        *([f"--policy.text_encoder_name={cfg.text_encoder}"] if cfg.text_encoder else []),
    ]
    return [
        (
            "collect",
            [
                str(bin_dir / "skilldiffuser-convert"), "mt10",
                "--repo_id=local/mt10_quickstart", f"--root={dataset}", f"--tasks={cfg.tasks}",
                f"--episodes_per_task={cfg.episodes_per_task}", f"--image_size={image_size}",
                f"--max_episode_steps={cfg.episode_steps}", f"--workers={cfg.workers}",
            ],
        ),
        (
            "train",
            [
                str(bin_dir / "lerobot-train"), f"--config_path={cfg.policy_config}",
                "--dataset.repo_id=local/mt10_quickstart", f"--dataset.root={dataset}",
                f"--output_dir={train}", "--policy.device=cpu", *train_overrides,
            ],
        ),
        (
            "evaluate",
            [
                str(bin_dir / "lerobot-eval"), f"--policy.path={checkpoint}",
                "--env.type=mt10", f"--env.task={cfg.tasks}", f"--env.image_size={image_size}",
                f"--env.episode_length={cfg.episode_steps}", f"--eval.n_episodes={cfg.eval_episodes}",
                "--eval.batch_size=1", f"--output_dir={evaluation}", "--policy.device=cpu",
            ],
        ),
        (
            "report",
            [str(bin_dir / "skilldiffuser-eval-summary"), f"--eval_info={evaluation / 'eval_info.json'}"],
        ),
    ]


def last_checkpoint(train_output_dir: Path) -> Path:
    """Where lerobot-train saves the last checkpoint's policy under its `--output_dir`."""
    return train_output_dir / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK / PRETRAINED_MODEL_DIR


def run_stage(name: str, argv: list[str], log_path: Path, threads: int) -> None:
    print(f"\n[{name}] OMP_NUM_THREADS={threads} {shlex.join(argv)}", flush=True)
    start = time.perf_counter()
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    with open(log_path, "w") as log:
        returncode = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    if returncode != 0:
        tail = log_path.read_text().splitlines()[-LOG_TAIL_LINES:]
        print("\n".join(tail), file=sys.stderr)
        sys.exit(f"skilldiffuser-quickstart: stage '{name}' failed (exit {returncode}); full log: {log_path}")
    print(f"[{name}] done in {time.perf_counter() - start:.0f} s (log: {log_path})", flush=True)


@draccus.wrap()
def quickstart(cfg: QuickstartConfig) -> None:
    if not cfg.policy_config.is_file():
        sys.exit(
            f"skilldiffuser-quickstart: no training config at {cfg.policy_config}; run it from the repository "
            "root or pass --policy_config=PATH/TO/mt10_cpu.json"
        )
    if cfg.output_dir.exists():
        if not cfg.overwrite:
            sys.exit(f"skilldiffuser-quickstart: {cfg.output_dir} exists; pass --overwrite=true to replace it")
        shutil.rmtree(cfg.output_dir)
    logs = cfg.output_dir / "logs"
    logs.mkdir(parents=True)
    for name, argv in commands(cfg):
        run_stage(name, argv, logs / f"{name}.log", cfg.threads)
    print((logs / "report.log").read_text(), end="")
    evaluation = cfg.output_dir / "eval"
    print("\nQuickstart finished:")
    print(f"  dataset:     {cfg.output_dir / 'dataset'}")
    print(f"  checkpoint:  {last_checkpoint(cfg.output_dir / 'train')}")
    print(f"  eval info:   {evaluation / 'eval_info.json'}")
    print(f"  table:       {evaluation / TABLE_NAME}")
    print(f"  chart:       {evaluation / CHART_NAME}")
    print(f"  videos:      {evaluation / 'videos'}")


def main() -> None:
    quickstart()


if __name__ == "__main__":
    main()
