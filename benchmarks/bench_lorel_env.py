"""Rendering speed and reset robustness of the rebuilt LOReL env (`--env.type=lorel`).

    MUJOCO_GL=egl python benchmarks/bench_lorel_env.py --seeds=100 --steps=200

Prints, as markdown tables:
- env steps/s (physics + one 64x64 cam0 frame) with the shadow map and multisampling (the
  original's look) and without them (`fast_rendering`), and physics alone;
- reset statistics over `--seeds` seeds, for the collection reset and every evaluation task, for
  our reset and for the original procedure (warm-up with contacts, objects drawn once): how far
  objects drift from where the reset put them, how often the drawer leaves its sampled range,
  how often a mug ends interpenetrating something, and the hand's position and tilt error.
"""

import argparse
import math
import time

import mujoco
import numpy as np

from lerobot_skilldiffuser.envs.lorel.env import (
    COLLECTION_RANGES,
    FRAME_SKIP,
    HAND_QUAT,
    OBJECT_BODIES,
    OPEN_CTRL,
    WARM_UP_ROUNDS,
    LorelEnv,
)
from lerobot_skilldiffuser.envs.lorel.tasks import DRAWER, TASKS, suite_tasks

OBJECTS = slice(9, 15)
DRIFT_TOLERANCE = 0.005  # m or rad: an object "moved" during the reset
PENETRATION = -0.001  # m: a contact deeper than this is an interpenetration


class RecordingEnv(LorelEnv):
    """Our env, recording the object qpos each time the reset places the objects."""

    def _place_objects(self, ranges, redraw_only=False):
        super()._place_objects(ranges, redraw_only)
        self.placed = self.data.qpos[OBJECTS].copy()
        self.placed_ranges = ranges


class OriginalResetEnv(RecordingEnv):
    """The original procedure: the warm-up keeps contacts on, objects are drawn once."""

    def _warm_up(self, hand):
        self.before_warm_up = self.data.qpos[OBJECTS].copy()  # the evaluation edit's placement
        for _ in range(WARM_UP_ROUNDS):
            self.data.mocap_pos[0] = hand
            self.data.mocap_quat[0] = HAND_QUAT
            self._run(FRAME_SKIP, ctrl=OPEN_CTRL)

    def _place_objects(self, ranges, redraw_only=False):
        if not redraw_only:
            for indices in OBJECT_BODIES.values():
                for index in indices:
                    self.data.qpos[index] = self.np_random.uniform(*ranges[index])
                    self.data.qvel[index] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.placed = self.before_warm_up if redraw_only else self.data.qpos[OBJECTS].copy()
        self.placed_ranges = ranges


def steps_per_second(fast_rendering: bool, steps: int) -> float:
    env = LorelEnv(fast_rendering=fast_rendering)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(env.action_space.sample())
    seconds = time.perf_counter() - start
    env.close()
    return steps / seconds


def physics_steps_per_second(steps: int) -> float:
    env = LorelEnv()
    env.reset(seed=0)
    start = time.perf_counter()
    mujoco.mj_step(env.model, env.data, nstep=steps * FRAME_SKIP)
    return steps / (time.perf_counter() - start)


def hand_tilt_degrees(env: LorelEnv) -> float:
    dot = abs(float(np.dot(env.data.body("hand").xquat, HAND_QUAT)))
    return math.degrees(2 * math.acos(min(dot, 1.0)))


def deepest_mug_contact(env: LorelEnv) -> float:
    mug_roots = {env.model.body(name).id for name in ("mug_root", "mug2_root")}
    roots = env.model.body_rootid[env.model.geom_bodyid]
    depths = [
        contact.dist
        for contact in env.data.contact[: env.data.ncon]
        if roots[contact.geom1] != roots[contact.geom2] and {roots[contact.geom1], roots[contact.geom2]} & mug_roots
    ]
    return min(depths, default=0.0)


def reset_statistics(env_class: type, task_name: str | None, seeds: int) -> dict[str, float]:
    task = next(t for t in suite_tasks("seen") if t.instruction == task_name) if task_name else None
    env = env_class(task=task)
    drift, moved, drawer_out, penetrated, hand_error, tilt, seconds = [], 0, 0, 0, [], [], 0.0
    for seed in range(seeds):
        start = time.perf_counter()
        env.reset(seed=seed)
        seconds += time.perf_counter() - start
        change = np.abs(env.data.qpos[OBJECTS] - env.placed)
        drift.append(change.max())
        moved += change.max() > DRIFT_TOLERANCE
        low, high = env.placed_ranges.get(DRAWER, COLLECTION_RANGES[DRAWER])
        drawer_out += not low - DRIFT_TOLERANCE <= env.data.qpos[DRAWER] <= high + DRIFT_TOLERANCE
        penetrated += deepest_mug_contact(env) < PENETRATION
        hand_error.append(np.linalg.norm(env.data.body("hand").xpos - env.data.mocap_pos[0]))
        tilt.append(hand_tilt_degrees(env))
    env.close()
    return {
        "objects moved %": 100 * moved / seeds,
        "max drift": float(np.max(drift)),
        "drawer out of range %": 100 * drawer_out / seeds,
        "mug interpenetrating %": 100 * penetrated / seeds,
        "hand error mm (max)": 1000 * float(np.max(hand_error)),
        "hand tilt deg (mean/max)": f"{np.mean(tilt):.1f}/{np.max(tilt):.1f}",
        "reset s": seconds / seeds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=100, help="resets per row of the reset table (0: no table)")
    parser.add_argument("--steps", type=int, default=200, help="env steps per speed measurement")
    args = parser.parse_args()

    print("| rendering | env steps/s |\n|---|---|")
    print(f"| shadows + 4x multisampling | {steps_per_second(False, args.steps):.1f} |")
    print(f"| fast (no shadows, no multisampling) | {steps_per_second(True, args.steps):.1f} |")
    print(f"| physics only (5 substeps) | {physics_steps_per_second(args.steps * 10):.0f} |")

    if args.seeds < 1:
        return
    rows = [(name, env_class) for name in (None, *TASKS) for env_class in (RecordingEnv, OriginalResetEnv)]
    header = None
    for name, env_class in rows:
        stats = reset_statistics(env_class, name, args.seeds)
        if header is None:
            header = list(stats)
            print(f"\n{args.seeds} seeds per row.\n\n| reset | procedure | {' | '.join(header)} |")
            print("|" + "---|" * (len(header) + 2))
        procedure = "ours" if env_class is RecordingEnv else "original"
        values = " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in stats.values())
        print(f"| {name or 'collection'} | {procedure} | {values} |")


if __name__ == "__main__":
    main()
