"""skilldiffuser-skills: skill statistics, plots, forced-skill rollouts and the CLI, on a tiny checkpoint."""

import json
import logging
import os
import shutil
import subprocess
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import populate_queues
from PIL import Image

from lerobot_skilldiffuser.interpretability import cli
from lerobot_skilldiffuser.interpretability.dataset_skills import (
    open_planning_dataset,
    planning_batches,
    predict_dataset_skills,
)
from lerobot_skilldiffuser.interpretability.errors import SkillsToolError
from lerobot_skilldiffuser.interpretability.plots import (
    plot_skill_phases,
    plot_skill_word_heatmap,
    save_figure,
    save_wordcloud,
)
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.processor_skilldiffuser import make_skilldiffuser_pre_post_processors
from lerobot_skilldiffuser.skill_statistics import (
    codebook_usage,
    skill_instruction_purity,
    skill_phases,
    skill_word_counts,
    tokenize,
    top_words,
)
from tiny_setup import (
    ACTION_DIM,
    IMAGE_KEY,
    IMAGE_SHAPE,
    STATE_DIM,
    TASKS,
    make_tiny_dataset,
    save_checkpoint,
    tiny_config,
)

REPO_ID = "local/tiny"
EPISODES = 4
FRAMES = 10
# Two frames of history, so that the first-frame repetition at episode start is exercised.
N_OBS_STEPS = 2
ROLLOUT_RESETS = 2
# The tiny env reports success (and ends the episode) at this step, before the 3-step plan is over.
SUCCESS_STEP = 2
SKILLS_TOOL = shutil.which("skilldiffuser-skills", path=os.path.dirname(sys.executable))


class TinyDrawerEnv(gym.Env):
    """Noise frames of the dataset's size; `is_success` fires at SUCCESS_STEP and ends the episode."""

    metadata = {"render_modes": []}
    task_description = TASKS[0]

    def __init__(self):
        height, width = IMAGE_SHAPE[1:]
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (height, width, IMAGE_SHAPE[0]), dtype=np.uint8),
                "agent_pos": spaces.Box(-1.0, 1.0, (STATE_DIM,), dtype=np.float64),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self._steps = 0

    def _observation(self) -> dict:
        return {key: space.sample() for key, space in self.observation_space.items()}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self._steps = 0
        return self._observation(), {}

    def step(self, action):
        self._steps += 1
        success = self._steps >= SUCCESS_STEP
        info = {"is_success": success, "drawer_success": False, "distance": 0.5}
        return self._observation(), 0.0, success, False, info


@EnvConfig.register_subclass("skills_tool_tiny")
@dataclass
class TinyDrawerEnvConfig(EnvConfig):
    @property
    def gym_kwargs(self) -> dict:
        return {}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict:
        return {"tiny": {0: gym.vector.SyncVectorEnv([TinyDrawerEnv] * n_envs)}}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny networks run many times faster on one thread than on threads fighting for busy cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, text_encoder) -> dict[str, Path]:
    """A tiny dataset and a tiny checkpoint for it; one training forward initialises the codebook."""
    root = tmp_path_factory.mktemp("skills_tool")
    dataset_root = make_tiny_dataset(root / "dataset", REPO_ID, episodes=EPISODES, frames=FRAMES)
    stats = LeRobotDataset(REPO_ID, root=dataset_root).meta.stats
    torch.manual_seed(0)
    # Without dropout the codebook's k-means initialisation sees the skills that eval mode predicts,
    # so the tiny checkpoint uses several skills.
    config = tiny_config(text_encoder, n_obs_steps=N_OBS_STEPS, skill_predictor_dropout=0.0)
    policy = SkillDiffuserPolicy(config)
    batch_size, frames = 8, config.n_obs_steps + config.horizon - 1
    policy.train()
    policy.forward(
        {
            IMAGE_KEY: torch.rand(batch_size, frames, *IMAGE_SHAPE),
            "observation.state": torch.randn(batch_size, frames, STATE_DIM),
            "action": torch.rand(batch_size, config.horizon - 1, ACTION_DIM) * 2 - 1,
            "task": [TASKS[i % len(TASKS)] for i in range(batch_size)],
        }
    )
    path = save_checkpoint(
        root / "checkpoint", policy, *make_skilldiffuser_pre_post_processors(config, dataset_stats=stats)
    )
    return {"dataset": dataset_root, "checkpoint": path, "root": root}


def dataset_config(checkpoint: dict) -> cli.SkillsDatasetConfig:
    return cli.SkillsDatasetConfig(repo_id=REPO_ID, root=str(checkpoint["dataset"]), video_backend="pyav")


def load_policy(path: Path):
    config = PreTrainedConfig.from_pretrained(path)
    config.pretrained_path = path
    policy = SkillDiffuserPolicy.from_pretrained(path, config=config)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(path))
    return config, policy, preprocessor, postprocessor


@pytest.fixture(scope="module")
def full_run(checkpoint) -> dict:
    """The whole tool, in process: dataset statistics, plots and forced-skill rollouts in the tiny env."""
    config, *_ = load_policy(checkpoint["checkpoint"])
    output_dir = checkpoint["root"] / "skills"
    cfg = cli.SkillsToolConfig(
        output_dir=output_dir,
        dataset=dataset_config(checkpoint),
        policy=config,
        env=TinyDrawerEnvConfig(),
        num_workers=0,
        batch_size=5,
        rollout_resets=ROLLOUT_RESETS,
    )
    return {"report": cli.run(cfg), "output_dir": output_dir, "config": config}


def test_tokenize_lowercases_splits_words_and_drops_stop_words():
    assert tokenize("Open the Drawer, then turn faucet-left!") == ["open", "drawer", "turn", "faucet", "left"]
    assert tokenize("Open the drawer", stop_words=["open"]) == ["the", "drawer"]
    assert tokenize("move the mug down and left") == ["move", "mug", "down", "left"]  # directions are kept


def test_skill_word_counts_and_top_words():
    counts = skill_word_counts([0, 0, 2], ["open drawer", "open the door", "turn faucet"], num_skills=3)
    assert counts.counts.shape == (3, len(counts.words))
    assert counts.words[0] == "open"  # the most frequent word first
    row = dict(zip(counts.words, counts.counts[0], strict=True))
    assert row == {"open": 2, "drawer": 1, "door": 1, "turn": 0, "faucet": 0}
    assert not counts.counts[1].any()
    best = top_words(counts, 0, n=2)
    assert [(word.word, word.count) for word in best] == [("open", 2), ("door", 1)]
    assert best[0].frequency == pytest.approx(0.5)


def test_purity_is_one_when_each_instruction_maps_to_its_own_skill():
    instructions = ["open drawer", "turn faucet left", "move mug down"] * 4
    skills = [3, 0, 7] * 4
    purity = skill_instruction_purity(skills, instructions)
    assert purity.nmi == pytest.approx(1.0)
    assert purity.homogeneity == pytest.approx(1.0) and purity.completeness == pytest.approx(1.0)
    assert purity.mutual_information == pytest.approx(np.log(3))


def test_purity_is_zero_when_the_skill_is_independent_of_the_instruction():
    # Every instruction gets every skill equally often.
    instructions = [task for task in ("open drawer", "turn faucet left") for _ in range(3)] * 2
    skills = [0, 1, 2] * 4
    purity = skill_instruction_purity(skills, instructions)
    assert purity.nmi == pytest.approx(0.0, abs=1e-12)
    assert purity.mutual_information == pytest.approx(0.0, abs=1e-12)


def test_purity_tells_shared_skills_from_instructions_split_over_skills():
    shared = skill_instruction_purity([0, 0, 1], ["open drawer", "close drawer", "turn faucet"])
    assert shared.completeness == pytest.approx(1.0)  # each instruction always gets one skill
    assert shared.homogeneity < 1.0 and shared.nmi < 1.0  # but skill 0 serves two instructions
    split = skill_instruction_purity([0, 1, 2, 2], ["open drawer"] * 2 + ["turn faucet"] * 2)
    assert split.homogeneity == pytest.approx(1.0)  # each skill serves one instruction
    assert split.completeness < 1.0 and split.nmi < 1.0  # but "open drawer" uses two skills


def test_skill_phases_place_each_skill_in_its_episodes_and_name_its_instruction():
    episodes = [
        ("open drawer", [4, 4, 1, 1, 2]),  # progress 0, 0.25, 0.5, 0.75, 1
        ("open drawer", [4, 1, 2]),  # 0, 0.5, 1
        ("turn faucet", [1, 3]),  # 0, 1
        ("turn faucet", [3]),  # a single plan: progress 0
    ]
    phases = {phase.skill: phase for phase in skill_phases(episodes)}
    assert list(phases) == [1, 2, 3, 4]  # chosen skills only, in order
    assert phases[4].planning_points == 3
    assert phases[4].mean_progress == pytest.approx(0.25 / 3) and phases[4].std_progress > 0
    assert phases[2].mean_progress == pytest.approx(1.0) and phases[2].std_progress == pytest.approx(0.0)
    assert phases[1].mean_progress == pytest.approx((0.5 + 0.75 + 0.5 + 0.0) / 4)
    assert (phases[1].instruction, phases[1].instruction_share) == ("open drawer", pytest.approx(0.75))
    assert (phases[3].instruction, phases[3].instruction_share) == ("turn faucet", 1.0)
    assert phases[3].mean_progress == pytest.approx(0.5)
    # One row per instruction, each skill a point at its mean progress.
    axes = plot_skill_phases(list(phases.values())).axes[0]
    assert [label.get_text() for label in axes.get_yticklabels()] == ["open drawer", "turn faucet"]
    points = sorted(float(line.get_xdata()[0]) for line in axes.lines if line.get_marker() == "o")
    assert points == pytest.approx(sorted(phase.mean_progress for phase in phases.values()))
    assert sorted(text.get_text() for text in axes.texts) == ["1", "2", "3", "4"]


def test_codebook_usage_matches_the_policy_codebook(checkpoint):
    _, policy, _, _ = load_policy(checkpoint["checkpoint"])
    skills = [0, 0, 1, 3, 3, 3]
    usage = codebook_usage(skills, policy.config.num_skills)
    reference = policy.model.codebook.usage(torch.tensor(skills))
    assert usage.counts == [2, 1, 0, 3]
    assert usage.used_skills == [0, 1, 3] and usage.codes_used == reference["codebook_codes_used"]
    assert usage.perplexity == pytest.approx(reference["codebook_perplexity"], rel=1e-5)
    assert sum(usage.probabilities) == pytest.approx(1.0)


def test_heatmap_shows_used_skills_with_normalised_columns_and_words_on_the_diagonal():
    instructions = ["open drawer wide", "turn faucet", "open drawer", "turn faucet", "turn faucet"]
    counts = skill_word_counts([1, 5, 1, 5, 5], instructions, num_skills=6)
    figure = plot_skill_word_heatmap(counts, skills=[1, 5])
    axes = figure.axes[0]
    shown = np.asarray(axes.images[0].get_array())  # (words, skills)
    assert shown.shape == (5, 2)  # unused skills 0, 2, 3, 4 are left out
    np.testing.assert_allclose(shown.sum(axis=0), 1.0)
    # Skill 5 holds the most frequent words, so it comes first; each word sits in its skill's block.
    assert [label.get_text() for label in axes.get_xticklabels()] == ["5", "1"]
    words = [label.get_text() for label in axes.get_yticklabels()]
    assert set(words[:2]) == {"turn", "faucet"} and words[2:] == ["drawer", "open", "wide"]
    assert shown.argmax(axis=1).tolist() == [0, 0, 1, 1, 1]


def test_plots_of_instructions_made_only_of_stop_words_are_notes(tmp_path):
    counts = skill_word_counts([0, 1], ["the", "a"], num_skills=2)
    assert counts.words == [] and counts.counts.shape == (2, 0)
    save_figure(plot_skill_word_heatmap(counts, skills=[0, 1]), tmp_path / "heatmap.png")
    save_wordcloud({}, tmp_path / "cloud.png", width=200, height=100, seed=0)
    with Image.open(tmp_path / "cloud.png") as image:
        assert image.size == (200, 100)
    assert (tmp_path / "heatmap.png").stat().st_size > 0


def test_dataset_histories_repeat_the_first_frame_like_a_rollout(checkpoint):
    config, *_ = load_policy(checkpoint["checkpoint"])
    dataset = open_planning_dataset(REPO_ID, str(checkpoint["dataset"]), N_OBS_STEPS, video_backend="pyav")
    frames = LeRobotDataset(REPO_ID, root=checkpoint["dataset"], video_backend="pyav")
    batch = next(iter(planning_batches(dataset, config.replan_every, batch_size=64, num_workers=0)))
    planning_frames = list(range(0, FRAMES, config.replan_every))
    assert batch["frame_index"].tolist() == planning_frames * EPISODES
    queue = {IMAGE_KEY: deque(maxlen=N_OBS_STEPS)}
    point = 0
    for position in range(len(frames)):
        frame = frames[position]
        if frame["frame_index"] == 0:
            queue[IMAGE_KEY].clear()
        populate_queues(queue, {IMAGE_KEY: frame[IMAGE_KEY]})
        if frame["frame_index"] % config.replan_every == 0:
            torch.testing.assert_close(batch[IMAGE_KEY][point], torch.stack(list(queue[IMAGE_KEY])))
            point += 1
    assert point == len(batch["frame_index"])


def test_dataset_skills_are_the_skills_of_a_rollout_replay(checkpoint):
    _, policy, preprocessor, _ = load_policy(checkpoint["checkpoint"])
    dataset = open_planning_dataset(
        REPO_ID, str(checkpoint["dataset"]), N_OBS_STEPS, max_episodes=2, video_backend="pyav"
    )
    episodes = predict_dataset_skills(policy, preprocessor, dataset, batch_size=3, num_workers=0)
    assert [episode.episode_index for episode in episodes] == [0, 1]
    frames = LeRobotDataset(REPO_ID, root=checkpoint["dataset"], episodes=[0, 1], video_backend="pyav")
    replayed: dict[int, list[int]] = {}
    for position in range(len(frames)):
        frame = frames[position]
        if frame["frame_index"] == 0:
            policy.reset()
        observation = {key: frame[key] for key in (IMAGE_KEY, "observation.state")} | {"task": frame["task"]}
        policy.select_action(preprocessor(observation))  # replans every replan_every steps
        if frame["frame_index"] % policy.config.replan_every == 0:
            replayed.setdefault(int(frame["episode_index"]), []).append(int(policy.current_skill[0]))
    assert {episode.episode_index: episode.skills for episode in episodes} == replayed
    assert len({skill for skills in replayed.values() for skill in skills}) > 1  # a wrong history would show
    assert [episode.task for episode in episodes] == list(TASKS)


def first_frame_batch(checkpoint: dict, preprocessor) -> dict:
    """The dataset's first frame as a preprocessed rollout observation: images (1, C, H, W)."""
    frame = LeRobotDataset(REPO_ID, root=checkpoint["dataset"], video_backend="pyav")[0]
    keys = (IMAGE_KEY, "observation.state", "task")
    return preprocessor({key: frame[key] for key in keys})


def test_forced_skill_plan_differs_from_the_free_plan(checkpoint):
    _, policy, preprocessor, _ = load_policy(checkpoint["checkpoint"])
    batch = first_frame_batch(checkpoint, preprocessor)

    def plan(skill_index: torch.Tensor | None = None) -> torch.Tensor:
        policy.reset()
        torch.manual_seed(0)  # the same initial and sampling noise for every plan
        return policy.predict_action_chunk(batch, skill_index=skill_index)

    free_plan = plan()
    free_skill = int(policy.current_skill[0])
    torch.testing.assert_close(plan(torch.tensor([free_skill])), free_plan)  # forcing the free skill
    # The code farthest from the free one: a tiny codebook initialised on few samples has near-twins.
    codes = policy.model.codebook.embed(torch.arange(policy.config.num_skills))  # (K, hidden)
    forced = (codes - codes[free_skill]).norm(dim=-1).argmax()[None]
    forced_plan = plan(forced)
    assert policy.current_skill.tolist() == forced.tolist() != [free_skill]
    # Same seed, same observation: any difference comes from the skill (forcing the free one gave none).
    assert (forced_plan - free_plan).abs().max() > 1e-5


def test_select_action_forces_the_skill_of_every_plan(checkpoint):
    _, policy, preprocessor, _ = load_policy(checkpoint["checkpoint"])
    batch = first_frame_batch(checkpoint, preprocessor)
    history = batch[IMAGE_KEY][:, None].repeat(1, N_OBS_STEPS, 1, 1, 1)  # (1, n_obs_steps, C, H, W)
    free_skill = int(policy.predict_skill({**batch, IMAGE_KEY: history}))
    forced = torch.tensor([(free_skill + 1) % policy.config.num_skills])
    for _ in range(2 * policy.config.replan_every + 1):  # three plans
        policy.select_action(batch, skill_index=forced)
        assert policy.current_skill.tolist() == forced.tolist()


def test_full_run_writes_every_output(full_run):
    output_dir, report = full_run["output_dir"], full_run["report"]
    used = report["codebook_usage"]["used_skills"]
    expected = {"skills.json", "skill_word_heatmap.png", "codebook_usage.png", "skill_phases.png"}
    expected |= {f"wordcloud_skill_{skill}.png" for skill in used}
    expected |= {f"rollout_skill_{skill}.png" for skill in used}
    assert {path.name for path in output_dir.iterdir()} == expected
    for name in expected - {"skills.json"}:
        with Image.open(output_dir / name) as image:
            assert image.format == "PNG" and min(image.size) > 0
    assert json.loads((output_dir / "skills.json").read_text()) == report
    assert not list(output_dir.parent.glob(".skills.incomplete-*"))


def test_skills_json_validates(full_run):
    report, config = full_run["report"], full_run["config"]
    num_skills = config.num_skills
    planning_per_episode = len(range(0, FRAMES, config.replan_every))
    assert report["num_episodes"] == EPISODES
    assert report["num_planning_points"] == EPISODES * planning_per_episode
    for episode in report["episodes"]:
        assert episode["frame_indices"] == list(range(0, FRAMES, config.replan_every))
        assert len(episode["skills"]) == planning_per_episode
        assert all(0 <= skill < num_skills for skill in episode["skills"])
        assert episode["task"] == TASKS[episode["episode_index"] % len(TASKS)]
    usage = report["codebook_usage"]
    assert len(usage["counts"]) == len(usage["probabilities"]) == num_skills
    assert sum(usage["counts"]) == report["num_planning_points"]
    assert all(0.0 <= p <= 1.0 for p in usage["probabilities"])
    assert sum(usage["probabilities"]) == pytest.approx(1.0)
    assert usage["codes_used"] == len(usage["used_skills"])
    assert 1.0 <= usage["perplexity"] <= usage["codes_used"] + 1e-9
    matrix = report["skill_word_matrix"]
    counts = np.array(matrix["counts"])
    assert matrix["skills"] == list(range(num_skills))
    assert counts.shape == (num_skills, len(matrix["words"]))
    assert set(matrix["words"]) == {word for task in TASKS for word in tokenize(task)}
    # Each planning point counts every word of its instruction once, under its skill.
    skills = [s for e in report["episodes"] for s in e["skills"]]
    tasks = [e["task"] for e in report["episodes"] for _ in e["skills"]]
    drawer = matrix["words"].index("drawer")
    for skill in range(num_skills):
        expected = sum(s == skill and t == TASKS[0] for s, t in zip(skills, tasks, strict=True))
        assert counts[skill, drawer] == expected
    assert [entry["skill"] for entry in report["top_words"]] == usage["used_skills"]
    for entry in report["top_words"]:
        assert all(0.0 < word["frequency"] <= 1.0 for word in entry["words"])
    purity = report["skill_instruction_purity"]
    for key in ("nmi", "homogeneity", "completeness"):
        assert 0.0 <= purity[key] <= 1.0
    assert purity["num_instructions"] == len(TASKS)
    phases = {entry["skill"]: entry for entry in report["skill_phases"]}
    assert set(phases) == set(skills)
    for skill, entry in phases.items():
        assert entry["planning_points"] == skills.count(skill)
        assert 0.0 <= entry["mean_progress"] <= 1.0 and entry["std_progress"] >= 0.0
        served = [t for s, t in zip(skills, tasks, strict=True) if s == skill]
        assert entry["instruction_share"] == pytest.approx(served.count(entry["instruction"]) / len(served))


def test_rollouts_force_each_skill_and_report_the_detectors(full_run):
    rollouts, plan_steps = full_run["report"]["rollouts"], full_run["config"].replan_every
    assert rollouts["env_type"] == "skills_tool_tiny"
    used = full_run["report"]["codebook_usage"]["used_skills"]
    assert [entry["skill"] for entry in rollouts["skills"]] == used
    for entry in rollouts["skills"]:
        assert entry["image"] == f"rollout_skill_{entry['skill']}.png"
        assert entry["detector_rates"] == {"drawer_success": 0.0, "is_success": 1.0}
        assert [episode["seed"] for episode in entry["episodes"]] == [1000 + i for i in range(ROLLOUT_RESETS)]
        for episode in entry["episodes"]:
            assert episode["instruction"] == TASKS[0]
            assert episode["steps"] == SUCCESS_STEP and episode["episode_ended"]
            assert episode["detectors_reported"] == ["drawer_success", "is_success"]
            assert episode["detectors_fired"] == ["is_success"]
            assert episode["frame_steps"] == list(range(plan_steps + 1))


def test_existing_output_dir_is_refused_without_overwrite(full_run, checkpoint):
    cfg = cli.SkillsToolConfig(
        output_dir=full_run["output_dir"], dataset=dataset_config(checkpoint), policy=full_run["config"]
    )
    with pytest.raises(SkillsToolError, match="exists; pass --overwrite"):
        cli.run(cfg)


def test_output_dir_is_replaced_only_by_a_complete_run(tmp_path):
    output_dir = tmp_path / "skills"
    output_dir.mkdir()
    (output_dir / "skills.json").write_text("{}")
    (output_dir / "wordcloud_skill_9.png").write_text("stale")
    cli.check_output_dir(output_dir, overwrite=True)
    with pytest.raises(KeyboardInterrupt), cli.staged_output_dir(output_dir) as staging:
        (staging / "skills.json").write_text('{"new": true}')
        raise KeyboardInterrupt
    assert sorted(path.name for path in output_dir.iterdir()) == ["skills.json", "wordcloud_skill_9.png"]
    with cli.staged_output_dir(output_dir) as staging:
        (staging / "skills.json").write_text('{"new": true}')
    assert [path.name for path in output_dir.iterdir()] == ["skills.json"]
    assert json.loads((output_dir / "skills.json").read_text()) == {"new": True}
    assert [path.name for path in tmp_path.iterdir()] == ["skills"]  # no staging directory left behind
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(SkillsToolError, match="refusing to replace"):
        cli.check_output_dir(tmp_path / "other", overwrite=True)


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SKILLS_TOOL, *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"},
    )


@pytest.fixture
def cli_in_process(monkeypatch, capsys):
    """Runs the console script's `main()` in this process: (exit code, stderr). The error paths are
    checked here, a subprocess's import of lerobot costing more than the check; the end-to-end run and
    the missing-checkpoint case still run the installed script."""

    def run(args: list[str]) -> tuple[int, str]:
        monkeypatch.setattr(sys, "argv", [cli.PROG, *args])
        root = logging.getLogger()
        handlers, level = root.handlers[:], root.level
        code = cli.main()
        assert (root.handlers, root.level) == (handlers, level), "main() left its console logging on the root logger"
        return code, capsys.readouterr().err

    return run


def test_cli_end_to_end(checkpoint, tmp_path):
    output_dir = tmp_path / "skills"
    result = run_cli(
        [
            f"--policy.path={checkpoint['checkpoint']}",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={checkpoint['dataset']}",
            "--dataset.video_backend=pyav",
            f"--output_dir={output_dir}",
            "--max_episodes=2",
            "--num_workers=0",
            "--stop_words=[open]",
        ]
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((output_dir / "skills.json").read_text())
    assert report["num_episodes"] == 2
    words = report["skill_word_matrix"]["words"]
    assert "open" not in words and "drawer" in words
    assert (output_dir / "skill_word_heatmap.png").is_file() and (output_dir / "codebook_usage.png").is_file()


def test_cli_bad_policy_path_fails_with_one_line(tmp_path):
    missing = tmp_path / "no_checkpoint_here"
    output_dir = tmp_path / "out"
    args = [f"--policy.path={missing}", "--dataset.repo_id=local/tiny", f"--output_dir={output_dir}"]
    result = run_cli(args)
    assert result.returncode == cli.EXIT_USER_ERROR
    assert "Traceback" not in result.stderr
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("skilldiffuser-skills: error: --policy.path=") and str(missing) in last_line
    assert not output_dir.exists()


@pytest.mark.parametrize(
    ("dataset_kind", "message"),
    [
        ("no camera", "the dataset has no ['observation.image'], which the policy reads"),
        ("empty instruction", "SkillDiffuser needs a non-empty language instruction (`task`)"),
    ],
)
def test_cli_unusable_dataset_fails_with_one_line(checkpoint, tmp_path, cli_in_process, dataset_kind, message):
    options = {"no camera": {"with_camera": False}, "empty instruction": {"tasks": ("",)}}[dataset_kind]
    dataset = make_tiny_dataset(tmp_path / "dataset", episodes=2, frames=4, **options)
    output_dir = tmp_path / "out"
    args = [f"--policy.path={checkpoint['checkpoint']}", f"--dataset.repo_id={REPO_ID}", f"--dataset.root={dataset}"]
    code, stderr = cli_in_process(
        [*args, "--dataset.video_backend=pyav", "--num_workers=0", f"--output_dir={output_dir}"]
    )
    assert code == cli.EXIT_USER_ERROR, stderr[-2000:]
    assert "Traceback" not in stderr
    last_line = stderr.strip().splitlines()[-1]
    assert last_line.startswith("skilldiffuser-skills: error: ") and message in last_line, last_line
    assert not output_dir.exists()


def test_cli_checkpoint_of_another_policy_type_fails_with_one_line(tmp_path, cli_in_process):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    other = tmp_path / "diffusion_checkpoint"
    DiffusionConfig(device="cpu").save_pretrained(other)
    output_dir = tmp_path / "out"
    args = [f"--policy.path={other}", f"--dataset.repo_id={REPO_ID}", f"--output_dir={output_dir}"]
    code, stderr = cli_in_process(args)
    assert code == cli.EXIT_USER_ERROR, stderr[-2000:]
    assert "Traceback" not in stderr
    last_line = stderr.strip().splitlines()[-1]
    expected = f"--policy.path={other} is a 'diffusion' policy, not 'skilldiffuser'"
    assert last_line == f"skilldiffuser-skills: error: {expected}"
    assert not output_dir.exists()


def _broken_checkpoint(checkpoint: dict, tmp_path: Path, breakage: str) -> Path:
    broken = tmp_path / "broken_checkpoint"
    shutil.copytree(checkpoint["checkpoint"], broken)
    if breakage == "truncated weights":
        weights = broken / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:1000])
    elif breakage == "sizes unlike the weights":
        config = json.loads((broken / "config.json").read_text())
        config["hidden_dim"] *= 2
        (broken / "config.json").write_text(json.dumps(config))
    elif breakage == "no processor files":
        for processor_file in broken.glob("policy_*processor*"):
            processor_file.unlink()
    return broken


@pytest.mark.parametrize(
    ("breakage", "message"),
    [
        ("truncated weights", "a broken local file"),
        ("sizes unlike the weights", "the weights do not match config.json"),
        ("no processor files", "incomplete checkpoint"),
    ],
)
def test_cli_broken_checkpoint_fails_with_one_line(checkpoint, tmp_path, cli_in_process, breakage, message):
    broken = _broken_checkpoint(checkpoint, tmp_path, breakage)
    output_dir = tmp_path / "out"
    args = [f"--policy.path={broken}", f"--dataset.repo_id={REPO_ID}", f"--dataset.root={checkpoint['dataset']}"]
    code, stderr = cli_in_process([*args, f"--output_dir={output_dir}"])
    assert code == cli.EXIT_USER_ERROR, stderr[-2000:]
    assert "Traceback" not in stderr
    last_line = stderr.strip().splitlines()[-1]
    assert last_line.startswith(f"skilldiffuser-skills: error: --policy.path={broken}: {message}")
    assert not output_dir.exists()
