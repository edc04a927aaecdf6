"""The rebuilt LOReL Sawyer tabletop: scene, control, resets, success tests, suites, lerobot config."""

import json
import math
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout

from dataset_conversion.lorel import SAWYER_STATE_NAMES, lorel_features
from dataset_conversion.lorel_hdf5 import LorelLayout
from lerobot_skilldiffuser.envs.gl import HEADLESS_GL_BACKEND, default_to_headless_gl
from lerobot_skilldiffuser.envs.lorel.config import LorelEnvConfig
from lerobot_skilldiffuser.envs.lorel.env import (
    ACTION_SCALE,
    COLLECTION_RANGES,
    HAND_HOME,
    MOCAP_HIGH,
    MOCAP_LOW,
    LorelEnv,
)
from lerobot_skilldiffuser.envs.lorel.scene import build_model
from lerobot_skilldiffuser.envs.lorel.tasks import (
    GOALS,
    RESETS,
    TASKS,
    EvalTask,
    parse_suites,
    suite_tasks,
)
from tiny_setup import run_command, untrained_env_policy

JOINTS = [*(f"right_j{i}" for i in range(7)), "r_close", "l_close", "mug_x", "mug_y", "mug2_x", "mug2_y"]
JOINTS += ["knob_Joint_1", "goal_slidey"]
LIMITED_RANGES = {
    "right_j0": (-3.0503, 3.0503),
    "right_j1": (-3.8, -0.5),
    "right_j6": (-4.7124, 4.7124),
    "r_close": (0.0, 0.04),
    "l_close": (-0.03, 0.0),
    "knob_Joint_1": (-1.57, 1.57),
    "goal_slidey": (-0.16, 0.0),
}
HAND_TOLERANCE = 0.01  # m, hand to its reset target
SEEDS = (0, 1, 2)


def make_task(name: str) -> EvalTask:
    return next(task for task in suite_tasks("seen") if task.instruction == name)


@pytest.fixture(scope="module")
def collection_env():
    env = LorelEnv(fast_rendering=True)
    yield env
    env.close()


def hand_pos(env: LorelEnv) -> np.ndarray:
    return env.data.body("hand").xpos.copy()


def drive_hand(env: LorelEnv, waypoints: list[tuple[float, float, float]], steps_each: int, gripper=-1.0):
    """Steer the mocap through `waypoints` with proportional actions; return whether `env.task` held."""
    achieved = False
    for target in waypoints:
        for _ in range(steps_each):
            delta = (np.array(target) - env.data.mocap_pos[0]) / ACTION_SCALE
            _, _, terminated, _, info = env.step(np.array([*np.clip(delta, -1, 1), 0.0, gripper]))
            achieved |= terminated
            assert terminated == info["is_success"]
    return achieved


# Scene.


def test_scene_compiles_with_the_lorel_qpos_layout_and_joint_ranges():
    model = build_model()
    assert mujoco.mj_version() >= 3000
    assert (model.nq, model.nv, model.nu, model.nmocap) == (15, 15, 2, 1)
    assert [model.joint(i).name for i in range(model.njnt)] == JOINTS
    assert [model.jnt_qposadr[model.joint(name).id] for name in JOINTS] == list(range(15))
    for name, (low, high) in LIMITED_RANGES.items():
        assert model.jnt_limited[model.joint(name).id]
        np.testing.assert_allclose(model.jnt_range[model.joint(name).id], (low, high))
    for name in ("mug_x", "mug_y", "mug2_x", "mug2_y"):
        assert not model.jnt_limited[model.joint(name).id]
        assert model.dof_damping[model.joint(name).dofadr[0]] == 200
    assert model.dof_damping[model.joint("goal_slidey").dofadr[0]] == 20
    assert model.body_subtreemass[model.body("mug").id] == pytest.approx(11.0)
    assert model.body_subtreemass[model.body("drawer_link").id] == pytest.approx(0.38)
    np.testing.assert_allclose(model.eq_data[0], [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1])
    assert model.opt.timestep == 0.0025
    assert model.vis.quality.shadowsize == 4096
    assert build_model(fast_rendering=True).vis.quality.shadowsize == 0


def test_cam0_frame_is_64px_uint8_and_shows_the_scene(collection_env):
    obs, _ = collection_env.reset(seed=0)
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["pixels"].std() > 20  # not a blank or single-colour frame
    assert obs["agent_pos"].shape == (15,) and obs["agent_pos"].dtype == np.float32
    np.testing.assert_allclose(obs["agent_pos"], collection_env.data.qpos, atol=1e-6)


def test_render_gives_the_observed_frame_and_draws_only_a_moved_scene(collection_env, monkeypatch):
    env = collection_env
    env.reset(seed=1)
    draws = []
    draw = env._draw
    monkeypatch.setattr(env, "_draw", lambda: draws.append(1) or draw())
    obs, *_ = env.step(np.array([0.5, 0.0, 0.0, 0.0, -1.0]))
    assert len(draws) == 1
    frame = env.render()
    assert len(draws) == 1  # the step's frame, not drawn again
    np.testing.assert_array_equal(frame, obs["pixels"])
    np.testing.assert_array_equal(frame, draw())
    env.data.mocap_pos[0, 0] += 0.2  # the hand's target moved without a step: drawn again
    env.data.qpos[:7] += 0.3
    mujoco.mj_forward(env.model, env.data)
    moved = env.render()
    assert len(draws) == 2 and not np.array_equal(moved, frame)
    np.testing.assert_array_equal(moved, draw())


# Control.


def test_x_action_moves_the_mocap_by_a_fifth_and_the_box_clips_it(collection_env):
    env = collection_env
    env.reset(seed=2)  # hand at HAND_HOME
    env.step(np.array([0.0, 0.0, 0.4, 0.0, 0.0]))  # lift above the mugs
    start = env.data.mocap_pos[0].copy()
    env.step(np.array([0.5, 0.0, 0.0, math.pi, 0.0]))  # the rotation is ignored
    np.testing.assert_allclose(env.data.mocap_pos[0], start + [0.5 * ACTION_SCALE, 0, 0])
    for _ in range(10):
        env.step(np.zeros(5))
    assert np.linalg.norm(hand_pos(env) - env.data.mocap_pos[0]) < HAND_TOLERANCE  # the hand follows
    for _ in range(3):
        env.step(np.array([-2.0, 0.0, 1.0, 0.0, 0.0]))  # clipped to -1, then to the box
    np.testing.assert_allclose(env.data.mocap_pos[0], [MOCAP_LOW[0], start[1], MOCAP_HIGH[2]])


def test_gripper_closes_on_plus_one_and_opens_on_minus_one(collection_env):
    env = collection_env
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([0, 0, 0, 0, 1.0]))
    assert env.data.qpos[7] > 0.035 and env.data.qpos[8] < -0.025
    for _ in range(20):
        env.step(np.array([0, 0, 0, 0, -1.0]))
    assert env.data.qpos[7] < 0.005 and env.data.qpos[8] > -0.005


# Success tests.


@pytest.mark.parametrize("name", [*TASKS, "move white mug right", "move black mug down"])
def test_goal_fires_only_past_its_threshold_in_its_direction(name):
    goal = GOALS[name]
    init = np.random.default_rng(0).uniform(-0.05, 0.05, 15)
    for scale, expected in ((1.2, True), (0.8, False), (-1.2, False)):
        qpos = init.copy()
        qpos[goal.index] += goal.sign * goal.threshold * scale
        assert goal.achieved(init, qpos) is expected
        if name in TASKS:
            assert make_task(name).achieved(init, qpos) is expected


def test_composition_sub_goals_use_the_right_coordinates():
    init = np.zeros(15)
    moved = init.copy()
    moved[9] = -0.03  # white mug toward -x: "right"
    moved[12] = 0.03  # black mug toward +y: "down"
    assert GOALS["move white mug right"].achieved(init, moved)
    assert GOALS["move black mug down"].achieved(init, moved)
    assert not GOALS["move white mug down"].achieved(init, moved)  # q[10] did not move
    assert not GOALS["move black mug right"].achieved(init, moved)  # q[11] did not move
    three = next(task for task in suite_tasks("composition") if len(task.goals) == 3)
    state = init.copy()
    state[14], state[13] = 0.03, 0.4  # drawer closed, faucet left ...
    assert not three.achieved(init, state)
    state[11] = -0.03  # ... and black mug right
    assert three.achieved(init, state)


def test_a_pushed_drawer_closes_and_counts_as_success():
    env = LorelEnv(make_task("close drawer"), fast_rendering=True, episode_length=100)
    env.reset(seed=0)
    handle_x = 0.14 + env.init_qpos[14]  # the pull bar sits at world x 0.14 when closed
    start = tuple(env.data.mocap_pos[0])
    behind = (handle_x - 0.06, start[1], 0.09)
    waypoints = [behind, (behind[0], 0.6, 0.09), (handle_x + 0.05, 0.6, 0.09)]
    assert drive_hand(env, waypoints, steps_each=6)
    assert env.data.qpos[14] - env.init_qpos[14] > 0.02
    env.close()


def test_a_pushed_black_mug_moves_right_and_counts_as_success():
    env = LorelEnv(make_task("move black mug right"), fast_rendering=True, episode_length=100)
    env.reset(seed=1)
    x, y = env.init_qpos[11:13]
    waypoints = [(*env.data.mocap_pos[0][:2], 0.15), (x + 0.08, y, 0.15), (x + 0.08, y, 0.05), (x - 0.05, y, 0.05)]
    assert drive_hand(env, waypoints, steps_each=6)
    assert env.init_qpos[11] - env.data.qpos[11] > 0.02
    env.close()


@pytest.mark.parametrize("name", TASKS)
def test_no_task_succeeds_when_the_robot_holds_still(name):
    env = LorelEnv(make_task(name), fast_rendering=True)
    env.reset(seed=0)
    for step in range(env._max_episode_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(5))
        assert not terminated and not info["is_success"]
    assert truncated and step == 19
    env.close()


# Resets.


@pytest.mark.parametrize("seed", SEEDS)
def test_collection_reset_leaves_objects_in_their_ranges_and_the_hand_at_its_target(collection_env, seed):
    env = collection_env
    obs, _ = env.reset(seed=seed)
    for index, (low, high) in COLLECTION_RANGES.items():
        assert low <= obs["agent_pos"][index] <= high, index
    assert np.all(np.abs(env.data.qvel[9:]) < 1e-3)  # objects at rest
    target = env.data.mocap_pos[0]
    assert target[2] == pytest.approx(HAND_HOME[2])
    assert np.linalg.norm(hand_pos(env) - target) < HAND_TOLERANCE


@pytest.mark.parametrize("name", TASKS)
def test_evaluation_reset_applies_the_task_edit_and_moves_the_hand(name):
    env = LorelEnv(make_task(name), fast_rendering=True)
    for seed in SEEDS[:2]:
        env.reset(seed=seed)
        for index, low, high in RESETS[name].ranges:
            assert low <= env.init_qpos[index] <= high
        for index, (low, high) in COLLECTION_RANGES.items():
            if index not in {i for i, _, _ in RESETS[name].ranges}:
                assert low <= env.init_qpos[index] <= high
        assert np.linalg.norm(hand_pos(env) - RESETS[name].hand) < HAND_TOLERANCE
    env.close()


def test_reset_and_rollout_are_deterministic_given_the_seed():
    envs = [LorelEnv(make_task("open drawer"), fast_rendering=True) for _ in range(2)]
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 5))
    runs = []
    for env in envs:
        obs, _ = env.reset(seed=7)
        frames, states = [obs["pixels"]], [obs["agent_pos"]]
        for action in actions:
            obs, *_ = env.step(action)
            frames.append(obs["pixels"])
            states.append(obs["agent_pos"])
        runs.append((np.stack(frames), np.stack(states)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    other, _ = envs[0].reset(seed=8)
    assert not np.array_equal(other["agent_pos"], runs[0][1][0])
    for env in envs:
        env.close()


# Suites and the lerobot config.


def test_suites_resolve_to_the_reference_instruction_counts():
    counts = {"seen": 6, "unseen_verb": 6, "unseen_noun": 6, "unseen_both": 6, "human": 53, "composition": 12}
    for suite, count in counts.items():
        assert len(parse_suites(suite)[suite]) == count
    everything = parse_suites("all")
    assert list(everything) == ["seen", "unseen_verb", "unseen_noun", "unseen_both", "human"]
    assert sum(len(tasks) for tasks in everything.values()) == 77
    assert all(task.episode_length == 40 for task in parse_suites("composition")["composition"])
    mixed = parse_suites("close drawer, shut container,pull the handle and move black mug down")
    assert {group: [t.instruction for t in tasks] for group, tasks in mixed.items()} == {
        "seen": ["close drawer"],
        "unseen_both": ["shut container"],
        "composition": ["pull the handle and move black mug down"],
    }
    assert mixed["composition"][0].goals == ("open drawer", "move black mug down")
    with pytest.raises(ValueError, match="Unknown LOReL"):
        parse_suites("juggle mugs")


def test_env_config_registers_as_lorel_with_the_converter_features():
    assert EnvConfig.get_choice_class("lorel") is LorelEnvConfig
    cfg = LorelEnvConfig()
    assert cfg.type == "lorel" and cfg.task == "seen" and cfg.fps == 80
    assert cfg.features_map == {"action": "action", "agent_pos": "observation.state", "pixels": "observation.image"}
    layout = LorelLayout(num_episodes=1, episode_length=20, image_shape=(64, 64, 3), num_views=1, state_dim=15)
    converted = lorel_features("sawyer", layout, use_videos=False)
    for env_key, dataset_key in cfg.features_map.items():
        shape = converted[dataset_key]["shape"]
        assert cfg.features[env_key].shape == tuple(shape)
    assert len(SAWYER_STATE_NAMES) == cfg.features["agent_pos"].shape[0]
    with pytest.raises(ValueError):
        LorelEnvConfig(task="seen,nonsense")


def test_create_envs_makes_one_lerobot_task_per_instruction():
    cfg = LorelEnvConfig(task="seen,move white mug right", fast_rendering=True)
    envs = cfg.create_envs(n_envs=1)
    try:
        assert {group: sorted(tasks) for group, tasks in envs.items()} == {
            "seen": list(range(6)),
            "composition": [0],
        }
        assert envs["seen"][4].call("task_description") == ("move black mug right",)
        assert envs["seen"][0].call("_max_episode_steps") == (20,)
        assert envs["composition"][0].call("_max_episode_steps") == (40,)
    finally:
        for tasks in envs.values():
            for vec_env in tasks.values():
                vec_env.close()


@pytest.mark.parametrize("n_envs", [1, 2])
def test_lerobot_rollout_runs_a_tiny_skilldiffuser_on_lorel(text_encoder, n_envs):
    """n_envs > 1 is `lerobot-eval --eval.batch_size=N`: vectorized envs planned for in one batch."""
    policy, preprocessor, postprocessor = untrained_env_policy(text_encoder, 64, 15, 5)
    env_cfg = LorelEnvConfig(task="open drawer", episode_length=3, fast_rendering=True)
    vec_env = env_cfg.create_envs(n_envs=n_envs)["seen"][0]
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg, policy.config)
    processors = (env_preprocessor, env_postprocessor, preprocessor, postprocessor)
    try:
        episode = rollout(vec_env, policy, *processors, seeds=list(range(n_envs)))
    finally:
        vec_env.close()
    assert episode["action"].shape == (n_envs, 3, 5)
    assert episode["success"].shape == (n_envs, 3)
    if n_envs > 1:  # each env reset from its own seed: its own plan
        assert not torch.allclose(episode["action"][0, 0], episode["action"][1, 0])


def test_lerobot_eval_writes_per_instruction_and_per_suite_results(tmp_path, text_encoder):
    policy, preprocessor, postprocessor = untrained_env_policy(text_encoder, 64, 15, 5)
    checkpoint = tmp_path / "checkpoint"
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(checkpoint)
    # The plugin import will register `lorel`; until then the command imports the config itself.
    lerobot_eval = (
        "import lerobot_skilldiffuser.envs.lorel.config; from lerobot.scripts.lerobot_eval import main; main()"
    )
    out = tmp_path / "eval"
    run_command(
        [
            sys.executable, "-c", lerobot_eval, f"--policy.path={checkpoint}", "--policy.device=cpu",
            "--env.type=lorel", "--env.task=open drawer,pull the handle", "--env.episode_length=2",
            "--env.fast_rendering=true", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}",
        ]
    )  # fmt: skip
    info = json.loads((out / "eval_info.json").read_text())
    assert [(task["task_group"], task["task_id"]) for task in info["per_task"]] == [("seen", 0), ("human", 0)]
    assert set(info["per_group"]) == {"seen", "human"}
    assert info["overall"]["n_episodes"] == 2


def _without_mujoco_gl(script: str) -> subprocess.CompletedProcess:
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    return subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)


def test_importing_the_env_leaves_mujoco_gl_alone():
    result = _without_mujoco_gl(
        "import os, lerobot_skilldiffuser.envs.lorel.env; print(os.environ.get('MUJOCO_GL'))"
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "None"


def test_envs_made_through_the_config_render_headless_by_default():
    result = _without_mujoco_gl(
        "import os\n"
        "from lerobot_skilldiffuser.envs.lorel.config import LorelEnvConfig\n"
        "env = LorelEnvConfig(task='open drawer', fast_rendering=True).create_envs(n_envs=1)['seen'][0]\n"
        "observation, _ = env.reset(seed=0)\n"
        "print(os.environ['MUJOCO_GL'], observation['pixels'].shape, int(observation['pixels'].std() > 0))\n"
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["egl", "(1,", "64,", "64,", "3)", "1"]


def test_the_users_mujoco_gl_wins(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    default_to_headless_gl()
    assert os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    default_to_headless_gl()
    assert os.environ["MUJOCO_GL"] == HEADLESS_GL_BACKEND
