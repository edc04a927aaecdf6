"""The learning benchmark: does SkillDiffuser learn MT10, and does it match lerobot's diffusion policy?

    python benchmarks/bench_learning.py                          # iteration: 3 tasks, about 41 minutes on 2 CPU cores
    python benchmarks/bench_learning.py --size=headline --seeds=[0,1]   # the ten MT10 tasks (hours)
    python benchmarks/bench_learning.py --device=cuda --paper_size=true # on a GPU, paper-size SkillDiffuser

Everything goes through the real console scripts, in this order, each timed:
1. `skilldiffuser-convert mt10`: scripted-expert demos of the benchmark's tasks (the training set: 60
   episodes per task at the iteration size, 30 at the headline size, `DEFAULT_EPISODES_PER_TASK`)
   and a few more episodes from another seed (held out, for the offline plan quality). The data record
   the goal, SkillDiffuser's training target (configs/mt10_cpu.json estimates it from the first frame);
   unless both policies observe it (`--goal_state`), `lerobot-edit-dataset` copies both sets without it
   for lerobot's diffusion policy, which reads every feature;
2. `lerobot-train --config_path=configs/mt10_cpu.json` (SkillDiffuser) and
   `--config_path=configs/mt10_cpu_diffusion.json` (lerobot's diffusion policy, CPU-sized), on the
   same data, with the same steps and batch size (`DEFAULT_STEPS` of the size, not the configs' 3000),
   once per seed;
3. `lerobot-eval --env.type=mt10` on each last checkpoint, the same episode seeds for every policy;
   stages 2 and 3 of different policies and seeds run side by side (`--jobs`, 2 by default);
4. for SkillDiffuser, `skilldiffuser-skills` (codes used, skill-instruction purity, the pictures) and
   the offline plan quality on the held-out episodes (`lerobot_skilldiffuser.diagnostics`);
5. the time per action of `select_action` at batch 1 on `--threads` threads, amortized over the
   replanning cycle, with the pre- and post-processors.

It prints one table (success per task, mean and spread over seeds; training wall time; ms per
action; plan quality; skill-task mutual information) and writes it with every number to
`--output_dir/report.md` and `report.json`. Finished stages are reused when the script is run again
on the same `--output_dir` (delete a stage's folder to redo it).
"""

import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_skilldiffuser.envs.mt10_tasks import default_supersampling, parse_tasks

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ITERATION_TASKS = "reach-v3,drawer-open-v3,button-press-topdown-v3"
HEADLINE_TASKS = "mt10"
# Training steps of every policy at each size, instead of the configs' 3000. The iteration size's steps
# fit its 45 minutes on 2 cores (lerobot diffusion's training is the longest stage: README, "Learning: the CPU
# benchmark"). Ten tasks' data in 3000 steps gave SkillDiffuser 38.5 +- 6.4% over 2 seeds, 6000 steps
# 53.0 +- 0.7% (README).
DEFAULT_STEPS = {"iteration": 2000, "headline": 6000}
# Scripted-expert training episodes per task of each size. The iteration size collects 60: reach's goal
# is estimated from the first frame by an encoder that learns from one goal per reach episode, and 30
# goals place new ones to 6-7 cm, where reach succeeds within 5 cm: 79.2 +- 2.2% over 4 seeds with 30,
# 85.0 +- 3.3% over 3 with 60 (README). The headline size keeps the 30 its numbers were measured with.
DEFAULT_EPISODES_PER_TASK = {"iteration": 60, "headline": 30}
# Of the stages of the policies in `--low_priority` (10: the scheduler gives them about a tenth of
# what a stage at 0 gets when both want a core).
LOW_PRIORITY_NICENESS = 10
POLICY_CONFIGS = {
    "skilldiffuser": REPO_ROOT / "configs" / "mt10_cpu.json",
    "diffusion": REPO_ROOT / "configs" / "mt10_cpu_diffusion.json",
}
# The GPU run of the issue: SkillDiffuser at the paper's sizes (configs/mt10.json's model) on the
# same data; lerobot's diffusion at its own defaults.
PAPER_SIZE_CONFIGS = {
    "skilldiffuser": REPO_ROOT / "configs" / "mt10.json",
}
HELD_OUT_SEED_OFFSET = 1  # the held-out episodes come from --collect_seed + 1
FRAMES_ONLY_SUFFIX = "_frames_only"  # the datasets' copies without the goal, for lerobot's diffusion policy
# SkillDiffuser's flags for --goal_state: embed the observed goal instead of its estimate.
OBSERVED_GOAL_FLAGS = (
    "--policy.use_env_state=true", "--policy.estimate_env_state=false", "--policy.env_state_estimator_replay=0",
)
EVAL_SEED = 100_000  # lerobot-eval's episode seeds, the same for every policy and training seed
LOG_TAIL_LINES = 30


@dataclass
class LearningBenchmarkConfig:
    # "iteration" (reach, drawer-open, button-press-topdown) or "headline" (the ten MT10 tasks).
    size: str = "iteration"
    # Comma list of MT10 tasks instead of the size's tasks.
    tasks: str | None = None
    # Training seeds; every policy is trained once per seed.
    seeds: list[int] = field(default_factory=lambda: [0])
    policies: list[str] = field(default_factory=lambda: ["skilldiffuser", "diffusion"])
    output_dir: Path = Path("outputs/bench_learning")
    # Scripted-expert episodes per task in the training set (None: DEFAULT_EPISODES_PER_TASK of the
    # size), and in the held-out set.
    episodes_per_task: int | None = None
    held_out_episodes_per_task: int = 5
    collect_seed: int = 123
    # `skilldiffuser-convert mt10 --action_noise` of the training set (DART: noise on the executed
    # actions, the expert's own recorded); the held-out set stays noiseless, so plan qualities compare.
    action_noise: float = 0.0
    # Give both policies the task's goal position: the envs observe it (`--env.goal_state=true`),
    # SkillDiffuser embeds it instead of its estimate (OBSERVED_GOAL_FLAGS) and lerobot's diffusion
    # policy reads it as its environment state. Otherwise the goal is SkillDiffuser's training target
    # only, the envs never observe it, and lerobot's diffusion policy trains on copies without it.
    goal_state: bool = False
    # Record the task's object's position after the goal (`skilldiffuser-convert mt10 --object_state`, its
    # default): SkillDiffuser's estimator learns its start beside the goal; with --goal_state the envs observe it too.
    object_state: bool = True
    # Train SkillDiffuser's goal read-out at this weight (`--policy.goal_readout_loss_weight`; 0: off).
    goal_readout: float = 0.0
    # Render the data and the envs with the scene's 4x multisampling (`skilldiffuser-convert mt10
    # --multisampling=true`, `--env.multisampling=true`); without it the goal marker, smaller than a
    # pixel at 32 px, is drawn whole or not at all.
    multisampling: bool = False
    # Draw the data's and the envs' frames this many times larger and average them down
    # (`skilldiffuser-convert mt10 --supersampling`, `--env.supersampling`); 1: off; unset: their
    # default (4 at 32 px).
    supersampling: int | None = None
    # lerobot-eval episodes per task.
    eval_episodes: int = 20
    # Training steps of every policy (checkpointed at the last one); None: DEFAULT_STEPS of the size.
    steps: int | None = None
    # "cpu" or "cuda".
    device: str = "cpu"
    # SkillDiffuser at the paper's sizes (configs/mt10.json) instead of configs/mt10_cpu.json.
    paper_size: bool = False
    # Frame size of the data, the envs and SkillDiffuser's `policy.image_size`; None: its config's.
    image_size: int | None = None
    # Extra lerobot-train flags for SkillDiffuser (an ablation), e.g. "--policy.prediction_type=epsilon".
    skilldiffuser_train_args: str = ""
    # Extra lerobot-train flags for lerobot's diffusion policy.
    diffusion_train_args: str = ""
    # Training-and-evaluation runs (one per policy and seed) that go side by side; above 1 the
    # training wall times in the table are shared ones. A training's update runs in one process on
    # one thread and its data loading in lerobot-train's workers (lerobot_skilldiffuser.column_queries
    # makes it about half of SkillDiffuser's update, where it was more than the update); an evaluation
    # runs in one process. So 2 jobs keep the 2 cores busy.
    jobs: int = 2
    # lerobot-eval processes of each evaluation, on every that many tasks: lerobot diffusion's evaluation,
    # the run's last stage, then takes both cores (its env steps and renders, not the policy, cost most).
    eval_processes: int = 2
    # Policies whose stages run at a lower CPU priority (niceness LOW_PRIORITY_NICENESS) than the others'.
    # lerobot diffusion's training and evaluation are the run's longest chain (a training step costs it
    # 1.5x SkillDiffuser's, its evaluation 2-3x): at equal priority the chains share the cores evenly
    # and that one ends last, so SkillDiffuser's runs in what it leaves. []: all at equal priority.
    low_priority: list[str] = field(default_factory=lambda: ["skilldiffuser"])
    # Torch threads (OMP_NUM_THREADS) of every stage and of the time-per-action measurement.
    threads: int = 1
    # Collection workers.
    workers: int = 2
    # Chunks of the held-out set on which the plan quality is measured.
    plan_quality_chunks: int = 512

    def __post_init__(self):
        if self.size not in ("iteration", "headline"):
            raise ValueError(f"--size must be 'iteration' or 'headline'. Got {self.size!r}")
        for flag in ("policies", "low_priority"):
            unknown = [p for p in getattr(self, flag) if p not in POLICY_CONFIGS]
            if unknown:
                raise ValueError(f"unknown --{flag} {unknown}; choose from {sorted(POLICY_CONFIGS)}")
        if self.episodes_per_task is not None and self.episodes_per_task < 1:
            raise ValueError(f"--episodes_per_task must be at least 1. Got {self.episodes_per_task}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be at least 1. Got {self.steps}")
        if self.image_size is not None and self.image_size < 1:
            raise ValueError(f"--image_size must be at least 1. Got {self.image_size}")
        if self.action_noise < 0:
            raise ValueError(f"--action_noise must be 0 or more. Got {self.action_noise}")
        if self.goal_readout < 0:
            raise ValueError(f"--goal_readout must be 0 or more. Got {self.goal_readout}")
        if self.goal_state and self.goal_readout > 0:
            raise ValueError("--goal_readout needs --goal_state=false: the goal it learns must not be observed")
        if self.supersampling is not None and self.supersampling < 1:
            raise ValueError(f"--supersampling must be at least 1. Got {self.supersampling}")
        if self.jobs < 1 or self.threads < 1 or self.eval_processes < 1:
            raise ValueError(
                "--jobs, --threads and --eval_processes must be at least 1. "
                f"Got {self.jobs=}, {self.threads=} and {self.eval_processes=}"
            )

    @property
    def task_list(self) -> str:
        return self.tasks or (ITERATION_TASKS if self.size == "iteration" else HEADLINE_TASKS)

    def supersampling_flags(self, prefix: str = "") -> list[str]:
        """The converter's (`--supersampling`) or, with prefix "env.", the env's flag; none for their default."""
        return [] if self.supersampling is None else [f"--{prefix}supersampling={self.supersampling}"]

    @property
    def train_episodes_per_task(self) -> int:
        return DEFAULT_EPISODES_PER_TASK[self.size] if self.episodes_per_task is None else self.episodes_per_task

    @property
    def train_steps(self) -> int:
        return DEFAULT_STEPS[self.size] if self.steps is None else self.steps

    def policy_config(self, policy: str) -> Path:
        return PAPER_SIZE_CONFIGS.get(policy, POLICY_CONFIGS[policy]) if self.paper_size else POLICY_CONFIGS[policy]


def run(argv: list[str], log_path: Path, threads: int, niceness: int = 0) -> float:
    """Run a console script `niceness` nicer than this process, its output to `log_path`; returns its wall time
    in seconds."""
    print(f"$ {shlex.join(argv)}", flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    start = time.perf_counter()
    with open(log_path, "w") as log:
        process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO_ROOT)
        if niceness:
            # Set from outside (a preexec_fn is unsafe in the threads that run the jobs), before the script's
            # imports are done: the processes it starts later (data-loading workers) inherit it.
            os.setpriority(os.PRIO_PROCESS, process.pid, os.getpriority(os.PRIO_PROCESS, 0) + niceness)
        returncode = process.wait()
    seconds = time.perf_counter() - start
    if returncode != 0:
        tail = log_path.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
        sys.exit("\n".join(tail) + f"\nbench_learning: {argv[0]} failed (exit {returncode}); log: {log_path}")
    print(f"  {Path(argv[0]).name} done in {seconds:.0f} s ({log_path.stem})", flush=True)
    return seconds


def policy_image_size(config_path: Path) -> int:
    return json.loads(config_path.read_text())["policy"]["image_size"]


class Stages:
    """The benchmark's stages; each records its wall time in `timings` and skips itself when done."""

    def __init__(self, cfg: LearningBenchmarkConfig):
        self.cfg = cfg
        self.root = cfg.output_dir
        (self.root / "logs").mkdir(parents=True, exist_ok=True)
        self.timings_path = self.root / "timings.json"
        self.timings: dict[str, float] = json.loads(self.timings_path.read_text()) if self.timings_path.exists() else {}
        self.timings_lock = threading.Lock()  # stages of different runs finish in worker threads
        # The frame size of the data and the envs: SkillDiffuser's `policy.image_size`, as in the issue's
        # protocol; lerobot's diffusion policy takes the frames as they come (and resizes them itself).
        self.image_size = cfg.image_size or policy_image_size(cfg.policy_config("skilldiffuser"))
        self.supersampling = cfg.supersampling or default_supersampling(self.image_size)

    def niceness(self, policy: str) -> int:
        return LOW_PRIORITY_NICENESS if policy in self.cfg.low_priority else 0

    def _timed(self, name: str, argv: list[str], done: Path, niceness: int = 0) -> None:
        self._timed_together(name, [argv], done, niceness)

    def _timed_together(
        self, name: str, argvs: list[list[str]], done: Path, niceness: int = 0, then: Callable[[], None] | None = None
    ) -> None:
        """Runs `argvs` side by side, then `then`, as one stage of their joint wall time (skipped when `done` is)."""
        if done.exists() and name in self.timings:
            print(f"[{name}] reusing {done}", flush=True)
            return
        print(f"[{name}]", flush=True)
        logs = [f"{name}.log"] if len(argvs) == 1 else [f"{name}_part{i}.log" for i in range(len(argvs))]
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=len(argvs)) as pool:
            runs = [
                pool.submit(run, argv, self.root / "logs" / log, self.cfg.threads, niceness)
                for argv, log in zip(argvs, logs)
            ]
            for finished in runs:
                finished.result()  # re-raises the SystemExit of a failed command
        if then is not None:
            then()
        seconds = time.perf_counter() - start
        with self.timings_lock:
            self.timings[name] = seconds
            self.timings_path.write_text(json.dumps(self.timings, indent=2))

    def dataset(self, name: str) -> tuple[str, Path]:
        return f"bench/{name}", self.root / "data" / name

    def collect(self, name: str, episodes: int, seed: int, action_noise: float = 0.0) -> None:
        repo_id, root = self.dataset(name)
        self._timed(
            f"collect_{name}",
            [
                str(BIN / "skilldiffuser-convert"), "mt10", f"--repo_id={repo_id}", f"--root={root}",
                f"--tasks={self.cfg.task_list.replace(HEADLINE_TASKS, 'all')}",
                f"--episodes_per_task={episodes}", f"--image_size={self.image_size}",
                f"--workers={self.cfg.workers}", f"--seed={seed}", f"--action_noise={action_noise}",
                "--goal_state=true", f"--object_state={str(self.cfg.object_state).lower()}",
                f"--multisampling={str(self.cfg.multisampling).lower()}",
                *self.cfg.supersampling_flags(), "--overwrite=true",
            ],
            root / "meta" / "info.json",
        )

    def frames_only(self, name: str) -> None:
        """A copy of dataset `name` without the goal, for lerobot's diffusion policy: it reads every feature."""
        repo_id, root = self.dataset(name)
        copy_repo_id, copy_root = self.dataset(f"{name}{FRAMES_ONLY_SUFFIX}")
        done = copy_root / "meta" / "info.json"
        if copy_root.exists() and not (done.exists() and f"frames_only_{name}" in self.timings):
            shutil.rmtree(copy_root)  # an unfinished copy, derived from `root`: nothing is lost
        self._timed(
            f"frames_only_{name}",
            [
                str(BIN / "lerobot-edit-dataset"), f"--repo_id={repo_id}", f"--root={root}",
                f"--new_repo_id={copy_repo_id}", f"--new_root={copy_root}",
                "--operation.type=remove_feature", f"--operation.feature_names=['{OBS_ENV_STATE}']",
            ],
            done,
        )

    def policy_dataset(self, policy: str, name: str) -> tuple[str, Path]:
        """The dataset `name` as `policy` trains on it or is timed on."""
        frames_only = policy == "diffusion" and not self.cfg.goal_state
        return self.dataset(f"{name}{FRAMES_ONLY_SUFFIX}" if frames_only else name)

    def run_dir(self, policy: str, seed: int) -> Path:
        return self.root / "runs" / f"{policy}_seed{seed}"

    def checkpoint(self, policy: str, seed: int) -> Path:
        return self.run_dir(policy, seed) / "train" / "checkpoints" / "last" / "pretrained_model"

    def train(self, policy: str, seed: int) -> None:
        repo_id, root = self.policy_dataset(policy, "train")
        output_dir = self.run_dir(policy, seed) / "train"
        steps = self.cfg.train_steps
        if output_dir.exists() and not self.checkpoint(policy, seed).exists():
            raise SystemExit(f"bench_learning: {output_dir} holds an unfinished run; delete it to retrain")
        self._timed(
            f"train_{policy}_seed{seed}",
            [
                str(BIN / "lerobot-train"), f"--config_path={self.cfg.policy_config(policy)}",
                f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", f"--output_dir={output_dir}",
                f"--seed={seed}", f"--policy.device={self.cfg.device}",
                f"--steps={steps}", f"--save_freq={steps}",
                *([f"--policy.image_size={self.image_size}"] if policy == "skilldiffuser" else []),
                *(OBSERVED_GOAL_FLAGS if policy == "skilldiffuser" and self.cfg.goal_state else []),
                *(
                    [f"--policy.goal_readout_loss_weight={self.cfg.goal_readout}"]
                    if policy == "skilldiffuser" and self.cfg.goal_readout > 0
                    else []
                ),
                *shlex.split(getattr(self.cfg, f"{policy}_train_args")),
            ],
            self.checkpoint(policy, seed),
            self.niceness(policy),
        )

    def evaluate(self, policy: str, seed: int) -> None:
        """lerobot-eval, in `--eval_processes` processes of every that many tasks: lerobot-eval starts each task's
        episodes at `--seed`, so each task gets the episodes one process would give it. Their eval_info.json files
        are merged into the one of a single process (`merge_eval_infos`)."""
        output_dir = self.run_dir(policy, seed) / "eval"
        tasks = parse_tasks(self.cfg.task_list, HEADLINE_TASKS)
        parts = [tasks[i :: self.cfg.eval_processes] for i in range(min(self.cfg.eval_processes, len(tasks)))]
        part_dirs = [output_dir] if len(parts) == 1 else [output_dir / f"part{i}" for i in range(len(parts))]
        argvs = [
            [
                str(BIN / "lerobot-eval"), f"--policy.path={self.checkpoint(policy, seed)}",
                "--env.type=mt10", f"--env.task={','.join(part)}", f"--env.image_size={self.image_size}",
                f"--env.goal_state={str(self.cfg.goal_state).lower()}",
                f"--env.object_state={str(self.cfg.goal_state and self.cfg.object_state).lower()}",
                f"--env.multisampling={str(self.cfg.multisampling).lower()}",
                *self.cfg.supersampling_flags("env."),
                f"--eval.n_episodes={self.cfg.eval_episodes}", "--eval.batch_size=1",
                f"--policy.device={self.cfg.device}", f"--seed={EVAL_SEED}", f"--output_dir={part_dir}",
            ]
            for part, part_dir in zip(parts, part_dirs)
        ]

        def merge() -> None:
            infos = [json.loads((part_dir / "eval_info.json").read_text()) for part_dir in part_dirs]
            (output_dir / "eval_info.json").write_text(json.dumps(merge_eval_infos(infos), indent=2))

        self._timed_together(
            f"eval_{policy}_seed{seed}", argvs, output_dir / "eval_info.json", self.niceness(policy),
            None if len(parts) == 1 else merge,
        )

    def skills(self, seed: int) -> None:
        repo_id, root = self.dataset("train")
        output_dir = self.run_dir("skilldiffuser", seed) / "skills"
        self._timed(
            f"skills_skilldiffuser_seed{seed}",
            [
                str(BIN / "skilldiffuser-skills"), f"--policy.path={self.checkpoint('skilldiffuser', seed)}",
                f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", f"--output_dir={output_dir}",
                f"--policy.device={self.cfg.device}", "--overwrite=true",
            ],
            output_dir / "skills.json",
            self.niceness("skilldiffuser"),
        )


def load_policy(checkpoint: Path, device: str):
    """A trained policy and its processors, as lerobot-eval loads them, on the caller's torch threads
    (not those of the config's `cpu_threads`, which lerobot-eval would use)."""
    import lerobot_policy_skilldiffuser  # noqa: F401  (registers the skilldiffuser type)
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.device = device
    threads = torch.get_num_threads()
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config).eval()
    torch.set_num_threads(threads)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    return policy, preprocessor, postprocessor


def ms_per_action(
    checkpoint: Path, repo_id: str, root: Path, device: str, threads: int, cycles: int = 5
) -> float:
    """Mean wall time of `select_action` (batch 1, processors included) over `cycles` replanning cycles.

    Observations are consecutive frames of a dataset, fed one step at a time as an env would.
    """
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    torch.set_num_threads(threads)
    policy, preprocessor, postprocessor = load_policy(checkpoint, device)
    dataset = LeRobotDataset(repo_id, root=root)
    cycle = getattr(policy.config, "replan_every", None) or policy.config.n_action_steps
    steps = cycles * cycle
    frames = [dataset[i] for i in range(steps + cycle)]

    def observation(frame: dict) -> dict:
        batch = {key: value[None] for key, value in frame.items() if key.startswith("observation.")}
        return {**batch, "task": [frame["task"]]}

    with torch.inference_mode():
        policy.reset()
        for frame in frames[:cycle]:  # warm-up: text features, first plan
            postprocessor(policy.select_action(preprocessor(observation(frame))))
        start = time.perf_counter()
        for frame in frames[cycle:]:
            postprocessor(policy.select_action(preprocessor(observation(frame))))
        return 1000 * (time.perf_counter() - start) / steps


def plan_quality_on(checkpoint: Path, repo_id: str, root: Path, device: str, chunks: int) -> dict:
    from lerobot_skilldiffuser.diagnostics import dataset_plan_quality

    policy, preprocessor, _ = load_policy(checkpoint, device)
    return asdict(dataset_plan_quality(policy, preprocessor, repo_id, root, num_chunks=chunks))


def merge_eval_infos(infos: list[dict]) -> dict:
    """The eval_info.json of lerobot-eval processes on disjoint tasks, as one process on all of them writes it: the
    tasks' entries side by side, the overall averages weighted by episodes (eval_s: the slowest part's)."""
    per_group = {group: values for info in infos for group, values in info["per_group"].items()}
    episodes = [info["overall"]["n_episodes"] for info in infos]
    overall = {
        key: sum(info["overall"][key] * n for info, n in zip(infos, episodes)) / sum(episodes)
        for key in ("avg_sum_reward", "avg_max_reward", "pc_success")
    }
    overall["n_episodes"] = sum(episodes)
    overall["eval_s"] = max(info["overall"]["eval_s"] for info in infos)
    overall["eval_ep_s"] = sum(info["overall"]["eval_s"] for info in infos) / sum(episodes)
    for key in ("video_paths", "predicted_video_paths"):
        overall[key] = [path for info in infos for path in info["overall"].get(key, [])]
    per_task = [task for info in infos for task in info["per_task"]]
    return {"per_task": per_task, "per_group": per_group, "overall": overall}


def success_per_task(eval_info: Path) -> dict[str, float]:
    info = json.loads(eval_info.read_text())
    return {group: values["pc_success"] for group, values in info["per_group"].items()}


def mean_and_spread(values: list[float], digits: int = 1) -> str:
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def report(cfg: LearningBenchmarkConfig, stages: Stages, measured: dict) -> str:
    tasks = list(success_per_task(stages.run_dir(cfg.policies[0], cfg.seeds[0]) / "eval" / "eval_info.json"))
    header = ["policy", *tasks, "mean", "train s", "ms/action", "plan quality", "skill MI (nats)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for policy in cfg.policies:
        per_seed = [success_per_task(stages.run_dir(policy, s) / "eval" / "eval_info.json") for s in cfg.seeds]
        means = [statistics.mean(r[t] for t in tasks) for r in per_seed]
        train_s = [stages.timings[f"train_{policy}_seed{s}"] for s in cfg.seeds]
        ms = [measured[policy][s]["ms_per_action"] for s in cfg.seeds]
        quality = [measured[policy][s].get("plan_quality") for s in cfg.seeds]
        mi = [measured[policy][s].get("skill_task_mutual_information") for s in cfg.seeds]
        row = [
            policy,
            *(mean_and_spread([r[t] for r in per_seed]) for t in tasks),
            mean_and_spread(means),
            mean_and_spread(train_s, digits=0),
            mean_and_spread(ms),
            mean_and_spread(quality, digits=3) if None not in quality else "-",
            mean_and_spread(mi, digits=2) if None not in mi else "-",
        ]
        lines.append("| " + " | ".join(row) + " |")
    episodes = cfg.eval_episodes * len(cfg.seeds)
    steps = f"{cfg.train_steps} training steps"
    lines.append("")
    lines.append(
        f"Success in % ({cfg.eval_episodes} episodes per task and seed, seeds {cfg.seeds}: {episodes} episodes per "
        f"task and policy; mean ± standard deviation over seeds). Training data: {cfg.train_episodes_per_task} "
        f"scripted-expert episodes per task at {stages.image_size} px"
        + (f" (executed with action noise {cfg.action_noise})" if cfg.action_noise else "")
        + (", with the task's goal position observed (--goal_state)" if cfg.goal_state else "")
        + (f", SkillDiffuser trained to read the goal out of its latents (--goal_readout={cfg.goal_readout})"
           if cfg.goal_readout else "")
        + (", lerobot's diffusion policy on copies of the data without the goal"
           if "diffusion" in cfg.policies and not cfg.goal_state else "")
        + (", rendered with 4x multisampling (--multisampling)" if cfg.multisampling else "")
        + (f", drawn {supersampling}x larger and averaged" if (supersampling := stages.supersampling) > 1 else "")
        + f"; {steps}. "
        f"Device: {cfg.device}, {cfg.threads} threads."
    )
    return "\n".join(lines)


def report_per_task(measured: dict) -> str:
    """SkillDiffuser's plan quality per instruction and seed, each against the instruction's own mean action."""
    lines = [
        "| seed | instruction | plan quality | first action | inverse dynamics (floor) | chunks |",
        "|---|---|---|---|---|---|",
    ]
    for seed, numbers in measured.get("skilldiffuser", {}).items():
        for task, quality in numbers["plan_quality_per_task"].items():
            lines.append(
                f"| {seed} | {task} | {quality['plan']:.3f} | {quality['first_action']:.3f} "
                f"| {quality['inverse_dynamics']:.3f} | {quality['chunks']} |"
            )
    return "\n".join(lines)


@draccus.wrap()
def main(cfg: LearningBenchmarkConfig) -> None:
    start = time.perf_counter()
    stages = Stages(cfg)
    stages.collect("train", cfg.train_episodes_per_task, cfg.collect_seed, cfg.action_noise)
    stages.collect("held_out", cfg.held_out_episodes_per_task, cfg.collect_seed + HELD_OUT_SEED_OFFSET)
    if "diffusion" in cfg.policies and not cfg.goal_state:
        for name in ("train", "held_out"):
            stages.frames_only(name)
    runs = [(policy, seed) for seed in cfg.seeds for policy in cfg.policies]

    def train_and_evaluate(policy: str, seed: int) -> None:
        stages.train(policy, seed)
        stages.evaluate(policy, seed)
        if policy == "skilldiffuser":
            stages.skills(seed)  # no timing in it: it may share the cores

    with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:
        for future in [pool.submit(train_and_evaluate, *run_) for run_ in runs]:
            future.result()  # re-raises the SystemExit of a failed stage
    # The measurements on the trained checkpoints run alone, so that the timings are not shared.
    measured: dict[str, dict[int, dict]] = {}
    held_out = stages.dataset("held_out")
    for policy, seed in runs:
        checkpoint = stages.checkpoint(policy, seed)
        timed_on = stages.policy_dataset(policy, "held_out")
        numbers = {"ms_per_action": ms_per_action(checkpoint, *timed_on, cfg.device, cfg.threads)}
        if policy == "skilldiffuser":
            quality = plan_quality_on(checkpoint, *held_out, cfg.device, cfg.plan_quality_chunks)
            skills = json.loads((stages.run_dir(policy, seed) / "skills" / "skills.json").read_text())
            numbers.update(
                plan_quality=quality["plan"],
                first_action_quality=quality["first_action"],
                inverse_dynamics_quality=quality["inverse_dynamics"],
                plan_quality_per_task=quality["per_task"],
                skill_task_mutual_information=quality["skill_task_mutual_information"],
                dataset_codes_used=skills["codebook_usage"]["codes_used"],
                dataset_skill_purity=skills["skill_instruction_purity"],
            )
        measured.setdefault(policy, {})[seed] = numbers
    table = report(cfg, stages, measured)
    if "skilldiffuser" in measured:
        table += "\n\nPlan quality per instruction, against its own mean action (held-out chunks):\n\n"
        table += report_per_task(measured)
    total = time.perf_counter() - start
    summary = f"{table}\n\nStage wall times (s): {json.dumps(stages.timings)}\nThis run: {total:.0f} s."
    (cfg.output_dir / "report.md").write_text(summary + "\n")
    (cfg.output_dir / "report.json").write_text(
        json.dumps({"config": draccus.encode(cfg), "timings": stages.timings, "measured": measured}, indent=2)
    )
    print("\n" + summary)


if __name__ == "__main__":
    main()
