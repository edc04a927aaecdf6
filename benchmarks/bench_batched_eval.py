"""Batched evaluation: ms per action per env as lerobot-eval's `--eval.batch_size` grows.

    MUJOCO_GL=egl python benchmarks/bench_batched_eval.py --checkpoint=DIR [--task=reach-v3]
        [--batch_sizes=1,4,8] [--episode_length=100] [--threads=2] [--async_envs] [--default_sampler]

For each batch size N, builds the `mt10` env as lerobot-eval does (N vectorized copies of one
task, synchronous unless `--async_envs`), loads the checkpoint with its processors and runs
lerobot-eval's own `rollout` once. Every env of the batch steps until the last one is done, so the
cost per action per env is the rollout's wall time over N times its steps (env stepping and
rendering, pre/post-processing and planning all included). The ratio is against N = 1, measured in
this run. The checkpoint plans with its own saved sampler, or with `--default_sampler` with the
policy's current defaults (`SAMPLING_FIELDS`).
"""

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_learning import load_policy  # noqa: E402

from lerobot_skilldiffuser.configuration_skilldiffuser import SAMPLING_FIELDS, SkillDiffuserConfig  # noqa: E402
from lerobot_skilldiffuser.envs.gl import default_to_headless_gl  # noqa: E402


def rollout_cost(
    checkpoint: Path,
    task: str,
    batch_size: int,
    episode_length: int,
    async_envs: bool,
    default_sampler: bool,
    threads: int,
) -> tuple:
    """(ms per action per env, steps, successes) of one lerobot `rollout` over `batch_size` envs."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from lerobot_skilldiffuser.envs.mt10 import MT10EnvConfig

    torch.set_num_threads(threads)
    policy, preprocessor, postprocessor = load_policy(checkpoint, "cpu")
    if default_sampler:
        defaults = SkillDiffuserConfig()
        for field in SAMPLING_FIELDS:
            setattr(policy.config, field, getattr(defaults, field))
    image_size = policy.config.image_features[next(iter(policy.config.image_features))].shape[-1]
    env_cfg = MT10EnvConfig(task=task, image_size=image_size, episode_length=episode_length)
    env = env_cfg.create_envs(n_envs=batch_size, use_async_envs=async_envs)[task][0]
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    try:
        env.reset(seed=list(range(batch_size)))  # the renderers are made on the first frames: not timed
        start = time.perf_counter()
        with torch.inference_mode():
            data = rollout(
                env,
                policy,
                env_preprocessor,
                env_postprocessor,
                preprocessor,
                postprocessor,
                seeds=list(range(batch_size)),
            )
        seconds = time.perf_counter() - start
    finally:
        env.close()
    steps = data["action"].shape[1]
    successes = int(data["success"].any(dim=1).sum())
    return 1000 * seconds / (batch_size * steps), steps, successes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--task", default="reach-v3")
    parser.add_argument("--batch_sizes", default="1,4,8")
    parser.add_argument("--episode_length", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--async_envs", action="store_true")
    parser.add_argument("--default_sampler", action="store_true", help="sample with the policy's defaults")
    args = parser.parse_args()
    default_to_headless_gl()  # in os.environ, so the spawned processes below inherit it

    print(
        f"{args.task}, episodes cut at {args.episode_length} steps, {args.threads} torch threads, "
        f"{'async' if args.async_envs else 'sync'} vector envs"
    )
    print("| batch size N | ms per action per env | vs N = 1 | steps | successes |")
    print("|---|---|---|---|---|")
    reference = None
    for batch_size in (int(n) for n in args.batch_sizes.split(",")):
        # A fresh process per batch size: forking async env workers from a process that has
        # already rendered (an EGL context) deadlocks them, and each N should start cold anyway.
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
            cost, steps, successes = pool.submit(
                rollout_cost,
                args.checkpoint,
                args.task,
                batch_size,
                args.episode_length,
                args.async_envs,
                args.default_sampler,
                args.threads,
            ).result()
        reference = reference or cost
        print(
            f"| {batch_size} | {cost:.1f} | {cost / reference:.2f}x | {steps} | {successes}/{batch_size} |", flush=True
        )


if __name__ == "__main__":
    main()
