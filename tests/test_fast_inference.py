"""The sampling path: matrix-product convolutions, bfloat16, few-step samplers, old checkpoints."""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from lerobot_skilldiffuser.configuration_skilldiffuser import SkillDiffuserConfig
from lerobot_skilldiffuser.fast_inference import GemmConv1d, gemm_planner, native_cpu_bfloat16, resolve_precision
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.planner import SkillConditionedPlanner
from tiny_setup import IMAGE_KEY, PACKAGED_ENCODER, tiny_config

# A tiny checkpoint saved by the code of commit e9c1714, before plans were sampled through
# `fast_inference`, with DDPM: its config.json has no `timestep_spacing` or `inference_precision`.
# reference_plan.safetensors holds an observation, the initial noise and the actions that code
# planned from them (`plan_actions`, eval mode, DDPM's own noise from a generator seeded 1).
OLD_CHECKPOINT = Path(__file__).parent / "data" / "checkpoint_e9c1714"
OLD_TASKS = ["open drawer", "turn faucet left"]


@pytest.mark.parametrize(
    ("kernel", "stride", "padding", "length"),
    [(5, 1, 2, 8), (5, 1, 2, 2), (5, 1, 2, 1), (3, 2, 1, 8), (3, 2, 1, 4), (1, 1, 0, 4), (4, 1, 0, 6)],
)
def test_gemm_conv_computes_the_convolution(kernel, stride, padding, length):
    torch.manual_seed(0)
    conv = nn.Conv1d(6, 10, kernel, stride=stride, padding=padding)
    x = torch.randn(3, 6, length)
    torch.testing.assert_close(GemmConv1d(conv, torch.float32)(x), conv(x), atol=1e-5, rtol=1e-5)


def test_gemm_conv_leaves_out_the_taps_that_only_meet_padding():
    conv = nn.Conv1d(4, 4, 5, padding=2)
    gemm = GemmConv1d(conv, torch.float32)
    matrix, taps, _ = gemm._matrix(2)
    assert taps == 3 and matrix.shape == (4, 4 * 3)
    assert gemm._matrix(8)[1] == 5


def test_gemm_conv_rejects_what_it_does_not_compute():
    with pytest.raises(ValueError, match="plain zero-padded"):
        GemmConv1d(nn.Conv1d(4, 4, 3, padding=1, groups=2), torch.float32)


def planner_and_inputs(text_encoder, batch: int = 2):
    torch.manual_seed(0)
    config = tiny_config(text_encoder)
    planner = SkillConditionedPlanner(config).eval()
    inputs = (
        torch.randn(batch, config.horizon, config.hidden_dim),
        torch.randint(0, config.num_train_timesteps, (batch,)),
        torch.randn(batch, config.hidden_dim),
        torch.tensor([1.0, 0.0])[:batch],
        torch.randn(batch, config.hidden_dim),
    )
    return planner, inputs


def test_gemm_planner_in_float32_predicts_what_the_planner_predicts(text_encoder):
    planner, inputs = planner_and_inputs(text_encoder)
    fast = gemm_planner(planner, torch.float32)
    assert not any(type(module) is nn.Conv1d for module in fast.modules())
    with torch.inference_mode():
        torch.testing.assert_close(fast(*inputs), planner(*inputs), atol=1e-5, rtol=1e-5)


def test_gemm_planner_in_bfloat16_stays_close_to_float32(text_encoder):
    planner, inputs = planner_and_inputs(text_encoder)
    with torch.inference_mode():
        reference = planner(*inputs)
        low = gemm_planner(planner, torch.bfloat16)(*inputs)
    assert low.dtype == torch.float32  # outputs are cast back
    relative = (low - reference).norm() / reference.norm()
    assert 0.0 < relative < 0.02  # bfloat16 rounds (not 0), but keeps about 3 significant digits


def test_precision_auto_follows_the_cpu():
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == (torch.bfloat16 if native_cpu_bfloat16() else torch.float32)
    assert resolve_precision("float32", cpu) == torch.float32
    assert resolve_precision("bfloat16", cpu) == torch.bfloat16
    assert resolve_precision("auto", torch.device("cuda")) == torch.float32


def test_the_sampling_planner_follows_the_ema_weights(text_encoder):
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, inference_precision="float32"))
    model, cpu = policy.model, torch.device("cpu")
    first = model.sampling_planner(cpu)
    assert model.sampling_planner(cpu) is first  # no rebuild while nothing changed
    model.update_planner_ema()
    assert model.sampling_planner(cpu) is not first  # an EMA update writes the weights
    # Loading other weights rebuilds the sampling copy from them.
    other = SkillDiffuserPolicy(tiny_config(text_encoder, inference_precision="float32"))
    model.load_state_dict(other.model.state_dict())
    rebuilt = model.sampling_planner(cpu)
    assert rebuilt is not first
    conv = next(m for m in rebuilt.modules() if isinstance(m, GemmConv1d))
    source = next(m for m in other.model.ema["planner"].modules() if type(m) is nn.Conv1d)
    assert torch.equal(conv.weight, source.weight)


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM", "DPMSolver", "UniPC"])
def test_each_sampler_plans_reproducibly_in_range(text_encoder, scheduler):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(
        tiny_config(text_encoder, noise_scheduler_type=scheduler, num_inference_steps=3, timestep_spacing="trailing")
    ).eval()
    config = policy.config
    current, skill = torch.rand(2, config.hidden_dim) * 2 - 1, torch.randn(2, config.hidden_dim)

    def plan(seed: int) -> torch.Tensor:
        return policy.model.sample_plan(current, skill, generator=torch.Generator().manual_seed(seed))

    first = plan(0)
    assert torch.equal(first, plan(0))  # a multistep solver starts each plan afresh
    assert not torch.equal(first, plan(1))
    assert first.abs().max() <= 1.0  # the predicted clean plan is clipped to the latents' range
    assert torch.equal(first[:, 0], current)


def test_few_step_samplers_reject_a_clip_range_they_cannot_apply(text_encoder):
    with pytest.raises(ValueError, match="clip_sample_range=1.0"):
        tiny_config(text_encoder, noise_scheduler_type="DPMSolver", clip_sample_range=2.0)
    tiny_config(text_encoder, noise_scheduler_type="DDIM", clip_sample_range=2.0)  # DDIM clips anywhere


def load_old_checkpoint(**overrides) -> SkillDiffuserPolicy:
    config = SkillDiffuserConfig.from_pretrained(OLD_CHECKPOINT)
    for field, value in overrides.items():
        setattr(config, field, value)
    return SkillDiffuserPolicy.from_pretrained(OLD_CHECKPOINT, config=config).eval()


def plan_old_reference(policy: SkillDiffuserPolicy) -> tuple[torch.Tensor, dict]:
    reference = load_file(OLD_CHECKPOINT / "reference_plan.safetensors")
    actions, skills = policy.model.plan_actions(
        {IMAGE_KEY: reference["image"][:, None]},
        OLD_TASKS,
        noise=reference["noise"],
        generator=torch.Generator().manual_seed(1),
    )
    assert torch.equal(skills, reference["skills"])
    return actions, reference


def test_a_checkpoint_saved_before_fast_sampling_plans_as_it_did():
    assert SkillDiffuserConfig.from_pretrained(OLD_CHECKPOINT).text_encoder_name == PACKAGED_ENCODER
    policy = load_old_checkpoint(inference_precision="float32")
    assert policy.config.noise_scheduler_type == "DDPM"  # its own saved sampler, all its steps
    with torch.inference_mode():
        actions, reference = plan_old_reference(policy)
    torch.testing.assert_close(actions, reference["actions"], atol=1e-5, rtol=1e-5)


def test_a_checkpoint_saved_before_fast_sampling_plans_with_the_fast_defaults():
    defaults = SkillDiffuserConfig()
    policy = load_old_checkpoint(
        noise_scheduler_type=defaults.noise_scheduler_type,
        num_inference_steps=defaults.num_inference_steps,
        timestep_spacing=defaults.timestep_spacing,
    )
    with torch.inference_mode():
        actions, reference = plan_old_reference(policy)
    assert actions.shape == reference["actions"].shape
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1.0
