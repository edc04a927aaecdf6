"""Can a frame show where reach-v3's goal is? A perception probe for the learning benchmark.

    python benchmarks/probe_goal_visibility.py --image_size=32
    python benchmarks/probe_goal_visibility.py --image_size=32 --checkpoint=RUN/checkpoints/last/pretrained_model

Renders the second frame of `--episodes` reach-v3 episodes (the benchmark's camera and rendering),
trains the policy's own image encoder (sized by `--policy_config`'s policy, or `--vision_backbone`) with
a linear read-out to regress the goal position from the frame, and prints, on held-out resets, how
often the regressed goal lies within reach-v3's success radius of the true one, against always
answering the mean goal. An encoder that cannot beat the mean goal here cannot steer reach from
these frames either. With `--checkpoint`, the goal is read linearly out of a trained policy's latent
states instead: does the policy's own latent carry the goal? With `--own_readout=true` as well, by
the checkpoint's own goal read-out (`goal_readout_loss_weight` > 0), fitted in training on the
demos' frames and not on these resets: does the policy read the goal where a fitted read-out can?
With `--fit_data=DATASET` instead, the ridge is fitted on the reach frames of a converted training
set (`skilldiffuser-convert mt10 --goal_state=true`), optionally only on those of `--fit_frames=[a,b]`
of each episode: can the demos themselves teach where a new goal is, and from which frames?
With `--marker_position=true`, out of the exact place where the goal falls in the frame (projected
through the camera, no pixels): the best any reading of the marker can do, since one camera does
not fix the depth along its ray.

The second frame, after one zero action: the frame the README's numbers were measured on, from
before `reset_env` recomputed the kinematics at reset (until then the first frame showed the marker
where it last stood). Only the frames a read-out uses are rendered: the held-out ones with
`--own_readout` or `--fit_data`, none with `--marker_position`.
"""

import json
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import mujoco
import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_ENV_STATE
from torch import Tensor, nn

from lerobot_skilldiffuser.configuration_skilldiffuser import LOREL_CONV_BACKBONE, SkillDiffuserConfig
from lerobot_skilldiffuser.envs.mt10_rendering import CAMERA_NAME, make_env, observe, reset_env
from lerobot_skilldiffuser.envs.mt10_tasks import GOAL_DIM, GOAL_SLICE
from lerobot_skilldiffuser.vision import LorelConvEncoder, ResNetEncoder

TASK = "reach-v3"
SUCCESS_RADIUS_M = 0.05  # reach-v3 succeeds within 5 cm of the goal
FIRST_SEED = 10_000  # reset seeds, away from the benchmark's collection and evaluation seeds
ENCODE_BATCH = 2048  # frames encoded at once, so a training set's frames need not pass the encoder in one go


@dataclass
class ProbeConfig:
    policy_config: Path = Path("configs/mt10_cpu.json")
    # The policy's `vision_backbone` to probe instead of the config's (e.g. "resnet18").
    vision_backbone: str | None = None
    # The policy's `image_encoder_channels` to probe instead of the config's (e.g. [16,16,32,32]).
    image_encoder_channels: list[int] | None = None
    # The policy's `image_encoder_keypoints` to probe instead of the config's (e.g. 32).
    image_encoder_keypoints: int | None = None
    # The policy's `image_encoder_mlp_dims` to probe instead of the config's (e.g. [256]).
    image_encoder_mlp_dims: list[int] | None = None
    # The policy's `image_encoder_init` to probe instead of the config's (e.g. "pytorch").
    image_encoder_init: str | None = None
    image_size: int = 32
    # Keep the scene's 4x multisampling (`--multisampling` of the converter and the env).
    multisampling: bool = False
    # Draw the frames this many times larger and average them down (`--supersampling` of the converter).
    supersampling: int = 1
    episodes: int = 2000
    held_out_fraction: float = 0.15
    steps: int = 3000
    batch_size: int = 64
    # The policy's own encoder rate (`observation_encoder_lr` of mt10_cpu.json): at 1e-3 the fresh
    # encoder stays at the mean goal (10.3 percent within 5 cm), at 1e-4 it places 51.3 percent.
    lr: float = 1e-4
    seed: int = 0
    # A trained SkillDiffuser checkpoint: read the goal linearly out of its latent states instead of
    # training a fresh encoder (ridge regression with this weight).
    checkpoint: Path | None = None
    ridge: float = 1e-2
    # With `checkpoint`: the checkpoint's own goal read-out instead of the ridge regression.
    own_readout: bool = False
    # With `checkpoint`: fit the ridge on the reach frames of this converted dataset (its recorded
    # goals) instead of on resets; the held-out resets are the same.
    fit_data: Path | None = None
    # With `fit_data`: only the frames whose index in their episode is within [first, last].
    fit_frames: list[int] | None = None
    # Read the goal out of its exact image position instead (k-nearest-neighbour regression).
    marker_position: bool = False
    neighbours: int = 10

    def __post_init__(self):
        if (self.own_readout or self.fit_data is not None) and self.checkpoint is None:
            raise ValueError("--own_readout and --fit_data read a checkpoint's latents: pass --checkpoint=...")
        if self.own_readout and self.fit_data is not None:
            raise ValueError("--own_readout fits nothing: pass --own_readout=true or --fit_data=..., not both")
        if self.fit_frames is not None and (self.fit_data is None or len(self.fit_frames) != 2):
            raise ValueError(f"--fit_frames takes [first, last] with --fit_data. Got {self.fit_frames}")


def render_resets(cfg: ProbeConfig, split: int, render: tuple[bool, bool]) -> tuple[Tensor, Tensor, Tensor]:
    """Goals (N, 3) of `cfg.episodes` resets, and the frames (n, 3, S, S) in [0, 1] after one zero action
    of the first `split` resets and of the others, each rendered only if `render` says so (else n = 0):
    rendering is most of the cost."""
    env = make_env(TASK, cfg.image_size, multisampling=cfg.multisampling, supersampling=cfg.supersampling)
    goals, frames = [], ([], [])
    for episode in range(cfg.episodes):
        reset_env(env, FIRST_SEED + episode)
        raw_observation, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        held_out = episode >= split
        if render[held_out]:
            frames[held_out].append(observe(env, raw_observation).image)
        goals.append(raw_observation[GOAL_SLICE].copy())
    env.close()
    empty = np.zeros((0, cfg.image_size, cfg.image_size, 3), np.uint8)
    fit, held_out = (torch.from_numpy(np.stack(f) if f else empty).permute(0, 3, 1, 2).float() / 255 for f in frames)
    return torch.from_numpy(np.stack(goals)).float(), fit, held_out


def make_encoder(cfg: ProbeConfig) -> nn.Module:
    policy = json.loads(cfg.policy_config.read_text())["policy"]
    encoder_keys = (
        "vision_backbone",
        "image_encoder_channels",
        "image_encoder_mlp_dims",
        "image_encoder_keypoints",
        "image_encoder_init",
    )
    policy.update({key: getattr(cfg, key) for key in encoder_keys if getattr(cfg, key) is not None})
    config = SkillDiffuserConfig(
        device="cpu",
        image_size=cfg.image_size,
        **{key: policy[key] for key in encoder_keys if key in policy},
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    encoder_class = LorelConvEncoder if config.vision_backbone == LOREL_CONV_BACKBONE else ResNetEncoder
    return nn.Sequential(encoder_class(config, in_channels=3), nn.Linear(config.hidden_dim, 3))


def fresh_encoder_predictions(cfg: ProbeConfig, frames: Tensor, goals: Tensor, held_out: Tensor) -> tuple[Tensor, str]:
    """Train a fresh encoder to regress the goals (N, 3) of frames (N, 3, S, S); its goals (meters) for
    the held-out frames (M, 3, S, S) and a summary."""
    mean, std = goals.mean(0), goals.std(0)
    targets = (goals - mean) / std  # z-scored, so that the loss reads against the mean goal's 1.0
    model = make_encoder(cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    for _ in range(cfg.steps):
        batch = torch.randint(0, len(frames), (cfg.batch_size,))
        loss = ((model(frames[batch]) - targets[batch]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    with torch.no_grad():
        predictions = model(held_out) * std + mean
    summary = (
        f"fresh {model[0].__class__.__name__}, {cfg.steps} steps; "
        f"final training loss (z-scored goal, 1.0 = the mean): {loss.item():.3f}"
    )
    return predictions, summary


def demo_frames(cfg: ProbeConfig) -> tuple[Tensor, Tensor]:
    """Frames (N, 3, S, S) in [0, 1] and recorded goals (N, 3) of the reach episodes of `cfg.fit_data`."""
    report_path = cfg.fit_data / "conversion_report.json"
    if not report_path.exists():
        raise FileNotFoundError(f"{report_path} not found: --fit_data takes a `skilldiffuser-convert mt10` root.")
    instruction = json.loads(report_path.read_text())["instructions"].get(TASK)
    dataset = LeRobotDataset("local/fit_data", root=cfg.fit_data)
    if instruction not in dataset.meta.tasks.index or OBS_ENV_STATE not in dataset.features:
        raise ValueError(f"{cfg.fit_data} holds no {TASK} episode with its goal: convert it without --goal_state=false.")
    columns = dataset.hf_dataset.select_columns(["task_index", "frame_index"]).with_format("torch")[:]
    keep = columns["task_index"] == int(dataset.meta.tasks.loc[instruction, "task_index"])
    if cfg.fit_frames is not None:
        first, last = cfg.fit_frames
        keep &= (columns["frame_index"] >= first) & (columns["frame_index"] <= last)
    rows = dataset.hf_dataset.select(torch.nonzero(keep)[:, 0].tolist())[:]
    (image_key,) = dataset.meta.camera_keys
    # The goal comes first in the recorded state (the object's position follows it, `--object_state`).
    return torch.stack(rows[image_key]), torch.stack(rows[OBS_ENV_STATE])[:, :GOAL_DIM].float()


def policy_latent_predictions(cfg: ProbeConfig, frames: Tensor, goals: Tensor, held_out: Tensor) -> tuple[Tensor, str]:
    """Ridge regression of goals (meters) on a policy's latent states: fitted on the frames
    (N, 3, S, S) and their goals (N, 3), or with `cfg.fit_data` on that dataset's reach frames and
    goals instead; its goals for the held-out frames (M, 3, S, S) and a summary."""
    from bench_learning import load_policy  # the benchmark's loader, next to this script

    policy, _, _ = load_policy(cfg.checkpoint, "cpu")
    (image_key,) = policy.config.image_features

    @torch.no_grad()
    def features(images: Tensor) -> Tensor:  # (N, 3, S, S) -> (N, D + 1): the latent state and a bias
        latents = torch.cat([
            policy.model.to_latent(policy.model.encode_states({image_key: chunk[:, None]}))[:, 0]
            for chunk in images.split(ENCODE_BATCH)
        ]).double()
        return torch.cat([latents, torch.ones(len(latents), 1, dtype=latents.dtype)], dim=1)

    if cfg.fit_data is None:
        fitted_on = f"{len(frames)} resets"
    else:
        frames, goals = demo_frames(cfg)
        fitted_on = f"{len(frames)} {TASK} frames of {cfg.fit_data} (frames {cfg.fit_frames or 'all'})"
    fit_features = features(frames)
    gram = fit_features.T @ fit_features + cfg.ridge * torch.eye(fit_features.shape[1], dtype=torch.float64)
    weights = torch.linalg.solve(gram, fit_features.T @ goals.double())  # (D + 1, 3)
    summary = f"linear read-out of {cfg.checkpoint}'s latent states, fitted on {fitted_on}"
    return (features(held_out) @ weights).float(), summary


def own_readout_predictions(cfg: ProbeConfig, held_out: Tensor) -> tuple[Tensor, str]:
    """The checkpoint's own goal read-out (meters) of the held-out frames (M, 3, S, S), and a summary."""
    from probe_expert_agreement import goal_readout_estimator  # the agreement probe's, next to this script

    estimate = goal_readout_estimator(cfg.checkpoint)
    images = (held_out * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()  # (M, S, S, 3)
    summary = f"{cfg.checkpoint}'s own goal read-out (nothing fitted on these resets)"
    return torch.from_numpy(estimate(images)).float(), summary


def goal_image_positions(goals: Tensor, image_size: int) -> Tensor:
    """Where goals (N, 3) fall in the benchmark camera's frame: (N, 2), in frame widths from its centre.

    A pinhole projection with MuJoCo's camera pose and vertical field of view (the camera looks
    along its -z axis); the frames' flip on both axes only mirrors these coordinates.
    """
    env = make_env(TASK, image_size)
    camera = env.model.camera(CAMERA_NAME).id
    mujoco.mj_forward(env.model, env.data)
    position = torch.from_numpy(env.data.cam_xpos[camera].copy()).float()
    axes = torch.from_numpy(env.data.cam_xmat[camera].reshape(3, 3).copy()).float()  # columns: x, y, z
    focal = 0.5 / np.tan(np.deg2rad(env.model.cam_fovy[camera]) / 2)
    env.close()
    in_camera = (goals - position) @ axes  # (N, 3)
    return focal * in_camera[:, :2] / -in_camera[:, 2:]


def marker_position_predictions(cfg: ProbeConfig, goals: Tensor, held_out: Tensor) -> tuple[Tensor, str]:
    """k-NN regression on the exact image positions of the goals (N, 3): its goals (meters) for the
    held-out goals (M, 3), and a summary."""
    positions, held_out_positions = (goal_image_positions(g, cfg.image_size) for g in (goals, held_out))
    nearest = torch.cdist(held_out_positions, positions).topk(cfg.neighbours, largest=False).indices  # (M, k)
    summary = f"{cfg.neighbours}-nearest-neighbour read-out of the goal's exact image position"
    return goals[nearest].mean(1), summary  # (M, 3)


@draccus.wrap()
def main(cfg: ProbeConfig) -> None:
    torch.manual_seed(cfg.seed)
    start = time.perf_counter()
    split = int((1 - cfg.held_out_fraction) * cfg.episodes)
    fits_on_reset_frames = not (cfg.marker_position or cfg.own_readout or cfg.fit_data is not None)
    goals, frames, held_out = render_resets(cfg, split, render=(fits_on_reset_frames, not cfg.marker_position))
    render_s = time.perf_counter() - start
    fit_goals, held_out_goals = goals[:split], goals[split:]
    if cfg.marker_position:
        predictions, summary = marker_position_predictions(cfg, fit_goals, held_out_goals)
    elif cfg.own_readout:
        predictions, summary = own_readout_predictions(cfg, held_out)
    elif cfg.checkpoint is not None:
        predictions, summary = policy_latent_predictions(cfg, frames, fit_goals, held_out)
    else:
        predictions, summary = fresh_encoder_predictions(cfg, frames, fit_goals, held_out)
    errors = {
        "read-out": (predictions - held_out_goals).norm(dim=1),
        "mean goal": (fit_goals.mean(0) - held_out_goals).norm(dim=1),
    }
    print(
        f"{TASK} at {cfg.image_size}x{cfg.image_size}, {split} training / {len(goals) - split} held-out resets "
        f"(render {render_s:.0f} s, total {time.perf_counter() - start:.0f} s)\n  {summary}"
    )
    for name, error in errors.items():
        within = (error < SUCCESS_RADIUS_M).float().mean()
        print(f"  {name + ':':10} median error {error.median():.3f} m, within {SUCCESS_RADIUS_M} m: {within:.1%}")


if __name__ == "__main__":
    main()
