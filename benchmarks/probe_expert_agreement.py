"""Where does a policy's closed loop part from the scripted expert? On-policy agreement on an MT10 task.

    python benchmarks/probe_expert_agreement.py --checkpoint=RUN/checkpoints/last/pretrained_model --task=reach-v3
    python benchmarks/probe_expert_agreement.py --checkpoint=... --training_data=outputs/bench_learning/data/train
    python benchmarks/probe_expert_agreement.py --checkpoint=... --supersampling=4 --goal_readout=true

Rolls a trained lerobot policy (SkillDiffuser, or any other type, lerobot's diffusion policy included)
out on one MT10 task, observed exactly as `--env.type=mt10` observes it (the benchmark's camera and
rendering), and at every state the policy visits asks metaworld's scripted expert for that task (the
one that made the demos) what it would do there. Per window of env steps it prints how well the
policy's hand motion agrees with the expert's (the cosine of their xyz parts, and their norms) and
the task's own distance `obj_to_target` (for reach, the hand's distance to the goal), the mean gripper
command of each (+1 closes) and how often the fingers hold the object (metaworld's `grasp_success`); per
episode, success and the closest approach. The offline plan quality scores a policy on the demos' states; this
scores it on the states its own actions lead to, which is where a closed loop fails.

With `--goal_readout=true` (a SkillDiffuser trained with `--policy.goal_readout_loss_weight`), every
window also gives the median distance of the goal its read-out estimates from the current frame to the
true goal and to the hand: does the policy's idea of the goal stay on the goal, or follow the hand?
With `--expert_drives=true` the expert's actions are executed instead of the policy's (which is still
asked at every state): agreement and read-out along the demonstrations' own paths, for comparison.

The reset seeds are the benchmark's evaluation seeds (from 100000, as `bench_learning.py` evaluates) by
default; `--training_data=ROOT` takes the seeds of that dataset's own episodes of the task instead
(from its `conversion_report.json`), so that the policy is rolled out on goals it was trained on.
"""

import itertools
import json
import statistics
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.metaworld import TASK_POLICY_MAPPING
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep, TransitionKey, UnnormalizerProcessorStep
from lerobot.processor.converters import create_transition
from lerobot.utils.constants import ACTION, OBS_ENV_STATE
from lerobot.utils.random_utils import set_seed

from lerobot_skilldiffuser.envs.mt10 import MT10EnvConfig
from lerobot_skilldiffuser.envs.mt10_env import GOAL_KEY
from lerobot_skilldiffuser.envs.mt10_rendering import make_env, observe, reset_env
from lerobot_skilldiffuser.envs.mt10_tasks import GOAL_DIM, MAX_EPISODE_STEPS, default_supersampling, instruction

EVAL_SEED = 100_000  # bench_learning.py's first evaluation seed (lerobot-eval --seed)
HAND_MOTION = slice(0, 3)  # the xyz part of a Meta-World action; the 4th is the gripper
GRIPPER = 3  # the gripper command of a Meta-World action (+1 closes)
HAND_POSITION = slice(0, 3)  # the hand's xyz in `agent_pos`; the 4th is the gripper's opening
DISTANCE_KEY = "obj_to_target"  # metaworld's step info: the task's distance to its goal (reach: hand to goal)
GRASP_KEY = "grasp_success"  # metaworld's step info: whether the fingers hold the task's object
TASK_KEY = "task"  # the instruction's key in a policy batch, as lerobot-eval passes it
OBSERVED = ("image", "agent_pos", "goal")  # what an actor is given of each env's `observe` at every step

# An actor maps the current frames (B, S, S, 3) uint8, agent_pos (B, 4) and the task's goals (B, 3) to actions (B, 4).
Actor = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
# A goal estimator maps the current frames (B, S, S, 3) uint8 to goal positions (B, 3), in meters.
GoalEstimator = Callable[[np.ndarray], np.ndarray]


@dataclass
class ProbeConfig:
    checkpoint: Path | None = None
    task: str = "reach-v3"
    image_size: int = 32
    # The rendering the policy was trained on (`skilldiffuser-convert mt10 --multisampling/--supersampling`);
    # unset supersampling: the converter's default (4 at 32 px).
    multisampling: bool = False
    supersampling: int | None = None
    episodes: int = 10
    # A converted MT10 dataset: roll out from its own episodes' seeds of `task` instead of the eval seeds.
    training_data: Path | None = None
    max_steps: int = MAX_EPISODE_STEPS
    # Edges of the windows of env steps the agreement is averaged over.
    windows: list[int] = field(default_factory=lambda: [0, 7, 25, 50, 100, 200, MAX_EPISODE_STEPS])
    seed: int = 0  # the policy's sampling noise
    # Also track the goal that the checkpoint's goal read-out (`goal_readout_loss_weight` > 0) sees.
    goal_readout: bool = False
    # Execute the expert's actions instead of the policy's (the policy is still asked at every state).
    expert_drives: bool = False

    def __post_init__(self):
        if self.checkpoint is None:
            raise ValueError("Give the policy to probe: --checkpoint=RUN/checkpoints/last/pretrained_model")
        if self.task not in TASK_POLICY_MAPPING:
            raise ValueError(f"No scripted expert for task {self.task!r}; metaworld has one for each v3 task.")
        if self.supersampling is None and self.image_size > 0:
            self.supersampling = default_supersampling(self.image_size)
        if min(self.episodes, self.image_size, self.supersampling or 0) < 1 or not 1 <= self.max_steps <= MAX_EPISODE_STEPS:
            raise ValueError(
                f"--episodes, --image_size and --supersampling must be positive, --max_steps in [1, {MAX_EPISODE_STEPS}]."
            )
        if len(self.windows) < 2 or self.windows != sorted(self.windows):
            raise ValueError(f"--windows must be at least two increasing step edges, got {self.windows}.")


@dataclass
class Episode:
    seed: int
    success: bool
    distances: np.ndarray  # (T,) the task's obj_to_target after each action
    policy_motion: np.ndarray  # (T, 3) the policy's hand motion
    expert_motion: np.ndarray  # (T, 3) the expert's hand motion at the same states
    hand: np.ndarray | None = None  # (T, 3) the hand's position the policy acted from
    goal: np.ndarray | None = None  # (3,) the task's goal
    goal_estimates: np.ndarray | None = None  # (T, 3) the goal estimated from the frame the policy acted on
    policy_gripper: np.ndarray | None = None  # (T,) the policy's gripper command
    expert_gripper: np.ndarray | None = None  # (T,) the expert's gripper command at the same states
    grasped: np.ndarray | None = None  # (T,) bool, the object held after each action


def training_seeds(dataset_root: Path, task: str, episodes: int) -> list[int]:
    """The env seeds of the first `episodes` episodes of `task` in a converted MT10 dataset."""
    report_path = dataset_root / "conversion_report.json"
    if not report_path.exists():
        raise FileNotFoundError(f"{report_path} not found: --training_data takes a `skilldiffuser-convert mt10` root.")
    seeds = [episode["seed"] for episode in json.loads(report_path.read_text())["episodes"] if episode["task"] == task]
    if not seeds:
        raise ValueError(f"{dataset_root} holds no episode of {task}.")
    return seeds[:episodes]


def rollouts(
    act: Actor,
    task: str,
    image_size: int,
    seeds: list[int],
    max_steps: int,
    multisampling: bool = False,
    supersampling: int = 1,
    estimate_goal: GoalEstimator | None = None,
    expert_drives: bool = False,
) -> list[Episode]:
    """One episode per seed, all stepped together (the actor sees the whole batch at every step).

    Not lerobot-eval's `rollout`: the expert reads metaworld's raw 39-d observation (the goal and the
    objects), which lerobot's env does not return, so the envs are stepped here directly.

    An episode ends at success or after `max_steps` actions; an ended env is not stepped again, and
    the actor keeps seeing its last frame, so that a batched policy's per-env history stays aligned.
    """
    envs = [make_env(task, image_size, multisampling=multisampling, supersampling=supersampling) for _ in seeds]
    expert = TASK_POLICY_MAPPING[task]()
    raw = [reset_env(env, seed) for env, seed in zip(envs, seeds, strict=True)]
    frames = [observe(env, observation) for env, observation in zip(envs, raw, strict=True)]
    records: list[list[tuple]] = [[] for _ in seeds]
    alive = np.ones(len(seeds), dtype=bool)
    success = np.zeros(len(seeds), dtype=bool)
    with warnings.catch_warnings():
        # Experts warn whenever an action exceeds [-1, 1]; only their direction and size are compared.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        for _ in range(max_steps):
            images, states, goals = (np.stack([getattr(f, key) for f in frames]) for key in OBSERVED)
            estimates = np.full_like(goals, np.nan) if estimate_goal is None else estimate_goal(images)
            actions = act(images, states, goals)
            for i in np.flatnonzero(alive):
                expert_action = np.clip(expert.get_action(raw[i]), -1.0, 1.0)
                executed = expert_action if expert_drives else actions[i]
                raw[i], _, _, _, info = envs[i].step(executed.astype(np.float32))
                records[i].append(
                    (
                        float(info[DISTANCE_KEY]), actions[i, HAND_MOTION], expert_action[HAND_MOTION],
                        states[i, HAND_POSITION], estimates[i], actions[i, GRIPPER], expert_action[GRIPPER],
                        bool(info[GRASP_KEY]),
                    )
                )
                frames[i] = observe(envs[i], raw[i])
                success[i] = bool(info["success"])
                alive[i] = not success[i]
            if not alive.any():
                break
    for env in envs:
        env.close()
    return [
        Episode(
            seed=seed,
            success=bool(success[i]),
            distances=np.array([r[0] for r in records[i]]),
            policy_motion=np.stack([r[1] for r in records[i]]),
            expert_motion=np.stack([r[2] for r in records[i]]),
            hand=np.stack([r[3] for r in records[i]]),
            goal=frames[i].goal,
            goal_estimates=None if estimate_goal is None else np.stack([r[4] for r in records[i]]),
            policy_gripper=np.array([r[5] for r in records[i]]),
            expert_gripper=np.array([r[6] for r in records[i]]),
            grasped=np.array([r[7] for r in records[i]]),
        )
        for i, seed in enumerate(seeds)
    ]


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of (N, 3) motions; 0 where either is zero."""
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.divide((a * b).sum(-1), norms, out=np.zeros_like(norms), where=norms > 0)


def summarize(episodes: list[Episode], windows: list[int]) -> dict:
    """Per window of env steps: agreement with the expert; per probe: success and closest approach."""
    rows = []
    for start, stop in itertools.pairwise(windows):
        running = [e for e in episodes if len(e.distances[start:stop])]
        if not running:
            continue
        distances, policy, expert = (
            np.concatenate([getattr(e, name)[start:stop] for e in running])
            for name in ("distances", "policy_motion", "expert_motion")
        )
        row = {
            "steps": [start, stop],
            "episodes_running": len(running),
            "cosine": float(cosine(policy, expert).mean()),
            "policy_norm": float(np.linalg.norm(policy, axis=-1).mean()),
            "expert_norm": float(np.linalg.norm(expert, axis=-1).mean()),
            "distance": float(distances.mean()),
        }
        if all(e.goal_estimates is not None for e in running):
            estimates = [e.goal_estimates[start:stop] for e in running]  # (T_w, 3) each
            to_goal = [np.linalg.norm(g - e.goal, axis=-1) for g, e in zip(estimates, running, strict=True)]
            to_hand = [np.linalg.norm(g - e.hand[start:stop], axis=-1) for g, e in zip(estimates, running, strict=True)]
            row["readout_to_goal"] = float(np.median(np.concatenate(to_goal)))
            row["readout_to_hand"] = float(np.median(np.concatenate(to_hand)))
        if all(e.grasped is not None for e in running):
            for name in ("policy_gripper", "expert_gripper", "grasped"):
                row[name] = float(np.concatenate([getattr(e, name)[start:stop] for e in running]).mean())
        rows.append(row)
    return {
        "episodes": len(episodes),
        "success_rate": float(np.mean([e.success for e in episodes])),
        "closest_approach_median": statistics.median(float(e.distances.min()) for e in episodes),
        "windows": rows,
    }


def policy_actor(checkpoint: Path, task: str, image_size: int) -> tuple[Actor, Callable[[], None]]:
    """A checkpoint's policy as an actor, with its processors and the mt10 env's; and its reset."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config).eval()
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    # SkillDiffuser says what it reads (not the goal its estimator learned); other policies read every input feature.
    read_keys = getattr(config, "observation_keys", config.input_features)
    reads_goal = OBS_ENV_STATE in read_keys
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(
        MT10EnvConfig(task=task, image_size=image_size, goal_state=reads_goal), config
    )
    text = instruction(task, "paper")

    @torch.no_grad()
    def act(images: np.ndarray, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        raw = {"pixels": images, "agent_pos": states} | ({GOAL_KEY: goals} if reads_goal else {})
        observation = preprocess_observation(raw)
        batch = env_preprocessor({**observation, TASK_KEY: [text] * len(images)})
        action = postprocessor(policy.select_action(preprocessor(batch)))
        return env_postprocessor({ACTION: action})[ACTION].cpu().numpy()

    return act, policy.reset


def format_report(summary: dict, task: str, seeds_from: str, expert_drives: bool = False) -> str:
    driver = ", the expert's actions executed" if expert_drives else ""
    headline = (
        f"{task}, {summary['episodes']} episodes from {seeds_from}{driver}: "
        f"success {100 * summary['success_rate']:.0f}%, "
        f"median closest approach ({DISTANCE_KEY}) {summary['closest_approach_median']:.3f}"
    )
    readout = all("readout_to_goal" in row for row in summary["windows"])
    readout_columns = " read-out to goal (median) | read-out to hand (median) |" if readout else ""
    gripper = all("grasped" in row for row in summary["windows"])
    gripper_columns = " policy gripper | expert gripper | object held |" if gripper else ""
    lines = [
        headline,
        "",
        "| env steps | episodes running | cosine to the expert's motion | policy norm | expert norm | distance |"
        + readout_columns + gripper_columns,
        "|---|---|---|---|---|---|" + "---|---|" * readout + "---|---|---|" * gripper,
    ]
    for row in summary["windows"]:
        lines.append(
            f"| {row['steps'][0]}-{row['steps'][1]} | {row['episodes_running']} | {row['cosine']:.2f} | "
            f"{row['policy_norm']:.2f} | {row['expert_norm']:.2f} | {row['distance']:.3f} |"
            + (f" {row['readout_to_goal']:.3f} | {row['readout_to_hand']:.3f} |" if readout else "")
            + (
                f" {row['policy_gripper']:.2f} | {row['expert_gripper']:.2f} | {row['grasped']:.0%} |"
                if gripper
                else ""
            )
        )
    return "\n".join(lines)


def goal_readout_estimator(checkpoint: Path) -> GoalEstimator:
    """The goal in meters that a SkillDiffuser checkpoint reads from a frame: its environment-state
    estimator's estimate (`estimate_env_state`), else its goal read-out of the frame's latent state.

    The read-out is trained on the latents of the trained (not the EMA) encoder, so it reads those;
    either output is the normalized `observation.environment_state`, unnormalized with the checkpoint's stats,
    whose first values are the goal (an object's position follows them with `skilldiffuser-convert --object_state`).
    """
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config).eval()
    model = getattr(policy, "model", None)
    estimator = getattr(model, "env_state_estimator", None)
    head = getattr(model, "goal_readout_head", None)
    if estimator is None and head is None:
        raise ValueError(
            f"{checkpoint} reads no goal: train it with --policy.goal_readout_loss_weight > 0 or "
            "--policy.estimate_env_state=true."
        )
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    normalizer = next(step for step in preprocessor.steps if isinstance(step, NormalizerProcessorStep))
    unnormalizer = UnnormalizerProcessorStep(
        features={OBS_ENV_STATE: config.input_features[OBS_ENV_STATE]},
        norm_map=config.normalization_mapping,
        stats=normalizer.stats,
    )
    (image_key,) = config.image_features

    @torch.no_grad()
    def estimate(images: np.ndarray) -> np.ndarray:
        frames = torch.from_numpy(images).permute(0, 3, 1, 2).float()[:, None] / 255  # (B, 1, 3, S, S)
        if estimator is not None:
            goals = estimator({image_key: frames[:, 0]})  # (B, env_dim)
        else:
            goals = head(model.to_latent(model.encode_states({image_key: frames}))[:, 0])
        transition = create_transition(observation={OBS_ENV_STATE: goals})
        return unnormalizer(transition)[TransitionKey.OBSERVATION][OBS_ENV_STATE].numpy()[:, :GOAL_DIM]

    return estimate


@draccus.wrap()
def main(cfg: ProbeConfig) -> None:
    torch.set_num_threads(1)
    if cfg.training_data is not None:
        seeds, seeds_from = training_seeds(cfg.training_data, cfg.task, cfg.episodes), "the training data's seeds"
    else:
        seeds, seeds_from = [EVAL_SEED + i for i in range(cfg.episodes)], f"eval seeds {EVAL_SEED}+"
    act, reset = policy_actor(cfg.checkpoint, cfg.task, cfg.image_size)
    set_seed(cfg.seed)
    reset()
    estimate_goal = goal_readout_estimator(cfg.checkpoint) if cfg.goal_readout else None
    episodes = rollouts(
        act, cfg.task, cfg.image_size, seeds, cfg.max_steps, cfg.multisampling, cfg.supersampling, estimate_goal,
        cfg.expert_drives,
    )
    summary = summarize(episodes, cfg.windows)
    print(format_report(summary, cfg.task, seeds_from, cfg.expert_drives))


if __name__ == "__main__":
    main()
