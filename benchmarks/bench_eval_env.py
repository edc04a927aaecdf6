"""Evaluation env speed: lerobot's Meta-World env against our `mt10` env, measured in one run.

    MUJOCO_GL=egl python benchmarks/bench_eval_env.py [--task=reach-v3] [--steps=50]

Steps each env with zero actions and prints the env steps per second (each step renders the
observation frame) and the ratios against lerobot's env. Our env is timed at lerobot's 480x480
with and without fast rendering (no shadow map, no multisampling), with fast rendering at the
converter's default 128x128 and at the CPU configs' 32x32, and at 32x32 with fast rendering that
keeps the multisampling (`--env.multisampling=true`) or averages 128x128 frames down
(`--env.supersampling=4`), so that the effect of each choice shows.

Then a step of an episode that lerobot-eval records as a video (the first 10 of each task): the
step, then the env's `render()` for the video frame. Our envs give the observation's frame again
(`lerobot_skilldiffuser.envs.frame_cache`); the baseline, measured in the same run, draws it anew,
as they did before.
"""

import argparse
import os
import time

import numpy as np
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env

from lerobot_skilldiffuser.envs.gl import default_to_headless_gl


def steps_per_second(env_cfg: EnvConfig, steps: int, video_frame: str | None = None) -> float:
    """Env steps per second; after each step `video_frame` "given" calls the env's `render()`, as
    lerobot-eval does for a video (our envs give the observation's frame again), "drawn" draws the
    frame anew (as our envs did before), None: no video frame."""
    vec_env = next(iter(make_env(env_cfg, n_envs=1).values()))[0]
    env = vec_env.envs[0]
    # Looked up lazily: lerobot's own env has no `_draw`.
    render = {None: lambda: None, "given": lambda: env.render(), "drawn": lambda: env._draw()}[video_frame]
    action = np.zeros(vec_env.action_space.shape, dtype=np.float32)
    vec_env.reset(seed=0)
    vec_env.step(action)  # the renderer is created on the first frames
    start = time.perf_counter()
    for _ in range(steps):
        vec_env.step(action)
        render()
    rate = steps / (time.perf_counter() - start)
    vec_env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach-v3")
    parser.add_argument("--steps", type=int, default=50)
    args = parser.parse_args()
    default_to_headless_gl()
    import lerobot_skilldiffuser  # noqa: F401  (registers --env.type=mt10)

    metaworld = EnvConfig.get_choice_class("metaworld")
    mt10 = EnvConfig.get_choice_class("mt10")
    variants = {
        "lerobot metaworld, 480x480, shadows + 4x MSAA": metaworld(task=args.task),
        "mt10, 480x480, shadows + 4x MSAA": mt10(task=args.task, image_size=480, fast_rendering=False),
        "mt10, 480x480, fast rendering": mt10(task=args.task, image_size=480),
        "mt10, 128x128, fast rendering (default)": mt10(task=args.task, image_size=128),
        "mt10, 32x32, fast rendering": mt10(task=args.task, image_size=32),
        "mt10, 32x32, fast rendering + 4x MSAA": mt10(task=args.task, image_size=32, multisampling=True),
        "mt10, 32x32, fast rendering, 4x supersampling": mt10(task=args.task, image_size=32, supersampling=4),
    }
    print(f"task {args.task}, {args.steps} steps per env, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    baseline = None
    for name, env_cfg in variants.items():
        rate = steps_per_second(env_cfg, args.steps)
        baseline = baseline or rate
        print(f"{name:48s} {rate:7.1f} steps/s  ({rate / baseline:.1f}x lerobot's env)")

    print("\nrecorded episodes: a video frame after each step")
    recorded = {
        "mt10, 32x32, fast rendering": mt10(task=args.task, image_size=32),
        "lorel (64x64), fast rendering": EnvConfig.get_choice_class("lorel")(task="close drawer", fast_rendering=True),
    }
    for name, env_cfg in recorded.items():
        rates = {mode: steps_per_second(env_cfg, args.steps, mode) for mode in (None, "drawn", "given")}
        print(
            f"{name:32s} no video {rates[None]:6.1f} steps/s, frame drawn again {rates['drawn']:6.1f}, "
            f"the observation's {rates['given']:6.1f} ({rates['given'] / rates['drawn']:.2f}x drawn again)"
        )


if __name__ == "__main__":
    main()
