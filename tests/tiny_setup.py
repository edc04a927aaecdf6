"""Tiny, fully local building blocks for the policy tests: text encoder, config, dataset."""

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_ENV_STATE
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from transformers import AutoTokenizer, BertConfig, BertModel

from lerobot_skilldiffuser.configuration_skilldiffuser import SkillDiffuserConfig
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.processor_skilldiffuser import make_skilldiffuser_pre_post_processors
from lerobot_skilldiffuser.text_encoder import resolve_text_encoder_path

PACKAGED_ENCODER = "sentence-transformers/all-MiniLM-L6-v2"
IMAGE_KEY = "observation.image"
IMAGE_SHAPE = (3, 24, 24)
STATE_DIM = 4
ACTION_DIM = 3
TASKS = ("open drawer", "turn faucet left")
TRAIN_STEPS = 3
REPO_ID = "someone/skilldiffuser-tiny"  # a Hub repo id that tests load offline from a local cache
HUB_REVISION = "0123456789abcdef0123456789abcdef01234567"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
LEROBOT_TRAIN = shutil.which("lerobot-train", path=os.path.dirname(sys.executable))

# Overrides that make every module tiny while keeping its structure.
TINY_POLICY_OVERRIDES = {
    "horizon": 4,
    "replan_every": 3,
    "image_size": 16,
    "image_encoder_channels": (8, 8, 16, 16),
    "image_encoder_mlp_dims": (32,),
    "hidden_dim": 32,
    "skill_predictor_heads": 2,
    "skill_predictor_mlp_dim": 64,
    "num_skills": 4,
    "skill_code_dim": 8,
    "unet_dim": 16,
    "unet_dim_mults": (1, 2),
    "unet_n_groups": 4,
    "condition_mlp_dim": 32,
    "num_train_timesteps": 10,
    "inverse_dynamics_hidden_dims": (32,),
    "planner_ema_update_every": 1,
    "planner_ema_start_step": 2,
}


def make_tiny_text_encoder(directory: Path) -> Path:
    """A randomly initialised 1-layer BERT with the packaged MiniLM tokenizer, saved to `directory`."""
    tokenizer = AutoTokenizer.from_pretrained(resolve_text_encoder_path(PACKAGED_ENCODER))
    config = BertConfig(
        vocab_size=tokenizer.vocab_size,
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        max_position_embeddings=64,
    )
    BertModel(config).save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    return directory


def tiny_config(text_encoder: Path, **overrides) -> SkillDiffuserConfig:
    return SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=str(text_encoder),
        input_features={
            IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **{**TINY_POLICY_OVERRIDES, **overrides},
    )


def tiny_policy_cli_args(text_encoder: Path) -> list[str]:
    """The same tiny overrides as `--policy.*` flags for lerobot's CLIs."""
    args = [f"--policy.text_encoder_name={text_encoder}"]
    for key, value in TINY_POLICY_OVERRIDES.items():
        value = "[" + ",".join(map(str, value)) + "]" if isinstance(value, tuple) else value
        args.append(f"--policy.{key}={value}")
    return args


def make_tiny_dataset(
    root: Path,
    repo_id: str = "local/tiny",
    episodes: int = 4,
    frames: int = 10,
    with_camera: bool = True,
    tasks: tuple[str, ...] = TASKS,
    env_state_dim: int | None = None,
) -> Path:
    """A LeRobotDataset v3 with a camera (unless not `with_camera`), a state, an action and `tasks` in turn;
    with `env_state_dim`, also an `observation.environment_state`, constant over each episode (as MT10's goal)."""
    channels, height, width = IMAGE_SHAPE
    features = {
        IMAGE_KEY: {"dtype": "image", "shape": (height, width, channels), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if not with_camera:
        del features[IMAGE_KEY]
    if env_state_dim is not None:
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (env_state_dim,), "names": None}
    dataset = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(episodes):
        env_state = rng.uniform(-1, 1, env_state_dim or 0).astype(np.float32)
        for _ in range(frames):
            frame = {
                IMAGE_KEY: rng.integers(0, 256, (height, width, channels), dtype=np.uint8),
                "observation.state": rng.standard_normal(STATE_DIM).astype(np.float32),
                "action": rng.uniform(-1, 1, ACTION_DIM).astype(np.float32),
                "task": tasks[episode % len(tasks)],
                OBS_ENV_STATE: env_state,
            }
            dataset.add_frame({key: value for key, value in frame.items() if key in features or key == "task"})
        dataset.save_episode()
    dataset.finalize()
    return root


def run_command(args: list[str], env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a command offline; fail the test with the end of its output if it fails."""
    full_env = {**os.environ, "HF_HUB_OFFLINE": "1", **(env or {})}
    result = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=full_env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def lerobot_train_args(
    dataset: Path,
    output_dir: Path,
    steps: int = TRAIN_STEPS,
    repo_id: str = "local/tiny",
    batch_size: int = 4,
    save_freq: int | None = None,
) -> list[str]:
    """Flags of a short CPU lerobot-train run on a small dataset (one checkpoint at the end unless
    `save_freq`), without the policy choice."""
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--save_freq={save_freq or steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        "--wandb.enable=false",
    ]


def train_tiny_checkpoint(root: Path, text_encoder: Path) -> dict[str, Path]:
    """Train the tiny policy with the real lerobot-train; return the dataset and checkpoint dirs."""
    dataset = make_tiny_dataset(root / "dataset")
    output_dir = root / "train"
    run_command(
        [
            LEROBOT_TRAIN,
            "--policy.type=skilldiffuser",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            *lerobot_train_args(dataset, output_dir),
            *tiny_policy_cli_args(text_encoder),
        ]
    )
    checkpoint = output_dir / "checkpoints" / f"{TRAIN_STEPS:06d}" / "pretrained_model"
    return {"dataset": dataset, "checkpoint": checkpoint, "output_dir": output_dir}


def populate_hub_cache(hf_home: Path, repo_id: str, checkpoint: Path) -> None:
    """Lay out `checkpoint` the way huggingface_hub caches a downloaded model repo."""
    repo_dir = hf_home / "hub" / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(checkpoint, repo_dir / "snapshots" / HUB_REVISION)
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(HUB_REVISION)


def untrained_env_policy(
    text_encoder: Path,
    image_size: int,
    state_dim: int,
    action_dim: int,
    goal_dim: int | None = None,
    goal_readout: bool = False,
    goal_range: tuple[float, float] = (-1.0, 1.0),
    estimate_goal: bool = False,
) -> tuple:
    """A tiny untrained SkillDiffuser for an env's features, with processors on [-1, 1] stats.

    With `goal_dim`, it also reads `observation.environment_state` (`use_env_state`), or with
    `goal_readout` only reads it out (`goal_readout_loss_weight=1`), or with `estimate_goal` embeds
    its estimate from the episode's first frame (`estimate_env_state`); its stats span `goal_range`.
    Returns (policy in eval mode, preprocessor, postprocessor).
    """
    torch.manual_seed(0)
    dims = {"observation.state": state_dim, "action": action_dim}
    input_features = {
        IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
    }
    if goal_dim is not None:
        input_features[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (goal_dim,))
        dims[OBS_ENV_STATE] = goal_dim
    config = SkillDiffuserConfig(
        device="cpu",
        text_encoder_name=str(text_encoder),
        input_features=input_features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        **TINY_POLICY_OVERRIDES,
        use_env_state=goal_dim is not None and not goal_readout,
        goal_readout_loss_weight=1.0 if goal_readout else 0.0,
        condition_on_episode_start=estimate_goal,
        estimate_env_state=estimate_goal,
    )
    stats = {key: {"min": torch.full((dim,), -1.0), "max": torch.full((dim,), 1.0)} for key, dim in dims.items()}
    if goal_dim is not None:
        low, high = (torch.full((goal_dim,), bound) for bound in goal_range)
        stats[OBS_ENV_STATE] = {"min": low, "max": high}
    preprocessor, postprocessor = make_skilldiffuser_pre_post_processors(config, dataset_stats=stats)
    return SkillDiffuserPolicy(config).eval(), preprocessor, postprocessor


def save_checkpoint(path: Path, policy, *processors) -> Path:
    """A policy and its processors saved as lerobot-train saves a `pretrained_model` directory."""
    policy.save_pretrained(path)
    for processor in processors:
        processor.save_pretrained(path)
    return path


def load_benchmark(name: str) -> ModuleType:
    """A script of benchmarks/ (not a package) imported as a module, for its functions."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
