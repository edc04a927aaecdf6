"""`skilldiffuser-convert mt10`: scripted-expert demos, observed like lerobot's Meta-World env."""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.metaworld import TASK_DESCRIPTIONS, TASK_POLICY_MAPPING, MetaworldEnv
from lerobot.utils.constants import OBS_ENV_STATE
from metaworld.env_dict import MT10_V3
from metaworld.sawyer_xyz_env import SawyerXYZEnv

from dataset_contents import dataset_contents, saved_rerun_recording
from dataset_conversion import mt10
from dataset_conversion.cli import EXIT_INTERRUPTED, EXIT_USER_ERROR, main
from dataset_conversion.configs import Mt10ConvertConfig
from dataset_conversion.mt10 import TaskTally, card_description
from dataset_conversion.mt10_rollout import rollout_seed, run_expert
from dataset_conversion.output import REPORT_FILE
from dataset_conversion.parts import PARTS_DIR, work_dir_of
from lerobot_skilldiffuser.envs.mt10 import MT10EnvConfig
from lerobot_skilldiffuser.envs.mt10_rendering import make_env, observe, reset_env
from lerobot_skilldiffuser.envs.mt10_tasks import FPS, MAX_EPISODE_STEPS, MT10_TASKS, PAPER_INSTRUCTIONS, instruction

REPO_ID = "test/mt10"
TASKS = ("reach-v3", "drawer-close-v3")  # their experts succeed in under 100 steps
EPISODES_PER_TASK = 2
IMAGE_SIZE = 32
SUPERSAMPLING = 4  # the converter's default at 32 px
SEED = 3
MAX_STEPS = 200


def mt10_args(root: Path, *options: str) -> list[str]:
    return [
        "mt10",
        f"--repo_id={REPO_ID}",
        f"--root={root}",
        f"--tasks={','.join(TASKS)}",
        f"--episodes_per_task={EPISODES_PER_TASK}",
        f"--image_size={IMAGE_SIZE}",
        f"--max_episode_steps={MAX_STEPS}",
        f"--seed={SEED}",
        "--instructions=lerobot",
        *options,
    ]


@pytest.fixture(scope="module")
def mt10_root(tmp_path_factory) -> Path:
    """2 tasks x 2 episodes, in 4 parts collected by 2 worker processes."""
    root = tmp_path_factory.mktemp("mt10") / "out"
    assert main(mt10_args(root, "--workers=2", "--part_episodes=1")) == 0
    return root


def episode_arrays(dataset: LeRobotDataset, episode: int) -> dict[str, np.ndarray]:
    start = dataset.meta.episodes[episode]["dataset_from_index"]
    stop = dataset.meta.episodes[episode]["dataset_to_index"]
    items = [dataset[index] for index in range(start, stop)]
    return {
        "images": np.stack(
            [(item["observation.image"] * 255).round().byte().permute(1, 2, 0).numpy() for item in items]
        ),
        "states": np.stack([item["observation.state"].numpy() for item in items]),
        "actions": np.stack([item["action"].numpy() for item in items]),
        "tasks": [item["task"] for item in items],
    }


def test_mt10_dataset_loads_back_with_the_right_shapes(mt10_root):
    dataset = LeRobotDataset(REPO_ID, root=mt10_root)

    assert dataset.fps == FPS == 80
    assert dataset.meta.total_episodes == len(TASKS) * EPISODES_PER_TASK
    assert dataset.meta.robot_type == "sawyer"
    assert tuple(dataset.features["observation.image"]["shape"]) == (IMAGE_SIZE, IMAGE_SIZE, 3)
    assert tuple(dataset.features["observation.state"]["shape"]) == (4,)
    assert tuple(dataset.features["action"]["shape"]) == (4,)
    item = dataset[0]
    assert tuple(item["observation.image"].shape) == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert tuple(item["observation.state"].shape) == (4,)
    assert tuple(item["action"].shape) == (4,)
    actions = np.stack(dataset.hf_dataset["action"])
    assert actions.shape == (dataset.meta.total_frames, 4) and np.abs(actions).max() <= 1
    expected_tasks = [TASK_DESCRIPTIONS[task] for task in TASKS for _ in range(EPISODES_PER_TASK)]
    assert [
        episode_arrays(dataset, episode)["tasks"][0] for episode in range(len(expected_tasks))
    ] == expected_tasks
    assert {"observation.image", "observation.state", "action"} <= set(dataset.meta.stats)


def test_mt10_episodes_succeed_and_replay_from_their_seeds(mt10_root):
    dataset = LeRobotDataset(REPO_ID, root=mt10_root)
    report = json.loads((mt10_root / REPORT_FILE).read_text())
    assert [report["tasks"][task]["success_rate"] for task in TASKS] == [1.0, 1.0]
    for task in TASKS:
        env = make_env(task, IMAGE_SIZE, supersampling=SUPERSAMPLING)
        for episode, entry in enumerate(report["episodes"]):
            if entry["task"] != task:
                continue
            arrays = episode_arrays(dataset, episode)
            raw_observation = reset_env(env, entry["seed"])
            assert np.array_equal(observe(env, raw_observation).image, arrays["images"][0])
            successes = []
            for state, action in zip(arrays["states"], arrays["actions"], strict=True):
                assert np.array_equal(state, raw_observation[:4].astype(np.float32))
                raw_observation, _, _, _, info = env.step(action)
                successes.append(bool(info["success"]))
            assert successes[-1] and not any(successes[:-1])  # each episode ends on its first success
        env.close()


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")  # the expert's unclipped actions
def test_mt10_episodes_do_not_depend_on_the_worker_count(mt10_root):
    # Slot 1 of drawer-close-v3 rerun here, in this process, from the documented seed derivation,
    # gives the episode that the pool of 2 workers wrote.
    dataset = LeRobotDataset(REPO_ID, root=mt10_root)
    task, slot = TASKS[1], 1
    env = make_env(task, IMAGE_SIZE, supersampling=SUPERSAMPLING)
    seed = rollout_seed(SEED, MT10_TASKS.index(task), slot, attempt=0)
    rerun = run_expert(env, TASK_POLICY_MAPPING[task](), seed, MAX_STEPS)
    env.close()

    written = episode_arrays(dataset, EPISODES_PER_TASK + slot)
    assert rerun.success
    assert np.array_equal(rerun.images, written["images"])
    assert np.array_equal(rerun.states, written["states"])
    assert np.array_equal(rerun.actions, written["actions"])


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")
def test_action_noise_moves_the_env_off_the_expert_path_and_records_the_experts_actions():
    """DART: the executed actions are noisy, the recorded ones are the expert's at the states reached."""
    task, seed, gain = "reach-v3", 5, 5.0  # metaworld's reach expert: clip(5 * (goal - hand), -1, 1)
    env = make_env(task, IMAGE_SIZE)
    clean = run_expert(env, TASK_POLICY_MAPPING[task](), seed, MAX_STEPS)
    noisy = run_expert(env, TASK_POLICY_MAPPING[task](), seed, MAX_STEPS, action_noise=0.5)
    again = run_expert(env, TASK_POLICY_MAPPING[task](), seed, MAX_STEPS, action_noise=0.5)
    goal = env._target_pos.copy()  # the same seed: the same goal in all three
    env.close()

    assert clean.success and noisy.success
    steps = min(len(clean.states), len(noisy.states))
    assert np.abs(noisy.states[1:steps, :3] - clean.states[1:steps, :3]).max() > 0.01  # off the clean path
    expert_at_noisy_states = np.clip(gain * (goal - noisy.states[:, :3]), -1.0, 1.0)
    np.testing.assert_allclose(noisy.actions[:, :3], expert_at_noisy_states, atol=1e-5)
    assert np.array_equal(noisy.states, again.states)  # the noise is drawn from the episode's seed


def test_goal_state_records_each_episodes_goal_at_every_frame(tmp_path):
    root = tmp_path / "goal"
    assert main([*mt10_args(root), "--tasks=reach-v3", "--episodes_per_task=1", "--object_state=false"]) == 0
    dataset = LeRobotDataset(REPO_ID, root=root)  # the goal is recorded by default
    assert dataset.features[OBS_ENV_STATE]["names"] == ["goal_x", "goal_y", "goal_z"]
    seed = json.loads((root / REPORT_FILE).read_text())["episodes"][0]["seed"]
    env = make_env("reach-v3", IMAGE_SIZE)
    reset_env(env, seed)
    goal = env._target_pos.astype(np.float32)  # reach's goal, where success is measured
    env.close()
    goals = np.stack([dataset[index][OBS_ENV_STATE].numpy() for index in range(len(dataset))])
    assert np.array_equal(goals, np.broadcast_to(goal, goals.shape))
    assert OBS_ENV_STATE not in mt10.mt10_features(IMAGE_SIZE, use_videos=False, goal_state=False, object_state=True)


def test_object_state_records_the_objects_position_after_the_goal_in_every_frame(tmp_path):
    task, root = "drawer-open-v3", tmp_path / "object"
    assert main([*mt10_args(root), f"--tasks={task}", "--episodes_per_task=1"]) == 0  # recorded by default
    dataset = LeRobotDataset(REPO_ID, root=root)
    assert dataset.features[OBS_ENV_STATE]["names"][3:] == ["object_x", "object_y", "object_z"]
    seed = json.loads((root / REPORT_FILE).read_text())["episodes"][0]["seed"]
    env = make_env(task, IMAGE_SIZE)
    stale = reset_env(env, seed)[4:7]  # metaworld's reset observes the handle where it stood before
    goal = env._target_pos.astype(np.float32)
    settled = env.step(np.zeros(4, dtype=np.float32))[0][4:7]  # observed after a physics step: where it is
    env.close()
    states = np.stack([dataset[index][OBS_ENV_STATE].numpy() for index in range(len(dataset))])  # (T, 6)
    np.testing.assert_array_equal(states[:, :3], np.broadcast_to(goal, (len(states), 3)))
    np.testing.assert_allclose(states[0, 3:], settled, atol=1e-3)
    assert np.abs(stale - settled).max() > 0.01
    # The expert pulls the handle out: the recorded position follows it, frame by frame.
    assert np.linalg.norm(states[-1, 3:] - states[0, 3:]) > 0.05
    assert np.linalg.norm(np.diff(states[:, 3:], axis=0), axis=1).max() < 0.05


def test_mt10_shards_aggregate_into_the_single_run_dataset(mt10_root, tmp_path):
    shards = [tmp_path / f"shard-{index}" for index in range(2)]
    for index, shard in enumerate(shards):
        assert main(mt10_args(shard, "--num_shards=2", f"--shard_index={index}", "--workers=1")) == 0
    assert [LeRobotDataset(REPO_ID, root=shard).meta.total_episodes for shard in shards] == [2, 2]
    merged = tmp_path / "merged"

    assert main(["aggregate", f"--shards={shards[0]},{shards[1]}", f"--repo_id={REPO_ID}", f"--root={merged}"]) == 0

    assert dataset_contents(merged) == dataset_contents(mt10_root)


def test_lerobot_dataset_viz_saves_a_recording_of_an_mt10_episode(mt10_root, tmp_path):
    recording = saved_rerun_recording(REPO_ID, mt10_root, episode=1, output_dir=tmp_path)
    assert {"/observation.image", "/action", "/state"} <= set(recording["entities"])
    assert any("frame_index" in timeline for timeline in recording["timelines"])


def test_interrupted_mt10_collection_resumes_into_the_same_dataset(mt10_root, tmp_path, monkeypatch, capsys):
    collect_slot = mt10.collect_slot
    calls = []

    def interrupted_at_the_third_slot(spec, env):
        calls.append(spec)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return collect_slot(spec, env)

    monkeypatch.setattr(mt10, "collect_slot", interrupted_at_the_third_slot)
    root = tmp_path / "out"
    assert main(mt10_args(root, "--workers=1", "--part_episodes=1")) == EXIT_INTERRUPTED
    assert not root.exists() and len(list((work_dir_of(root) / PARTS_DIR).glob("part-*"))) == 2
    monkeypatch.setattr(mt10, "collect_slot", collect_slot)

    assert main(mt10_args(root, "--workers=1", "--part_episodes=1")) == 0

    assert "2 of 4 parts were finished by an earlier run" in capsys.readouterr().err
    assert dataset_contents(root) == dataset_contents(mt10_root)


def test_observations_match_lerobot_metaworld_env():
    # lerobot-eval's env renders 480x480 with the scene's shadows and multisampling.
    task, seed = "drawer-open-v3", 7
    theirs = MetaworldEnv(task, obs_type="pixels_agent_pos")
    ours = make_env(task, image_size=480, fast_rendering=False)
    action = np.array([0.3, -0.2, 0.1, 1.0], dtype=np.float32)

    their_reset, _ = theirs.reset(seed=seed)
    stale_first_frame = their_reset["pixels"]
    # lerobot draws its first frame before the reset's kinematics are recomputed, ours after (reset_env).
    mujoco.mj_forward(theirs._env.model, theirs._env.data)
    their_reset["pixels"] = np.flip(theirs._env.render(), (0, 1))
    our_reset = observe(ours, reset_env(ours, seed))
    their_step, *_ = theirs.step(action)
    our_step = observe(ours, ours.step(action)[0])
    theirs.close()
    ours.close()

    for their, our in ((their_reset, our_reset), (their_step, our_step)):
        assert np.array_equal(their["pixels"], our.image)
        assert np.array_equal(their["agent_pos"].astype(np.float32), our.agent_pos)
    assert not np.array_equal(stale_first_frame, our_reset.image)  # the drawer drawn where it was


def test_fast_rendering_turns_off_shadows_and_multisampling():
    fast, full = make_env("reach-v3", IMAGE_SIZE), make_env("reach-v3", IMAGE_SIZE, fast_rendering=False)
    assert (fast.model.vis.quality.shadowsize, fast.model.vis.quality.offsamples) == (0, 0)
    assert (full.model.vis.quality.shadowsize, full.model.vis.quality.offsamples) == (4096, 4)
    fast_image = observe(fast, reset_env(fast, SEED)).image
    full_image = observe(full, reset_env(full, SEED)).image
    fast.close()
    full.close()
    assert fast_image.shape == full_image.shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
    assert not np.array_equal(fast_image, full_image)


def test_multisampling_and_supersampling_keep_the_goal_marker_in_every_fast_frame():
    """Without either the sub-pixel goal marker of reach vanishes from some frames; with each, from none."""
    marker_pixels = {}
    for name, options in {"none": {}, "multi": {"multisampling": True}, "super": {"supersampling": 4}}.items():
        env = make_env("reach-v3", 32, **options)
        assert env.model.vis.quality.offsamples == (4 if name == "multi" else 0)
        goal = env.model.site("goal").id
        counts = []
        for seed in range(8):
            raw_observation = reset_env(env, seed)
            raw_observation, *_ = env.step(np.zeros(4, dtype=np.float32))  # the marker moves at the first step
            with_marker = observe(env, raw_observation).image.astype(int)
            env.model.site_rgba[goal, 3] = 0.0
            without_marker = observe(env, raw_observation).image.astype(int)
            env.model.site_rgba[goal, 3] = 1.0
            assert with_marker.shape == (32, 32, 3)
            counts.append(int((np.abs(with_marker - without_marker).max(-1) > 8).sum()))
        env.close()
        marker_pixels[name] = counts
    assert min(marker_pixels["multi"]) >= 1 and min(marker_pixels["super"]) >= 1
    assert min(marker_pixels["none"]) == 0


def test_supersampled_frames_are_block_averages_of_larger_frames():
    factor, seed = 4, 5
    supersampled, large = make_env("reach-v3", 16, supersampling=factor), make_env("reach-v3", 16 * factor)
    frame = observe(supersampled, reset_env(supersampled, seed)).image
    large_frame = observe(large, reset_env(large, seed)).image.astype(np.float32)
    supersampled.close()
    large.close()
    expected = np.round(large_frame.reshape(16, factor, 16, factor, 3).mean((1, 3))).astype(np.uint8)
    assert frame.shape == (16, 16, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, expected)
    with pytest.raises(ValueError, match="supersampling must be at least 1"):
        make_env("reach-v3", 16, supersampling=0)


def test_supersampling_beyond_the_offscreen_buffer_draws_the_whole_frame():
    """800x800 frames do not fit the scenes' 640x480 offscreen buffer: make_env enlarges it."""
    supersampled, plain = make_env("reach-v3", 400, supersampling=2), make_env("reach-v3", 400)
    frame = observe(supersampled, reset_env(supersampled, SEED)).image.astype(np.float32)
    plain_frame = observe(plain, reset_env(plain, SEED)).image.astype(np.float32)
    supersampled.close()
    plain.close()
    assert np.abs(frame - plain_frame).mean() < 5  # a clipped drawing leaves most of the frame dark


def test_instructions_cover_the_ten_mt10_tasks():
    assert MT10_TASKS == tuple(MT10_V3) and set(MT10_TASKS) == set(PAPER_INSTRUCTIONS)
    assert FPS == SawyerXYZEnv.metadata["render_fps"] and MAX_EPISODE_STEPS == SawyerXYZEnv.max_path_length
    assert len(MT10_TASKS) == 10
    assert instruction("push-v3", "paper") == "push the puck to the goal point"
    assert instruction("push-v3", "lerobot") == TASK_DESCRIPTIONS["push-v3"] == "Push the puck to a goal"


def test_card_reports_rendering_filtering_and_success_rates(tmp_path):
    cfg = Mt10ConvertConfig(
        repo_id=REPO_ID, root=tmp_path, tasks="reach-v3,push-v3", image_size=64, goal_state=False, supersampling=1
    )
    tallies = {"reach-v3": TaskTally(10, 10, 10, 0), "push-v3": TaskTally(12, 9, 9, 1)}

    card = card_description(cfg, tallies)

    assert "rendered at 64x64 with shadows and multisampling off" in card
    assert "successful rollouts only" in card and "up to 5 rollouts per episode" in card
    assert "| push-v3 | push the puck to the goal point | 75.0% (9/12) | 9 |" in card
    assert "`--instructions=paper` (SkillDiffuser's Table 8)" in card
    assert "noise" not in card
    noisy = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3", action_noise=0.3)
    assert "Gaussian noise of std 0.3 added (`--action_noise`" in card_description(noisy, tallies)
    assert "environment_state" not in card
    with_goal = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3")  # the default
    assert "`observation.environment_state` is the task's goal position" in card_description(with_goal, tallies)
    assert "then the task's object's position in the same frame" in card_description(with_goal, tallies)
    goal_only = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3", object_state=False)
    assert "object" not in card_description(goal_only, tallies)
    multisampled = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3", multisampling=True)
    assert "the shadows off (`model.vis.quality.shadowsize = 0`) and the scenes' 4x multisampling" in card_description(
        multisampled, tallies
    )
    supersampled = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3", image_size=32, supersampling=4)
    assert "drawn at 128x128 and averaged over 4x4 blocks" in card_description(supersampled, tallies)
    assert "averaged" not in card


@pytest.mark.parametrize(("image_size", "factor"), [(16, 8), (32, 4), (48, 2), (64, 2), (65, 1), (128, 1)])
def test_unset_supersampling_draws_within_128_px_in_the_converter_and_the_env_alike(tmp_path, image_size, factor):
    cfg = Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, tasks="reach-v3", image_size=image_size)
    assert cfg.supersampling == MT10EnvConfig(task="reach-v3", image_size=image_size).supersampling == factor
    assert Mt10ConvertConfig(repo_id=REPO_ID, root=tmp_path, image_size=image_size, supersampling=1).supersampling == 1


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ("--tasks=reach-v3,fly-v3", "--tasks=reach-v3,fly-v3: unknown MT10 task(s) ['fly-v3']"),
        ("--max_episode_steps=501", "--max_episode_steps=501: metaworld allows at most 500"),
        ("--image_size=0", "--image_size=0: expected a positive integer"),
        ("--episodes_per_task=0", "--episodes_per_task=0: expected a positive integer"),
        ("--episodes_per_task=-3", "--episodes_per_task=-3: expected a positive integer"),
        ("--workers=0", "--workers=0: expected a positive integer"),
        ("--supersampling=0", "--supersampling=0: expected a positive integer"),
        ("--action_noise=-0.1", "--action_noise=-0.1: expected 0 or more"),
    ],
)
def test_mt10_bad_options_fail_with_one_line(tmp_path, capsys, option, fragment):
    assert main(["mt10", f"--repo_id={REPO_ID}", f"--root={tmp_path / 'out'}", option]) == EXIT_USER_ERROR

    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"skilldiffuser-convert: error: {fragment}")
    assert not (tmp_path / "out").exists()


def test_mt10_unknown_instruction_mode_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["mt10", f"--repo_id={REPO_ID}", f"--root={tmp_path / 'out'}", "--instructions=poetry"])
    assert exit_info.value.code == EXIT_USER_ERROR
    assert "invalid choice: 'poetry' (choose from 'paper', 'lerobot')" in capsys.readouterr().err


def test_mt10_help_lists_its_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["mt10", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for option in ("--tasks", "--episodes_per_task", "--image_size", "--instructions", "--seed", "--workers"):
        assert option in out
