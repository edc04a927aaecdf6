"""Plan quality of trained checkpoints under each sampler: the offline half of choosing the default.

For every checkpoint and every sampler setting (scheduler, steps, timestep spacing, precision),
loads the policy as lerobot-eval does, overrides those settings and prints the plan quality
(see `lerobot_skilldiffuser.diagnostics`) on the same chunks of a dataset (use held-out episodes)
and the planning time of one plan of the checkpoint's own size, batch 1.

    python benchmarks/bench_samplers.py --checkpoints=DIR[,DIR...] --dataset_root=DIR [--chunks=512]
        [--settings=DDPM:200:leading,DDIM:10:leading,DPMSolver:2:trailing,...] [--threads=N]

A setting is SCHEDULER:STEPS:SPACING[:PRECISION] with PRECISION float32, bfloat16 or auto (default).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_learning import load_policy  # noqa: E402

from lerobot_skilldiffuser.configuration_skilldiffuser import SAMPLING_FIELDS  # noqa: E402
from lerobot_skilldiffuser.diagnostics import dataset_plan_quality  # noqa: E402

DEFAULT_SETTINGS = (
    "DDPM:200:leading,DDIM:10:leading,DDIM:10:trailing,DDIM:2:trailing,DDIM:1:trailing,"
    "DPMSolver:2:trailing,DPMSolver:3:trailing,UniPC:2:trailing,UniPC:3:trailing"
)


def parse_setting(text: str) -> dict:
    """SCHEDULER:STEPS:SPACING[:PRECISION] -> values of SAMPLING_FIELDS."""
    scheduler, steps, spacing, *precision = text.split(":")
    return dict(
        zip(SAMPLING_FIELDS, (scheduler, int(steps), spacing, precision[0] if precision else "auto"), strict=True)
    )


def plan_seconds(policy, repeats: int = 7) -> float:
    """Median wall time of one plan from a random current latent, batch 1."""
    config, model = policy.config, policy.model
    current, skill = torch.rand(1, config.hidden_dim) * 2 - 1, torch.randn(1, config.hidden_dim)
    times = []
    with torch.inference_mode():
        for _ in range(repeats + 1):
            start = time.perf_counter()
            model.sample_plan(current, skill)
            times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoints", required=True, help="comma-separated pretrained_model directories")
    parser.add_argument("--dataset_root", required=True)
    parser.add_argument("--dataset_repo_id", default="bench/held_out")
    parser.add_argument("--chunks", type=int, default=512)
    parser.add_argument("--settings", default=DEFAULT_SETTINGS)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    settings = args.settings.split(",")
    checkpoints = [Path(path) for path in args.checkpoints.split(",")]

    print(f"torch threads: {args.threads}; {args.chunks} chunks of {args.dataset_root}")
    print("| setting | plan quality | first action | skill MI (nats) | ms per plan |")
    print("|---|---|---|---|---|")
    for text in settings:
        quality, first, mutual_information, seconds = [], [], [], []
        for checkpoint in checkpoints:
            policy, preprocessor, _ = load_policy(checkpoint, "cpu")
            for field, value in parse_setting(text).items():
                setattr(policy.config, field, value)
            result = dataset_plan_quality(
                policy, preprocessor, args.dataset_repo_id, args.dataset_root, num_chunks=args.chunks
            )
            quality.append(result.plan)
            first.append(result.first_action)
            mutual_information.append(result.skill_task_mutual_information)
            seconds.append(plan_seconds(policy))
        print(
            f"| {text} | {statistics.mean(quality):.3f} | {statistics.mean(first):.3f} "
            f"| {statistics.mean(mutual_information):.2f} | {1000 * statistics.mean(seconds):.1f} |",
            flush=True,
        )
    print(f"Means over {len(checkpoints)} checkpoints: {', '.join(str(c) for c in checkpoints)}")


if __name__ == "__main__":
    main()
