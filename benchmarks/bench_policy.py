"""Parameter count and CPU timings of SkillDiffuser at the paper's defaults.

Prints the parameter count (compare: about 60 M reported), the time of one training step
(forward + backward + Adam step) and of one planning `select_action` call with DDPM (200 steps)
and DDIM (few steps), and their ratio, all measured in this run.

    python benchmarks/bench_policy.py [--batch_size=32] [--ddim_steps=10] [--repeats=3] [--threads=N]

The frozen text encoder is the offline-packaged all-MiniLM-L6-v2 (not counted: it is not part of
the policy's parameters); the rest of the model is at the paper's defaults.
"""

import argparse
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_skilldiffuser.configuration_skilldiffuser import SkillDiffuserConfig
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.planner import make_noise_scheduler

TEXT_ENCODER = "sentence-transformers/all-MiniLM-L6-v2"
IMAGE_SHAPE = (3, 64, 64)  # LOReL frames
ACTION_DIM = 5  # LOReL actions


def paper_policy(**overrides) -> SkillDiffuserPolicy:
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=TEXT_ENCODER,
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE)},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **overrides,
    )
    return SkillDiffuserPolicy(config)


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--ddim_steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    policy = paper_policy()
    config = policy.config
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    ema = sum(p.numel() for p in policy.model.ema.parameters())
    print(f"torch threads: {args.threads}")
    print(f"trainable parameters: {trainable / 1e6:.2f} M (paper: about 60 M)")
    for name in ("observation_encoder", "skill_predictor", "codebook", "planner", "inverse_dynamics"):
        count = sum(p.numel() for p in getattr(policy.model, name).parameters())
        print(f"  {name}: {count / 1e6:.3f} M")
    print(f"EMA copy of the trained networks (not trained; it plans): {ema / 1e6:.2f} M")

    frames = config.n_obs_steps + config.horizon - 1
    batch = {
        "observation.image": torch.rand(args.batch_size, frames, *IMAGE_SHAPE),
        "action": torch.rand(args.batch_size, config.horizon - 1, ACTION_DIM) * 2 - 1,
        "task": ["open drawer", "turn faucet left"] * (args.batch_size // 2) + ["close drawer"] * (args.batch_size % 2),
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
    train_s = median_seconds(train_step, args.repeats)
    print(f"training step, batch {args.batch_size}: {train_s:.3f} s")

    observation = {"observation.image": torch.rand(1, *IMAGE_SHAPE), "task": ["open drawer"]}
    results = {}
    for scheduler, steps in (("DDPM", None), ("DDIM", args.ddim_steps)):
        policy.config.noise_scheduler_type = scheduler
        policy.config.num_inference_steps = steps
        policy.model.noise_scheduler = make_noise_scheduler(policy.config)
        policy.eval()

        def plan():
            policy.reset()
            policy.select_action(observation)

        plan()
        results[scheduler] = median_seconds(plan, args.repeats)
        label = f"{scheduler}-{steps or config.num_train_timesteps}"
        print(f"select_action with a new plan ({label}), batch 1: {results[scheduler]:.3f} s")
    print(f"DDPM / DDIM planning time ratio: {results['DDPM'] / results['DDIM']:.1f}x")


if __name__ == "__main__":
    main()
