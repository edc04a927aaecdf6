"""Plan quality and skill informativeness (lerobot_skilldiffuser.diagnostics)."""

import math

import pytest
import torch
from test_policy import BATCH, training_batch

from lerobot_skilldiffuser.diagnostics import plan_quality
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from tiny_setup import TASKS, tiny_config


@pytest.fixture
def policy(text_encoder):
    torch.manual_seed(0)
    return SkillDiffuserPolicy(tiny_config(text_encoder))


def test_plan_quality_is_zero_for_the_dataset_actions_and_one_for_their_mean(policy):
    model = policy.model
    batch = training_batch(policy.config, batch_size=8)
    mean_action = batch["action"].mean(dim=(0, 1))
    skills = torch.tensor([i % len(TASKS) for i in range(8)])
    model.plan_actions = lambda observations, tasks, **_: (batch["action"], skills)
    assert plan_quality(model, batch).plan == pytest.approx(0.0, abs=1e-9)
    model.plan_actions = lambda observations, tasks, **_: (mean_action.expand_as(batch["action"]), skills)
    quality = plan_quality(model, batch)
    assert quality.plan == pytest.approx(1.0) and quality.first_action > 0
    # One skill per instruction, two instructions in equal shares: I(S; T) = log 2.
    assert quality.skill_task_mutual_information == pytest.approx(math.log(2))
    assert quality.skills_used == 2 and quality.chunks == 8


def test_per_task_plan_quality_is_against_each_tasks_own_mean_action(policy):
    model = policy.model
    batch = training_batch(policy.config, batch_size=8)
    tasks = list(batch["task"])
    is_first = torch.tensor([task == tasks[0] for task in tasks])
    batch["action"][is_first] += 3.0  # the two instructions' actions differ on average
    task_means = batch["action"].clone()
    for task_chunks in (is_first, ~is_first):
        task_means[task_chunks] = batch["action"][task_chunks].mean(dim=(0, 1))
    model.plan_actions = lambda observations, tasks, **_: (task_means, torch.zeros(8, dtype=torch.long))
    quality = plan_quality(model, batch)
    assert quality.plan < 0.5  # knowing the task explains most of the spread over both tasks
    assert sorted(quality.per_task) == sorted(set(tasks))
    for task, task_quality in quality.per_task.items():
        assert task_quality.plan == pytest.approx(1.0)  # and nothing within a task
        assert task_quality.chunks == tasks.count(task)


def test_per_task_plan_quality_is_nan_where_a_tasks_actions_never_vary(policy):
    model = policy.model
    batch = training_batch(policy.config, batch_size=8)
    tasks = list(batch["task"])
    is_first = torch.tensor([task == tasks[0] for task in tasks])
    batch["action"][is_first] = 0.3  # one action throughout: its own mean action is exact
    planned = batch["action"] + 0.1
    model.plan_actions = lambda observations, tasks, **_: (planned, torch.zeros(8, dtype=torch.long))
    quality = plan_quality(model, batch)
    assert math.isfinite(quality.plan)
    assert math.isnan(quality.per_task[tasks[0]].plan)
    assert math.isfinite(quality.per_task[next(task for task in tasks if task != tasks[0])].plan)


def test_plan_quality_ignores_padded_actions(policy):
    model = policy.model
    batch = training_batch(policy.config, batch_size=4)
    batch["action_is_pad"][:, -1] = True
    wrong_on_padding = batch["action"].clone()
    wrong_on_padding[:, -1] += 5.0
    model.plan_actions = lambda observations, tasks, **_: (wrong_on_padding, torch.zeros(4, dtype=torch.long))
    quality = plan_quality(model, batch)
    assert quality.plan == pytest.approx(0.0, abs=1e-9)
    assert quality.skill_task_mutual_information == 0.0  # one skill for both instructions


def test_untrained_policy_plans_no_better_than_the_mean_action(policy):
    policy.train()
    policy.forward(training_batch(policy.config))  # k-means initialisation of the codebook
    quality = plan_quality(policy.model, training_batch(policy.config), generator=torch.Generator().manual_seed(0))
    assert quality.plan > 0.5
    assert math.isfinite(quality.inverse_dynamics)
    assert policy.training  # restored after the eval-mode measurement


def test_training_probe_is_logged_and_leaves_training_unchanged(text_encoder):
    losses = []
    for every in (0, 2):
        torch.manual_seed(0)
        policy = SkillDiffuserPolicy(tiny_config(text_encoder, plan_quality_every=every))
        policy.train()
        infos = []
        for _ in range(4):
            # lerobot's batches also carry entries the policy does not read, not all of them tensors.
            batch = {**training_batch(policy.config), "index": torch.arange(BATCH), "complementary": 0.5}
            loss, info = policy.forward(batch)
            loss.backward()
            policy.update()
            infos.append(info)
        losses.append(loss.item())
        probed = [{"plan_quality", "first_action_quality", "skill_task_mi"} <= set(info) for info in infos]
        # On the last step of every `plan_quality_every`, the step lerobot-train logs.
        assert probed == ([False, True, False, True] if every else [False] * 4)
    # The probe draws from its own generator and runs in eval mode: the training run is unchanged.
    assert losses[0] == losses[1]
