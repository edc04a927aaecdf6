"""The learning benchmark's settings: its sizes' training episodes and steps, its checks and the commands it runs.

The benchmark itself trains for an hour; these tests only build its commands (nothing is run).
"""

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import draccus
import pytest

from tiny_setup import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_learning")


def flag(argv: list[str], name: str) -> str:
    (value,) = [arg.split("=", 1)[1] for arg in argv if arg.startswith(f"--{name}=")]
    return value


def write_eval_info(argv: list[str], success: float = 50.0) -> None:
    """What a lerobot-eval `argv` writes, as far as the benchmark reads it: `success` % for each task."""
    tasks, episodes = flag(argv, "env.task").split(","), int(flag(argv, "eval.n_episodes"))
    group = {"avg_sum_reward": 1.0, "avg_max_reward": 1.0, "pc_success": success, "n_episodes": episodes}
    overall = {**group, "n_episodes": episodes * len(tasks), "eval_s": 10.0, "eval_ep_s": 1.0, "video_paths": []}
    per_task = [{"task_group": task} for task in tasks]
    info = {"per_task": per_task, "per_group": dict.fromkeys(tasks, group), "overall": overall}
    output_dir = Path(flag(argv, "output_dir"))
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "eval_info.json").write_text(json.dumps(info))


def record_commands(bench, monkeypatch, niceness: dict | None = None) -> list[list[str]]:
    """The commands the benchmark's stages run, recorded instead of run (lerobot-eval's as if it had run), and
    each log's niceness into `niceness`."""
    commands = []

    def fake_run(argv, log_path, threads, niceness_=0):
        commands.append(argv)
        if niceness is not None:
            niceness[log_path.stem] = niceness_
        if Path(argv[0]).name == "lerobot-eval":
            write_eval_info(argv)
        return 1.0

    monkeypatch.setattr(bench, "run", fake_run)
    return commands


def test_sizes_train_their_steps(bench):
    assert bench.LearningBenchmarkConfig().train_steps == bench.DEFAULT_STEPS["iteration"] == 2000
    assert bench.LearningBenchmarkConfig(size="headline").train_steps == bench.DEFAULT_STEPS["headline"] == 6000
    assert bench.LearningBenchmarkConfig(size="headline", steps=10).train_steps == 10
    assert bench.LearningBenchmarkConfig(steps=10).train_steps == 10


def test_sizes_collect_their_episodes(bench):
    # The iteration size's 60 reach goals for the estimator; the headline keeps the 30 it was measured with.
    assert bench.LearningBenchmarkConfig().train_episodes_per_task == 60
    assert bench.LearningBenchmarkConfig(size="headline").train_episodes_per_task == 30
    assert bench.LearningBenchmarkConfig(size="headline", episodes_per_task=7).train_episodes_per_task == 7


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"size": "huge"}, "--size"),
        ({"policies": ["act"]}, "unknown --policies"),
        ({"low_priority": ["act"]}, "unknown --low_priority"),
        ({"steps": 0}, "--steps"),
        ({"episodes_per_task": 0}, "--episodes_per_task"),
        ({"jobs": 0}, "--jobs"),
        ({"eval_processes": 0}, "--eval_processes"),
        ({"image_size": 0}, "--image_size"),
        ({"action_noise": -0.1}, "--action_noise"),
    ],
)
def test_bad_settings_are_refused(bench, overrides, message):
    with pytest.raises(ValueError, match=message):
        bench.LearningBenchmarkConfig(**overrides)


def test_training_command_puts_the_size_steps_before_the_users_flags(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    cfg = bench.LearningBenchmarkConfig(
        size="headline", output_dir=tmp_path, skilldiffuser_train_args="--steps=7 --policy.unet_dim=16"
    )
    bench.Stages(cfg).train("skilldiffuser", seed=3)
    (argv,) = commands
    assert Path(argv[0]).name == "lerobot-train"
    assert f"--config_path={bench.POLICY_CONFIGS['skilldiffuser']}" in argv
    assert "--seed=3" in argv
    # lerobot-train parses with draccus, which takes the last of repeated flags (checked below).
    assert argv[-2:] == ["--steps=7", "--policy.unet_dim=16"]
    assert argv.index(f"--steps={bench.DEFAULT_STEPS["headline"]}") < argv.index("--steps=7")
    assert f"--save_freq={bench.DEFAULT_STEPS["headline"]}" in argv


@pytest.mark.parametrize("low_priority", [["skilldiffuser"], []])
def test_the_low_priority_policys_stages_run_nicer(bench, tmp_path, monkeypatch, low_priority):
    niceness = {}
    record_commands(bench, monkeypatch, niceness)
    cfg = bench.LearningBenchmarkConfig(output_dir=tmp_path, low_priority=low_priority, eval_processes=1)
    stages = bench.Stages(cfg)
    for policy in ("skilldiffuser", "diffusion"):
        stages.train(policy, seed=0)
        stages.evaluate(policy, seed=0)
    stages.skills(seed=0)
    low = bench.LOW_PRIORITY_NICENESS if low_priority else 0
    assert niceness == {
        "train_skilldiffuser_seed0": low, "eval_skilldiffuser_seed0": low, "skills_skilldiffuser_seed0": low,
        "train_diffusion_seed0": 0, "eval_diffusion_seed0": 0,
    }


def test_an_evaluation_is_split_by_task_and_merged_as_one_process_writes_it(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path))  # 3 tasks, 2 processes
    stages.evaluate("diffusion", seed=0)
    assert [flag(argv, "env.task") for argv in commands] == [
        "reach-v3,button-press-topdown-v3", "drawer-open-v3"
    ]
    assert {flag(argv, "seed") for argv in commands} == {str(bench.EVAL_SEED)}
    merged = json.loads((stages.run_dir("diffusion", 0) / "eval" / "eval_info.json").read_text())
    assert list(merged["per_group"]) == ["reach-v3", "button-press-topdown-v3", "drawer-open-v3"]
    assert merged["overall"]["n_episodes"] == 60
    assert stages.timings["eval_diffusion_seed0"] >= 0


def test_merged_averages_weigh_each_part_by_its_episodes(bench):
    def info(tasks: list[str], success: float, eval_s: float) -> dict:
        group = {"pc_success": success, "n_episodes": 20}
        overall = {
            "avg_sum_reward": success, "avg_max_reward": 1.0, "pc_success": success, "n_episodes": 20 * len(tasks),
            "eval_s": eval_s,
        }
        per_task = [{"task_group": task} for task in tasks]
        return {"per_task": per_task, "per_group": dict.fromkeys(tasks, group), "overall": overall}

    merged = bench.merge_eval_infos([info(["a", "b"], 90.0, 30.0), info(["c"], 30.0, 50.0)])
    assert merged["overall"]["pc_success"] == pytest.approx(70.0)
    assert merged["overall"]["avg_sum_reward"] == pytest.approx(70.0)
    assert merged["overall"]["n_episodes"] == 60
    assert merged["overall"]["eval_s"] == 50.0
    assert merged["overall"]["eval_ep_s"] == pytest.approx(80.0 / 60)
    assert [task["task_group"] for task in merged["per_task"]] == ["a", "b", "c"]


def test_a_stage_runs_at_its_niceness(bench, tmp_path):
    log = tmp_path / "nice.log"
    bench.run([sys.executable, "-c", "import os; print(os.nice(0))"], log, threads=1, niceness=7)
    assert log.read_text().split() == [str(os.nice(0) + 7)]


def test_draccus_takes_the_last_of_repeated_flags():
    @dataclass
    class Steps:
        steps: int = 1

    assert draccus.parse(config_class=Steps, args=["--steps=6000", "--steps=7"]).steps == 7


def test_image_size_sets_the_data_the_policy_and_the_env(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path, image_size=48))
    stages.collect("train", episodes=2, seed=0)
    stages.train("skilldiffuser", seed=0)
    stages.train("diffusion", seed=0)
    stages.evaluate("skilldiffuser", seed=0)
    collect, train_skilldiffuser, train_diffusion, evaluate, _other_tasks = commands
    assert "--image_size=48" in collect
    assert "--policy.image_size=48" in train_skilldiffuser
    assert not any(flag.startswith("--policy.image_size") for flag in train_diffusion)  # it resizes itself
    assert "--env.image_size=48" in evaluate
    default = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path / "default"))
    assert default.image_size == bench.policy_image_size(bench.POLICY_CONFIGS["skilldiffuser"])


def test_action_noise_reaches_the_training_collection_only(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path, action_noise=0.3))
    stages.collect("train", episodes=2, seed=0, action_noise=stages.cfg.action_noise)
    stages.collect("held_out", episodes=2, seed=1)
    train, held_out = commands
    assert "--action_noise=0.3" in train
    assert "--action_noise=0.0" in held_out


def test_goal_state_reaches_the_data_the_policy_and_the_env(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path, goal_state=True))
    stages.collect("train", episodes=2, seed=0)
    stages.collect("held_out", episodes=2, seed=1)
    stages.train("skilldiffuser", seed=0)
    stages.train("diffusion", seed=0)
    stages.evaluate("diffusion", seed=0)
    train, held_out, train_skilldiffuser, train_diffusion, evaluate, _other_tasks = commands
    assert "--goal_state=true" in train and "--goal_state=true" in held_out
    # SkillDiffuser embeds the observed goal instead of estimating it from the first frame.
    assert set(bench.OBSERVED_GOAL_FLAGS) <= set(train_skilldiffuser)
    assert "--policy.estimate_env_state=false" in train_skilldiffuser
    assert not any("use_env_state" in flag for flag in train_diffusion)  # it reads every dataset feature
    assert "--env.goal_state=true" in evaluate
    assert "--object_state=true" in train and "--env.object_state=true" in evaluate  # as recorded, so observed
    commands.clear()
    config = bench.LearningBenchmarkConfig(output_dir=tmp_path / "goal_only", goal_state=True, object_state=False)
    goal_only = bench.Stages(config)
    goal_only.collect("train", episodes=2, seed=0)
    goal_only.evaluate("diffusion", seed=0)
    train, evaluate, _other_tasks = commands
    assert "--object_state=false" in train and "--env.object_state=false" in evaluate


def test_goal_readout_records_the_goal_for_skilldiffusers_training_only(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    config = bench.LearningBenchmarkConfig(output_dir=tmp_path, goal_readout=0.5, policies=["skilldiffuser"])
    stages = bench.Stages(config)
    stages.collect("train", episodes=2, seed=0)
    stages.train("skilldiffuser", seed=0)
    stages.evaluate("skilldiffuser", seed=0)
    collect, train, evaluate, _other_tasks = commands
    assert "--goal_state=true" in collect  # the target is recorded
    assert "--policy.goal_readout_loss_weight=0.5" in train
    assert not any("use_env_state" in flag for flag in train)  # the config's estimate, not the goal itself
    assert "--env.goal_state=false" in evaluate  # nor observed
    with pytest.raises(ValueError, match="--goal_readout needs --goal_state=false"):
        bench.LearningBenchmarkConfig(output_dir=tmp_path, goal_readout=0.5, goal_state=True)
    with pytest.raises(ValueError, match="--goal_readout must be 0 or more"):
        bench.LearningBenchmarkConfig(output_dir=tmp_path, goal_readout=-1.0, policies=["skilldiffuser"])


def test_multisampling_and_supersampling_reach_the_data_and_the_env(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    for multisampling, supersampling in ((False, None), (True, 3)):
        config = bench.LearningBenchmarkConfig(
            output_dir=tmp_path / str(multisampling), multisampling=multisampling, supersampling=supersampling
        )
        stages = bench.Stages(config)
        stages.collect("held_out", episodes=2, seed=1)
        stages.evaluate("skilldiffuser", seed=0)
    collect_off, evaluate_off, _, collect_on, evaluate_on, _ = commands
    assert "--multisampling=false" in collect_off and "--env.multisampling=false" in evaluate_off
    # Unset, the converter and the env draw at their own default, the same for both.
    assert not any("supersampling" in flag for flag in collect_off + evaluate_off)
    assert "--multisampling=true" in collect_on and "--env.multisampling=true" in evaluate_on
    assert "--supersampling=3" in collect_on and "--env.supersampling=3" in evaluate_on
    with pytest.raises(ValueError, match="--supersampling must be at least 1"):
        bench.LearningBenchmarkConfig(output_dir=tmp_path, supersampling=0)


def test_by_default_the_goal_is_recorded_for_the_configs_estimator_and_never_observed(bench, tmp_path, monkeypatch):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path, policies=["skilldiffuser"]))
    stages.collect("train", episodes=2, seed=0)
    stages.train("skilldiffuser", seed=0)
    stages.evaluate("skilldiffuser", seed=0)
    collect, train, evaluate, _other_tasks = commands
    assert "--goal_state=true" in collect and "--object_state=true" in collect  # the estimator's targets
    assert not any("env_state" in flag for flag in train)  # configs/mt10_cpu.json's estimator, as committed
    assert "--env.goal_state=false" in evaluate and "--env.object_state=false" in evaluate  # never observed


@pytest.mark.parametrize("overrides", [{}, {"goal_readout": 0.5}, {"goal_state": True}])
def test_lerobot_diffusion_never_reads_a_goal_it_is_not_given(bench, tmp_path, monkeypatch, overrides):
    commands = record_commands(bench, monkeypatch)
    stages = bench.Stages(bench.LearningBenchmarkConfig(output_dir=tmp_path, **overrides))
    _, frames_only_root = stages.dataset("train_frames_only")
    (frames_only_root / "data").mkdir(parents=True)  # a copy left unfinished
    stages.frames_only("train")
    assert not frames_only_root.exists()  # cleared for lerobot-edit-dataset, which would refuse to overwrite it
    stages.train("skilldiffuser", seed=0)
    stages.train("diffusion", seed=0)
    copy, train_skilldiffuser, train_diffusion = commands
    assert {"--operation.type=remove_feature", "--operation.feature_names=['observation.environment_state']",
            f"--new_root={frames_only_root}"} <= set(copy)
    assert f"--dataset.root={tmp_path / 'data' / 'train'}" in train_skilldiffuser  # SkillDiffuser learns the goal
    goal_observed = overrides.get("goal_state", False)  # then both policies read it, from the same data
    diffusion_root = stages.dataset("train")[1] if goal_observed else frames_only_root
    assert f"--dataset.root={diffusion_root}" in train_diffusion
