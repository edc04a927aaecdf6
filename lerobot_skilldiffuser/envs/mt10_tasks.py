"""The MT10 tasks and their instructions, shared by the MT10 converter and the `mt10` eval env.

Light on purpose (no metaworld, torch or lerobot import): lerobot imports the plugin, and with
it this module, at the start of every `lerobot-train` and `lerobot-eval`.
"""

import json
from functools import cache
from importlib.resources import files
from typing import Literal

Instructions = Literal["paper", "lerobot"]

# metaworld 3's MT10 benchmark (`metaworld.env_dict.MT10_V3`), in its order.
MT10_TASKS = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
# SkillDiffuser's instructions for MT10 (its Table 8).
PAPER_INSTRUCTIONS = {
    "window-close-v3": "push and close a window",
    "window-open-v3": "push and open a window",
    "door-open-v3": "open a door with a revolving joint",
    "peg-insert-side-v3": "insert a peg sideways to the goal point",
    "drawer-open-v3": "open a drawer",
    "pick-place-v3": "pick a puck, and place the puck to the goal",
    "reach-v3": "reach the goal point",
    "button-press-topdown-v3": "press the button from the top",
    "push-v3": "push the puck to the goal point",
    "drawer-close-v3": "push and close a drawer",
}
# Meta-World's control rate: 1 / (frame_skip 5 x timestep 0.0025 s).
FPS = 80
MAX_EPISODE_STEPS = 500  # metaworld refuses to step further
AGENT_POS_DIM = 4  # hand x, y, z, gripper opening
ACTION_DIM = 4  # hand dx, dy, dz, gripper
# The task's goal position (x, y, z) in Meta-World's 39-d observation, its last 3 values. MT10's
# observations carry it; the frames show it only as a 2 cm marker, or not at all (drawer, button).
GOAL_SLICE = slice(36, 39)
GOAL_DIM = 3
# The position (x, y, z) of the task's object (puck, peg, handle, button) in that observation, after agent_pos.
OBJECT_SLICE = slice(4, 7)
OBJECT_DIM = 3


def environment_state_dim(object_state: bool) -> int:
    """The size of an observed `environment_state`: the goal, then with `object_state` the object's position."""
    return GOAL_DIM + (OBJECT_DIM if object_state else 0)


# Unless told otherwise, the converter and the env draw every frame at the largest multiple of its size
# up to this many pixels and average it down: 4x at 32 px, where the goal marker covers less than a
# pixel; a policy that estimates the goal from frames places it better then (benchmarks/LEARNING.md).
SUPERSAMPLED_RENDER_SIZE = 128


def default_supersampling(image_size: int) -> int:
    """The supersampling factor of `image_size`-pixel frames when none is given: 4 at 32 px, 1 from 65 px on."""
    return max(1, SUPERSAMPLED_RENDER_SIZE // image_size)


@cache
def lerobot_task_descriptions() -> dict[str, str]:
    """lerobot's own descriptions (what `lerobot-eval --env.type=metaworld` feeds), from its config file."""
    config = json.loads(files("lerobot.envs").joinpath("metaworld_config.json").read_text())
    return config["TASK_DESCRIPTIONS"]


def instruction(task: str, instructions: Instructions) -> str:
    return PAPER_INSTRUCTIONS[task] if instructions == "paper" else lerobot_task_descriptions()[task]


def parse_tasks(spec: str, all_keyword: str) -> list[str]:
    """`all_keyword` for the ten tasks, or a comma list of them (duplicates dropped, order kept)."""
    if spec == all_keyword:
        return list(MT10_TASKS)
    names = [name.strip() for name in spec.split(",") if name.strip()]
    unknown = [name for name in names if name not in MT10_TASKS]
    if unknown or not names:
        raise ValueError(
            f"unknown MT10 task(s) {unknown or spec!r}; expected {all_keyword} or a comma-separated list"
            f" of {', '.join(MT10_TASKS)}"
        )
    return list(dict.fromkeys(names))
