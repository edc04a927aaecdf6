"""LOReL's tasks, success tests, instructions and evaluation suites.

Pure Python: no MuJoCo, so that the lerobot config can import it at plugin-import time.
"""

import math
from dataclasses import dataclass

import numpy as np

from .data_format import (
    BLACK_MUG_X,
    BLACK_MUG_Y,
    DRAWER,
    EPISODE_LENGTH,
    FAUCET,
    MUG_CENTER,
    WHITE_MUG_X,
    WHITE_MUG_Y,
)

# LOReL: mugs and drawer must move more than 2 cm, the faucet more than pi/10.
MOVE_THRESHOLD = 0.02
TURN_THRESHOLD = math.pi / 10
COMPOSITION_EPISODE_LENGTH = 40

MUG_AXES = {"white": (WHITE_MUG_X, WHITE_MUG_Y), "black": (BLACK_MUG_X, BLACK_MUG_Y)}
# In cam0, "left" is world +x, "right" -x, "down" +y, "up" -y.
MUG_DIRECTIONS = {"left": (0, 1), "right": (0, -1), "down": (1, 1), "up": (1, -1)}


@dataclass(frozen=True)
class Goal:
    """A change of one qpos coordinate from `init`, in a direction, by more than a threshold."""

    index: int
    sign: int  # +1: q[index] must grow, -1: shrink
    threshold: float

    def achieved(self, init: np.ndarray, qpos: np.ndarray) -> bool:
        return bool(self.sign * (qpos[self.index] - init[self.index]) > self.threshold)


def _mug_goals() -> dict[str, Goal]:
    goals = {}
    for mug, axes in MUG_AXES.items():
        for direction, (axis, sign) in MUG_DIRECTIONS.items():
            goals[f"move {mug} mug {direction}"] = Goal(axes[axis], sign, MOVE_THRESHOLD)
    return goals


# Every labelled clause, with the test that both the labeller and the success check use.
GOALS: dict[str, Goal] = {
    "close drawer": Goal(DRAWER, +1, MOVE_THRESHOLD),
    "open drawer": Goal(DRAWER, -1, MOVE_THRESHOLD),
    "turn faucet left": Goal(FAUCET, +1, TURN_THRESHOLD),
    "turn faucet right": Goal(FAUCET, -1, TURN_THRESHOLD),
    **_mug_goals(),
}

# The 6 evaluation tasks (named by their seen instruction) and their evaluation resets: which
# qpos coordinates the reset redraws, and the hand position.
TASKS = (
    "close drawer",
    "open drawer",
    "turn faucet left",
    "turn faucet right",
    "move black mug right",
    "move white mug down",
)
DRAWER_HAND = (0.0, 0.45, 0.1)
MUG_HAND = (-0.1, 0.55, 0.1)


@dataclass(frozen=True)
class Reset:
    """An evaluation reset edit: q[index] = U(low, high) for each range, then the hand warm-up."""

    ranges: tuple[tuple[int, float, float], ...]
    hand: tuple[float, float, float]


# Mug edits: MUG_CENTER + U(+-0.05) per axis.
MUG_EDIT_HALF_WIDTH = 0.05


def _mug_reset(mug: str) -> Reset:
    x, y = MUG_AXES[mug]
    (cx, cy), half = MUG_CENTER, MUG_EDIT_HALF_WIDTH
    return Reset(((x, cx - half, cx + half), (y, cy - half, cy + half)), MUG_HAND)


RESETS: dict[str, Reset] = {
    "open drawer": Reset(((DRAWER, -0.05, 0.0),), DRAWER_HAND),
    "close drawer": Reset(((DRAWER, -0.15, -0.05),), DRAWER_HAND),
    "turn faucet left": Reset(((FAUCET, -math.pi / 5, math.pi / 5),), DRAWER_HAND),
    "turn faucet right": Reset(((FAUCET, -math.pi / 5, math.pi / 5),), DRAWER_HAND),
    "move black mug right": _mug_reset("black"),
    "move white mug down": _mug_reset("white"),
    # The two mug sub-goals of the composition tasks reset their mug like the mug tasks.
    "move white mug right": _mug_reset("white"),
    "move black mug down": _mug_reset("black"),
}

# The 77 instructions: per task, the seen phrasing, the unseen verb / noun / both, then the
# human phrasings (duplicates are in the original and kept).
PHRASINGS: dict[str, tuple[tuple[str, str, str, str], tuple[str, ...]]] = {
    "close drawer": (
        ("close drawer", "shut drawer", "close container", "shut container"),
        (
            "push the drawer shut", "push the drawer", "shut the drawer", "shut drawer",
            "slide the drawer closed", "shut the drawer", "shut the dresser", "shut the drawer.",
            "shut the cupboard",
        ),
    ),
    "open drawer": (
        ("open drawer", "pull drawer", "open container", "pull container"),
        (
            "pull the drawer open", "pull the handle", "pull the drawer handle", "pull the drawer open",
            "pull open the drawer", "open the dresser", "pull the drawer", "unclose the cabinet",
        ),
    ),
    "turn faucet left": (
        ("turn faucet left", "rotate faucet left", "turn tap left", "rotate tap left"),
        (
            "rotate the tap counterclockwise", "turn faucet away from camera", "rotate nozzle left",
            "faucet counterclockwise", "rotate the faucet left", "turn the faucet to the left",
            "rotate handle to the left", "turn faucet counterclockwise", "spin nozzle left",
        ),
    ),
    "turn faucet right": (
        ("turn faucet right", "rotate faucet right", "turn tap right", "rotate tap right"),
        (
            "rotate tap clockwise", "turn faucet towards camera", "rotate nozzle right", "faucet clockwise",
            "rotate the faucet right", "turn the faucet to the right", "rotate handle rightward",
            "turn faucet clockwise", "twirl valve right",
        ),
    ),
    "move black mug right": (
        ("move black mug right", "push black mug right", "move dark cup right", "push dark cup right"),
        (
            "translate the black cup to the right", "move black mug away from drawer", "push black cup right",
            "black mug right", "slide the black mug right", "move the dark mug to the right",
            "push black cup right", "move black mug right.", "shift dark cup right",
        ),
    ),
    "move white mug down": (
        ("move white mug down", "push white mug down", "move light cup down", "push light cup down"),
        (
            "translate the white cup down", "move white mug closer to the faucet", "bring white cup down",
            "white mug down", "push the white mug down and left", "move the lighter mug down",
            "shift white mug down", "pull white mug to the front.", "reposition white glass down",
        ),
    ),
}  # fmt: skip

# The 12 composition tasks (Table 7) and their sub-goals, in instruction order.
COMPOSITIONS: dict[str, tuple[str, ...]] = {
    "open drawer and move black mug right": ("open drawer", "move black mug right"),
    "pull the handle and move black mug down": ("open drawer", "move black mug down"),
    "move white mug right": ("move white mug right",),
    "move black mug down": ("move black mug down",),
    "close drawer and turn faucet right": ("close drawer", "turn faucet right"),
    "close drawer and turn faucet left": ("close drawer", "turn faucet left"),
    "turn faucet left and move white mug down": ("turn faucet left", "move white mug down"),
    "turn faucet right and close drawer": ("turn faucet right", "close drawer"),
    "move white mug down and turn faucet left": ("move white mug down", "turn faucet left"),
    "close the drawer, turn the faucet left and move black mug right": (
        "close drawer",
        "turn faucet left",
        "move black mug right",
    ),
    "open drawer and turn faucet counterclockwise": ("open drawer", "turn faucet left"),
    "slide the drawer closed and then shift white mug down": ("close drawer", "move white mug down"),
}

REPHRASAL_SUITES = ("seen", "unseen_verb", "unseen_noun", "unseen_both")
HUMAN_SUITE = "human"
ALL_SUITE = "all"
COMPOSITION_SUITE = "composition"
INSTRUCTION_SUITES = (*REPHRASAL_SUITES, HUMAN_SUITE)
SUITES = (*INSTRUCTION_SUITES, ALL_SUITE, COMPOSITION_SUITE)
DEFAULT_SUITE = "seen"


@dataclass(frozen=True)
class EvalTask:
    """One lerobot task: an instruction, the sub-goals that must all hold, and its episode limit."""

    instruction: str
    goals: tuple[str, ...]  # keys of GOALS; their resets are applied in order
    episode_length: int

    def achieved(self, init: np.ndarray, qpos: np.ndarray) -> bool:
        return all(GOALS[goal].achieved(init, qpos) for goal in self.goals)


def suite_tasks(suite: str) -> list[EvalTask]:
    """The tasks of one suite of SUITES except "all", in the reference's order."""
    if suite == COMPOSITION_SUITE:
        return [EvalTask(text, goals, COMPOSITION_EPISODE_LENGTH) for text, goals in COMPOSITIONS.items()]
    tasks = []
    for task, (rephrasals, human) in PHRASINGS.items():
        texts = human if suite == HUMAN_SUITE else (rephrasals[REPHRASAL_SUITES.index(suite)],)
        tasks.extend(EvalTask(text, (task,), EPISODE_LENGTH) for text in texts)
    return tasks


def parse_suites(spec: str) -> dict[str, list[EvalTask]]:
    """`--env.task` to {task group: tasks}; each task becomes one lerobot task of its group.

    The group is the suite an instruction belongs to: `all` gives the five instruction suites as
    five groups (77 tasks), so one run reports the paper's per-suite numbers. A comma list may mix
    suite names and instruction strings (the 6 task names are their seen instructions); an
    instruction is grouped under the first suite that contains it.
    """
    groups: dict[str, list[EvalTask]] = {}
    for item in (part.strip() for part in spec.split(",")):
        if item == ALL_SUITE:
            for suite in INSTRUCTION_SUITES:
                groups.setdefault(suite, []).extend(suite_tasks(suite))
        elif item in SUITES:
            groups.setdefault(item, []).extend(suite_tasks(item))
        else:
            suite, task = _find_instruction(item)
            groups.setdefault(suite, []).append(task)
    return groups


def _find_instruction(text: str) -> tuple[str, EvalTask]:
    for suite in (*INSTRUCTION_SUITES, COMPOSITION_SUITE):
        for task in suite_tasks(suite):
            if task.instruction == text:
                return suite, task
    raise ValueError(
        f"Unknown LOReL suite or instruction {text!r}: expected one of {SUITES}, "
        "one of their instructions (PHRASINGS and COMPOSITIONS in lerobot_skilldiffuser/envs/lorel/tasks.py), "
        "or a comma list of them"
    )
