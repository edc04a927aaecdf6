"""benchmarks/probe_goal_visibility.py's geometric read-out: where a goal falls in the benchmark camera's frame."""

import pytest
import torch

from tiny_setup import load_benchmark

IMAGE_SIZE = 16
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
    split = 1700
    mean, std = goals[:split].mean(0), goals[:split].std(0)
    cfg = probe.ProbeConfig(image_size=IMAGE_SIZE, marker_position=True)
    predictions, _ = probe.marker_position_predictions(cfg, goals, (goals - mean) / std, split)
    error = (predictions * std + mean - goals[split:]).norm(dim=1)
    baseline = (mean - goals[split:]).norm(dim=1)
    assert error.median() < baseline.median() / 2
    assert error.median() > 0.005  # the depth along the camera's ray stays unknown
