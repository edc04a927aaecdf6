"""benchmarks/probe_goal_visibility.py: where a goal falls in the benchmark camera's frame, a checkpoint's read-out."""

import json
from pathlib import Path

import pytest
import torch

from dataset_conversion.cli import main as convert
from dataset_conversion.output import REPORT_FILE
from lerobot_skilldiffuser.envs.mt10_rendering import make_env, reset_env
from tiny_setup import BENCHMARKS, load_benchmark, save_checkpoint, untrained_env_policy

IMAGE_SIZE = 16
UNUSED_CHECKPOINT = Path("no_checkpoint")  # demo_frames reads only the dataset
REACH_GOAL_BOX = (torch.tensor([-0.1, 0.8, 0.05]), torch.tensor([0.1, 0.9, 0.3]))  # metaworld's reach-v3 goal range


@pytest.fixture(scope="module")
def probe():
    return load_benchmark("probe_goal_visibility")


def test_goals_are_in_view_and_a_ray_through_the_camera_is_one_image_position(probe):
    goals = torch.rand(400, 3) * (REACH_GOAL_BOX[1] - REACH_GOAL_BOX[0]) + REACH_GOAL_BOX[0]
    positions = probe.goal_image_positions(goals, IMAGE_SIZE)
    assert positions.shape == (400, 2)
    assert positions.abs().max() < 0.5  # every goal of reach is in view
    # Two goals on one ray through the camera land on the same image position.
    env = probe.make_env(probe.TASK, IMAGE_SIZE)
    camera = torch.from_numpy(env.data.cam_xpos[env.model.camera(probe.CAMERA_NAME).id].copy()).float()
    env.close()
    ray = torch.stack([camera + 0.9 * (goals[0] - camera), camera + 1.1 * (goals[0] - camera)])
    near, far = probe.goal_image_positions(ray, IMAGE_SIZE)
    torch.testing.assert_close(near, far)


def test_the_image_position_places_goals_better_than_the_mean_but_not_exactly(probe):
    torch.manual_seed(0)
    goals = torch.rand(2000, 3) * (REACH_GOAL_BOX[1] - REACH_GOAL_BOX[0]) + REACH_GOAL_BOX[0]
    fit, held_out = goals[:1700], goals[1700:]
    cfg = probe.ProbeConfig(image_size=IMAGE_SIZE, marker_position=True)
    predictions, _ = probe.marker_position_predictions(cfg, fit, held_out)
    error = (predictions - held_out).norm(dim=1)
    baseline = (fit.mean(0) - held_out).norm(dim=1)
    assert error.median() < baseline.median() / 2
    assert error.median() > 0.005  # the depth along the camera's ray stays unknown


def test_the_rendered_resets_are_only_those_asked_for_and_keep_every_goal(probe):
    cfg = probe.ProbeConfig(image_size=IMAGE_SIZE, episodes=5)
    goals, fit, held_out = probe.render_resets(cfg, split=3, render=(False, True))
    assert goals.shape == (5, 3) and fit.shape == (0, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert held_out.shape == (2, 3, IMAGE_SIZE, IMAGE_SIZE) and 0 <= held_out.min() and held_out.max() <= 1
    all_goals, all_fit, all_held_out = probe.render_resets(cfg, split=3, render=(True, True))
    assert all_fit.shape == (3, 3, IMAGE_SIZE, IMAGE_SIZE)
    torch.testing.assert_close(all_goals, goals)  # the same resets
    torch.testing.assert_close(all_held_out, held_out)
    assert len(goals.unique(dim=0)) == 5  # each reset draws its own goal


def test_the_checkpoints_own_readout_comes_back_in_meters(
    probe, text_encoder, tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the probe imports the agreement probe next to it
    checkpoint = save_checkpoint(
        tmp_path,
        *untrained_env_policy(
            text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4, goal_dim=3, goal_readout=True, goal_range=(0.5, 1.5)
        ),
    )
    torch.manual_seed(0)
    held_out = torch.randint(0, 256, (2, 3, IMAGE_SIZE, IMAGE_SIZE)).float() / 255
    cfg = probe.ProbeConfig(image_size=IMAGE_SIZE, checkpoint=checkpoint, own_readout=True)
    predictions, _ = probe.own_readout_predictions(cfg, held_out)
    assert predictions.shape == (2, 3)
    images = (held_out * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    estimated = torch.from_numpy(load_benchmark("probe_expert_agreement").goal_readout_estimator(checkpoint)(images))
    torch.testing.assert_close(predictions, estimated.float())


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """Two scripted-expert reach episodes, converted with their goals recorded."""
    root = tmp_path_factory.mktemp("reach_demos") / "data"
    args = ["mt10", "--repo_id=test/reach", f"--root={root}", "--tasks=reach-v3", "--episodes_per_task=2"]
    assert convert([*args, f"--image_size={IMAGE_SIZE}", "--workers=1", "--seed=3", "--goal_state=true"]) == 0
    return root


def test_demo_frames_are_the_reach_frames_within_the_window_with_their_episodes_goals(probe, reach_demos):
    cfg = probe.ProbeConfig(
        image_size=IMAGE_SIZE, checkpoint=UNUSED_CHECKPOINT, fit_data=reach_demos, fit_frames=[1, 3]
    )
    frames, goals = probe.demo_frames(cfg)
    assert frames.shape == (6, 3, IMAGE_SIZE, IMAGE_SIZE)  # frames 1, 2 and 3 of each of the 2 episodes
    assert 0 <= frames.min() and frames.max() <= 1
    expected = []
    for episode in json.loads((reach_demos / REPORT_FILE).read_text())["episodes"]:
        env = make_env(probe.TASK, IMAGE_SIZE)
        reset_env(env, episode["seed"])
        expected += [torch.from_numpy(env._target_pos.copy()).float()] * 3
        env.close()
    torch.testing.assert_close(goals, torch.stack(expected))
    all_frames, _ = probe.demo_frames(
        probe.ProbeConfig(image_size=IMAGE_SIZE, checkpoint=UNUSED_CHECKPOINT, fit_data=reach_demos)
    )
    assert len(all_frames) > len(frames)


def test_a_readout_fitted_on_the_demos_predicts_every_held_out_reset(
    probe, reach_demos, text_encoder, tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the probe imports the benchmark's loader next to it
    policy = untrained_env_policy(text_encoder, IMAGE_SIZE, state_dim=4, action_dim=4, goal_dim=3, goal_readout=True)
    checkpoint = save_checkpoint(tmp_path, *policy)
    torch.manual_seed(0)
    frames, other_frames = torch.rand(2, 3, 3, IMAGE_SIZE, IMAGE_SIZE)  # the resets a plain read-out fits on
    held_out = torch.rand(2, 3, IMAGE_SIZE, IMAGE_SIZE)
    goals = torch.rand(3, 3)
    on_demos = probe.ProbeConfig(image_size=IMAGE_SIZE, checkpoint=checkpoint, fit_data=reach_demos)
    predictions, summary = probe.policy_latent_predictions(on_demos, frames, goals, held_out)
    assert predictions.shape == (2, 3) and predictions.isfinite().all()
    assert "reach-v3 frames of" in summary
    # Fitted on the demos, the read-out does not see the resets' frames; fitted on them, it does.
    again, _ = probe.policy_latent_predictions(on_demos, other_frames, goals, held_out)
    torch.testing.assert_close(again, predictions)
    on_resets = probe.ProbeConfig(image_size=IMAGE_SIZE, checkpoint=checkpoint)
    plain, _ = probe.policy_latent_predictions(on_resets, frames, goals, held_out)
    plain_other, _ = probe.policy_latent_predictions(on_resets, other_frames, goals, held_out)
    assert not torch.allclose(plain, plain_other)


def test_a_dataset_without_goals_is_refused(probe, tmp_path):
    root = tmp_path / "no_goal"
    args = ["mt10", "--repo_id=test/reach", f"--root={root}", "--tasks=reach-v3", "--episodes_per_task=1"]
    assert convert([*args, f"--image_size={IMAGE_SIZE}", "--workers=1", "--seed=3", "--goal_state=false"]) == 0
    with pytest.raises(ValueError, match="convert it without --goal_state=false"):
        probe.demo_frames(probe.ProbeConfig(image_size=IMAGE_SIZE, checkpoint=UNUSED_CHECKPOINT, fit_data=root))


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"own_readout": True}, "pass --checkpoint"),
        ({"fit_data": "data"}, "pass --checkpoint"),
        ({"checkpoint": "ckpt", "own_readout": True, "fit_data": "data"}, "not both"),
        ({"checkpoint": "ckpt", "fit_frames": [1, 5]}, "with --fit_data"),
        ({"checkpoint": "ckpt", "fit_data": "data", "fit_frames": [1]}, r"\[first, last\]"),
    ],
)
def test_bad_settings_are_refused(probe, overrides, message):
    with pytest.raises(ValueError, match=message):
        probe.ProbeConfig(**overrides)


def test_the_probed_encoder_takes_the_overrides_over_the_policy_config(probe):
    torch.manual_seed(0)
    default = probe.make_encoder(probe.ProbeConfig(image_size=32))  # mt10_cpu.json's encoder: He's init
    pytorch = probe.make_encoder(probe.ProbeConfig(image_size=32, image_encoder_init="pytorch"))
    biases = [
        [layer.bias.abs().max().item() for layer in model.modules() if isinstance(layer, torch.nn.Conv2d)]
        for model in (default, pytorch)
    ]
    assert len(biases[0]) == len(json.loads(Path("configs/mt10_cpu.json").read_text())["policy"]["image_encoder_channels"])
    assert max(biases[0]) == 0 and min(biases[1]) > 0
