"""SkillDiffuser at the paper's size on CPU: parameters, a training step, and ms per action per sampler.

    python benchmarks/bench_policy.py [--threads=2] [--cycles=3] [--batch_size=32] [--skip_training]

Prints the parameter count (compare: about 60 M reported) and the time of one training step
(forward + backward + Adam step), then one table of `select_action` cost, batch 1, with the
pre- and post-processors: for the policy's default inference settings, for the paper's DDPM-200
and for each fast variant, for DDPM-200 and DDIM-10 with torch's own convolutions (the sampling path
before `lerobot_skilldiffuser.fast_inference`), and for lerobot's diffusion policy at its defaults,
all timed in this run. "ms per action" is the mean over `--cycles` whole replanning cycles (a plan, then the queued
actions), after one warm-up cycle; "ms per plan" is the median of the calls that planned.

The frozen text encoder is the offline-packaged all-MiniLM-L6-v2 (not counted: it is not part of
the policy's parameters, and its features are cached per instruction); the rest of the model is at
the paper's defaults. Inputs are random LOReL-shaped frames (64 px) and 5-D actions. lerobot's
diffusion policy gets the same frames and a 4-D state, with its defaults except
`pretrained_backbone_weights=None` (its ImageNet ResNet-18 would be a download; the network and
its cost are the same).
"""

import argparse
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

from lerobot_skilldiffuser.configuration_skilldiffuser import SAMPLING_FIELDS, SkillDiffuserConfig
from lerobot_skilldiffuser.fast_inference import native_cpu_bfloat16
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.processor_skilldiffuser import make_skilldiffuser_pre_post_processors

TEXT_ENCODER = "sentence-transformers/all-MiniLM-L6-v2"
IMAGE_KEY, STATE_KEY = "observation.image", "observation.state"
IMAGE_SHAPE = (3, 64, 64)  # LOReL frames
ACTION_DIM = 5  # LOReL actions
STATE_DIM = 4
INSTRUCTION = "open drawer"

# Inference settings timed besides the defaults: (label, config overrides).
PAPER_DDPM = {"noise_scheduler_type": "DDPM", "num_inference_steps": None, "inference_precision": "float32"}
FAST_VARIANTS = [
    (
        f"{scheduler}-{steps}, {spacing}, {precision}",
        {
            "noise_scheduler_type": scheduler,
            "num_inference_steps": steps,
            "timestep_spacing": spacing,
            "inference_precision": precision,
        },
    )
    for scheduler, steps, spacing in (
        ("DDIM", 10, "leading"),
        ("DDIM", 1, "trailing"),
        ("DDIM", 2, "trailing"),
        ("DPMSolver", 2, "trailing"),
        ("DPMSolver", 3, "trailing"),
        ("UniPC", 2, "trailing"),
        ("UniPC", 3, "trailing"),
    )
    for precision in ("float32", "bfloat16")
]


def statistics_for(features: dict[str, PolicyFeature]) -> dict[str, dict[str, torch.Tensor]]:
    """Plausible normalization statistics for every feature (the values do not change the cost)."""
    stats = {}
    for key, feature in features.items():
        shape = (feature.shape[0], 1, 1) if feature.type is FeatureType.VISUAL else feature.shape
        stats[key] = {
            "mean": torch.full(shape, 0.5),
            "std": torch.full(shape, 0.25),
            "min": torch.zeros(shape),
            "max": torch.ones(shape),
        }
    return stats


def paper_policy(**overrides) -> SkillDiffuserPolicy:
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=TEXT_ENCODER,
        input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE)},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **overrides,
    )
    return SkillDiffuserPolicy(config)


def lerobot_diffusion_policy() -> DiffusionPolicy:
    config = DiffusionConfig(
        device="cpu",
        pretrained_backbone_weights=None,
        input_features={
            IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
            STATE_KEY: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    return DiffusionPolicy(config)


def median_seconds(fn: Callable[[], None], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def action_cost(policy, preprocessor, postprocessor, cycle: int, cycles: int) -> tuple[float, float]:
    """(ms per action over `cycles` replanning cycles, median ms of the planning calls), batch 1."""
    generator = torch.Generator().manual_seed(0)

    def observation() -> dict:
        return {
            IMAGE_KEY: torch.rand(*IMAGE_SHAPE, generator=generator),
            STATE_KEY: torch.rand(STATE_DIM, generator=generator),
            "task": INSTRUCTION,
        }

    step_seconds = []
    policy.reset()
    with torch.inference_mode():
        for _ in range((cycles + 1) * cycle):
            start = time.perf_counter()
            postprocessor(policy.select_action(preprocessor(observation())))
            step_seconds.append(time.perf_counter() - start)
    timed = step_seconds[cycle:]  # the first cycle warms up (text features, sampling planner)
    return 1000 * statistics.mean(timed), 1000 * statistics.median(timed[::cycle])


@contextmanager
def torch_convolutions(policy: SkillDiffuserPolicy) -> Iterator[None]:
    """Sample with the EMA planner itself (torch's Conv1d, float32), as before `fast_inference`:
    the same-run baseline of that change. Benchmark-only: the policy has no such setting."""
    policy.model.sampling_planner = lambda device: policy.model.ema["planner"]
    try:
        yield
    finally:
        del policy.model.sampling_planner  # back to the class's method


def time_training_step(policy: SkillDiffuserPolicy, batch_size: int, repeats: int) -> float:
    config = policy.config
    frames = config.n_obs_steps + config.horizon - 1
    batch = {
        IMAGE_KEY: torch.rand(batch_size, frames, *IMAGE_SHAPE),
        "action": torch.rand(batch_size, config.horizon - 1, ACTION_DIM) * 2 - 1,
        "task": ["open drawer", "turn faucet left"] * (batch_size // 2) + ["close drawer"] * (batch_size % 2),
    }
    optimizer = torch.optim.Adam(policy.get_optim_params())
    policy.train()

    def train_step():
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()

    train_step()  # warm-up: k-means init and text-feature cache
    seconds = median_seconds(train_step, repeats)
    policy.eval()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cycles", type=int, default=3)
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3, help="training steps timed")
    parser.add_argument("--skip_training", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    policy = paper_policy()
    config = policy.config
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    ema = sum(p.numel() for p in policy.model.ema.parameters())
    print(f"torch threads: {args.threads}; native CPU bfloat16: {native_cpu_bfloat16()}")
    print(f"trainable parameters: {trainable / 1e6:.2f} M (paper: about 60 M)")
    for name in ("observation_encoder", "skill_predictor", "codebook", "planner", "inverse_dynamics"):
        count = sum(p.numel() for p in getattr(policy.model, name).parameters())
        print(f"  {name}: {count / 1e6:.3f} M")
    print(f"EMA copy of the trained networks (not trained; it plans): {ema / 1e6:.2f} M")
    if not args.skip_training:
        seconds = time_training_step(policy, args.batch_size, args.repeats)
        print(f"training step, batch {args.batch_size}: {seconds:.3f} s")

    stats = statistics_for({**config.input_features, **config.output_features})
    preprocessor, postprocessor = make_skilldiffuser_pre_post_processors(config, stats)
    policy.eval()
    defaults = {field: getattr(config, field) for field in SAMPLING_FIELDS}
    default_label = "default: " + ", ".join(f"{value}" for value in defaults.values())

    def sampler_row(label: str, overrides: dict, torch_convs: bool = False) -> tuple[str, float, float]:
        for field, value in overrides.items():
            setattr(policy.config, field, value)
        with torch_convolutions(policy) if torch_convs else nullcontext():
            return (label, *action_cost(policy, preprocessor, postprocessor, config.replan_every, args.cycles))

    settings = [(default_label, defaults), ("DDPM-200, float32 (paper)", PAPER_DDPM), *FAST_VARIANTS]
    rows = [sampler_row(f"SkillDiffuser {label}", overrides) for label, overrides in settings]
    rows += [
        sampler_row(f"SkillDiffuser {label}, torch convolutions (before `fast_inference`)", overrides, True)
        for label, overrides in [("DDPM-200, float32 (paper)", PAPER_DDPM), FAST_VARIANTS[0]]
    ]

    diffusion = lerobot_diffusion_policy().eval()
    dp_stats = statistics_for({**diffusion.config.input_features, **diffusion.config.output_features})
    dp_pre, dp_post = make_diffusion_pre_post_processors(diffusion.config, dp_stats)
    dp_label = (
        f"lerobot diffusion defaults ({diffusion.config.noise_scheduler_type}-"
        f"{diffusion.config.num_inference_steps or diffusion.config.num_train_timesteps}, "
        f"{diffusion.config.n_action_steps} actions per plan)"
    )
    rows.append((dp_label, *action_cost(diffusion, dp_pre, dp_post, diffusion.config.n_action_steps, args.cycles)))
    reference = rows[-1][1]

    print(
        f"\nselect_action, batch 1, {args.threads} threads, processors included; "
        f"SkillDiffuser plans every {config.replan_every} actions"
    )
    print("| policy and sampler | ms per action | ms per plan | vs lerobot diffusion |")
    print("|---|---|---|---|")
    for label, per_action, per_plan in rows:
        print(f"| {label} | {per_action:.1f} | {per_plan:.1f} | {per_action / reference:.3f}x |")


if __name__ == "__main__":
    main()
