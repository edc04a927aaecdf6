"""Configuration of the SkillDiffuser policy (Liang et al., CVPR 2024).

Defaults are the paper's LOReL setup (its supplementary Table 10 and the authors' released
architecture); `configs/` holds the full training setups and configs/README.md what they change.
"""

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig, DiffuserSchedulerConfig
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

NOISE_SCHEDULERS = ("DDPM", "DDIM", "DPMSolver", "UniPC")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
INFERENCE_PRECISIONS = ("auto", "float32", "bfloat16")
GOAL_READOUT_LATENTS = ("plan", "episode_start")
# The fields that choose how plans are sampled; none of them changes training.
SAMPLING_FIELDS = ("noise_scheduler_type", "num_inference_steps", "timestep_spacing", "inference_precision")
LOREL_CONV_BACKBONE = "lorel_conv"
IMAGE_ENCODER_INITS = ("pytorch", "kaiming")


@PreTrainedConfig.register_subclass("skilldiffuser")
@dataclass
class SkillDiffuserConfig(PreTrainedConfig):
    """Configuration class for SkillDiffuserPolicy.

    Defaults are the paper's LOReL setup, except where the paper's choice kept the method from
    learning (measured on the learning benchmark; README "Results" and configs/README.md):
    the planner predicts the clean plan, not the noise (`prediction_type`); the current state is
    also a global condition of the planner (`condition_on_current_state`); the skill predictor has
    no dropout and dead skill codes are revived (`skill_predictor_dropout`,
    `codebook_dead_code_ratio`); the EMA copy covers every trained network; the observation
    encoder has its own learning rate (`observation_encoder_lr`). Plans are sampled with 2 steps of
    DPM-Solver++ (the paper: 200 of DDPM), which predicting the clean plan makes as good as 200
    (`--policy.noise_scheduler_type=DDPM --policy.num_inference_steps=200
    --policy.inference_precision=float32` is the paper's sampler).

    The policy works in chunks of `horizon` steps. For each chunk a skill predictor reads the
    language instruction and the last `n_obs_steps` observations, its output is snapped to one
    of `num_skills` codebook entries, and a diffusion planner conditioned on that skill samples
    `horizon` latent states, the first one fixed to the current latent. An inverse-dynamics MLP
    turns each pair of consecutive planned latents into an action, so one plan yields
    `horizon - 1` actions; the policy replans every `replan_every` steps.

    Args:
        n_obs_steps: Observations (current and previous) the skill predictor sees.
        horizon: Latent states per plan, the current one included (H in the paper).
        replan_every: Actions executed from each plan before replanning; at most
            `horizon - 1` (the authors used `horizon - 1`).
        normalization_mapping: Normalization mode per feature type. Images stay in [0, 1] as
            in the paper; actions are min-max scaled to [-1, 1] and planned actions clamped there.
        text_encoder_name: Hugging Face hub id or local directory of the frozen text encoder.
        tokenizer_max_length: Instructions are truncated to this many tokens.
        text_feature_cache_size: The text features of at most this many distinct instructions are
            kept (least recently used out first), so rollouts over many instructions do not grow memory.
        vision_backbone: "lorel_conv" (the paper's conv net, trained from scratch) or the name
            of a torchvision ResNet ("resnet18", ...).
        pretrained_backbone_weights: torchvision weights name for a ResNet backbone (for
            example "ResNet18_Weights.IMAGENET1K_V1"); None trains it from scratch.
        image_size: Every camera frame is resized to image_size x image_size before encoding.
        image_encoder_channels: Output channels of the conv layers of "lorel_conv".
        image_encoder_kernel_size: Kernel size of those conv layers (strides alternate 2, 1).
        image_encoder_mlp_dims: Hidden widths of the fully connected layers after the convs;
            the last layer maps to `hidden_dim`.
        image_encoder_keypoints: None flattens the last feature map into the read-out (the
            paper's "lorel_conv"; global pooling for a ResNet). K reads out K spatial-softmax
            keypoints (x, y) instead (lerobot diffusion's read-out), which keeps where small
            things such as a goal marker are.
        image_encoder_init: How "lorel_conv" starts: "kaiming" (He normal weights for ReLU, fan-in,
            zero biases) or "pytorch" (PyTorch's default init of its conv and linear layers).
            With PyTorch's defaults each conv and linear layer shrinks the frame's signal
            while its bias adds its own: at the end of the `mt10_cpu.json` stack the embeddings of
            64 of the benchmark's frames differ by 3e-4 of their size (with "kaiming", by 0.23), so
            the encoder starts almost blind to the frame (on the 3-task learning benchmark 62.5%,
            against 74.2% He-initialized). torchvision's ResNets keep their own init (He normal already) or their
            pretrained weights whatever this says.
        image_random_shift: Training-only augmentation (DrQ's random shift; the paper has none):
            each training sample's frames, its history and future alike, are shifted by the same
            random offset of up to this many pixels (at `image_size`) in x and y, edges repeated.
            A demo then shows its goal at many places, not one. 0 turns it off.
        use_state: Add a linear embedding of `observation.state` to the image embedding. The
            paper plans from images only.
        use_env_state: Add a linear embedding of `observation.environment_state` as well (for
            MT10, the task's goal position, which `skilldiffuser-convert mt10` records and
            `--env.goal_state=true` observes), a fact the frames hide. Off in the paper's setups;
            on, estimated, in configs/mt10_cpu.json.
        estimate_env_state: With `use_env_state`, embed an estimate of that state instead of the
            observed one: a separate image encoder with a linear head (`EnvStateEstimator`) reads
            it from the episode's first frame (needs `condition_on_episode_start`), trained on the
            data's recorded state (MSE, normalized), its estimate detached for the rest of the
            policy in training as in rollouts. So the envs need not observe the state: MT10
            reach's goal, shown by a marker of a pixel or less, is estimated once per episode by
            a network that learns nothing else. Not in the paper.
        env_state_estimator_replay / env_state_estimator_memory: With `estimate_env_state`, train
            the estimator each step on `env_state_estimator_replay` more episode-start frames (and
            their recorded states), drawn from a memory of the last `env_state_estimator_memory`
            ones the training batches brought (`ReplayMemory`; training only, not saved, refilled
            by a resumed run; at 3x32x32 px 4096 frames take 50 MB); 0: the batch's own only. A
            batch of 32 chunks of 3 tasks brings reach's goal about 11 first frames a step, few
            for an encoder learning a marker of a pixel: a fresh encoder trained on 90 goals, 11
            a step, places new goals to 6.9 cm (1500 steps) and 5.2 cm (3000), 64 a step to 4.3.
        env_state_estimator_every_frame: With `estimate_env_state`, also train the estimator on
            each sample's current frame against that frame's recorded state (data that record the
            state at every frame: `skilldiffuser-convert mt10` records the object's position in
            each). The policy still embeds the estimate from the episode's first frame; the
            estimator learns from every view of the scene instead of the few episode starts.
        env_state_estimate_per_frame: With `estimate_env_state`, estimate the state from every
            frame (each history, plan and episode-start frame its own estimate, trained on that
            frame's recorded state) instead of once from the episode's first frame, so that what
            moves (MT10's object, carried) moves in the latents too. Needs data that record the
            state at every frame. Off: with the offsets below it lowered MT10's push, pick-place and
            peg-insert-side from 48% to 15% (benchmarks/LEARNING.md, "Told the true object position").
        env_state_offset_state_dims: With `env_state_estimate_per_frame` and `use_state`, one robot-state index
            per environment-state dimension: the estimator predicts each dimension as an offset
            from that (normalized) robot-state value, e.g. [0, 1, 2, 0, 1, 2] for MT10's goal and
            object from the hand's x, y, z. Where the hand is in the frame, the offset is read
            against it. None: absolute estimates.
        env_state_estimator_lr: With `estimate_env_state`, the estimator's own learning rate; None: the
            image encoder's (`observation_encoder_lr`).
        hidden_dim: Width of the skill predictor and of the latent states.
        skill_predictor_layers / skill_predictor_heads / skill_predictor_mlp_dim /
        skill_predictor_dropout: The skill predictor transformer. The paper's dropout of 0.1
            right before the quantizer picks codes at random in training (the skill vectors
            differ less than the dropout noise), so the planner learns to ignore the skill.
        num_skills: Codebook size K.
        skill_code_dim: Codebook vectors live in this dim (the skill is projected in and out).
        codebook_decay: EMA decay of the codebook updates.
        codebook_kmeans_init: Initialise the codebook by k-means on the first training batch
            (otherwise from random data points).
        codebook_kmeans_iters: k-means iterations of that initialisation.
        commitment_weight: Weight of the commitment loss MSE(sg[code], skill).
        codebook_dead_code_ratio: In training, a code whose EMA assignment count falls below this
            share of the mean count is moved to a random skill vector of the batch (0: never).
            Without it the skills collapse to one code.
        unet_dim / unet_dim_mults / unet_kernel_size / unet_n_groups: The temporal U-Net.
        condition_mlp_dim: Hidden width of the skill-condition MLP.
        condition_dropout: Probability of dropping the skill condition in training
            (classifier-free guidance).
        guidance_weight: w in out = out_uncond + w * (out_cond - out_uncond).
        condition_on_current_state: Also condition every U-Net block on an embedding of the current
            latent (added to the time embedding), besides fixing the plan's first state to it.
            Through it the diffusion loss trains the encoder to represent what the plan depends
            on (object and goal positions); the planned latents themselves stay detached.
        condition_on_episode_start: Also put the latent of the episode's first frame into that
            condition (not in the paper; needs `condition_on_current_state`). The first frame shows
            the scene before the robot has moved: MT10 reach's goal marker beside a hand that has
            not yet reached it, where later frames show hand and goal together. Training samples
            fetch that frame `episode_start_lookback` frames back (lerobot clamps to the episode's
            first frame); rollouts keep the first observation after each `reset()`.
        episode_start_lookback: Frames back from the current one that the episode's first frame is
            fetched from in training; at least the longest episode's length.
        noise_scheduler_type: The sampler of plans, a diffusers scheduler on the training betas:
            "DDPM", "DDIM", "DPMSolver" (DPM-Solver++ 2M) or "UniPC" (2nd order). Training is
            the same for every one (the DDPM forward process), so a checkpoint can be sampled
            with any of them.
        num_train_timesteps: Diffusion steps of the forward process.
        beta_schedule: diffusers beta schedule ("squaredcos_cap_v2" is the cosine schedule).
        clip_sample / clip_sample_range: Clip the predicted clean latents at each denoising
            step. Latent states are squashed into (-1, 1) (tanh of a LayerNorm), so the paper's
            clip at 1 keeps them in range.
        num_inference_steps: Denoising steps at sampling time; None means num_train_timesteps.
        timestep_spacing: Which diffusion steps a few-step sampler visits (diffusers'
            `timestep_spacing`). "leading" starts below the last step (at 180 of 200 for 10
            steps, at 0 for one step, so from pure noise it never sees the noise level it starts
            at); "trailing" starts at the last step.
        inference_precision: "float32", "bfloat16" or "auto" (bfloat16 on a CPU that multiplies it
            natively, AVX512-BF16 or AMX; float32 elsewhere): the dtype of the sampling planner's
            matrix products (see `fast_inference`). Training is always float32.
        prediction_type: What the planner predicts: "sample" (the clean plan), "epsilon" (the
            noise, as in the paper) or "v_prediction". Consecutive latents differ by a few
            percent of their spread; predicting the noise cannot resolve such steps.
        planner_ema_decay / planner_ema_update_every / planner_ema_start_step: The EMA copy of the
            trained networks (encoder, skill predictor, planner, inverse dynamics) that plans.
            Before the start step it is a plain copy; a decay of 0 keeps it equal to the trained
            networks.
        inverse_dynamics_hidden_dims: Hidden widths of the inverse-dynamics MLP.
        inverse_dynamics_window: Consecutive latent states the inverse dynamics reads per action: 2
            (the paper) decodes a_t from (z_t, z_t+1); 3 from (z_t, z_t+1, z_t+2), the plan's last
            state repeated past its end. Under contact (pushing, carrying) the hand lags its target,
            so one step of motion says less about the action than two.
        diffusion_loss_weight: lambda in commitment + lambda * diffusion + inverse dynamics.
        behavior_cloning_loss_weight: Weight of an auxiliary loss (0: off, as in the paper): an MLP
            of `inverse_dynamics_hidden_dims` predicts the chunk's `horizon - 1` actions from its
            first latent state alone, as lerobot's diffusion and ACT policies predict action
            chunks. Inverse dynamics needs only what separates one action from the next; a
            chunk's later actions depend on where the hand is going (reach's goal), and this loss
            asks the encoder to show it. Training only: actions still come from the plan.
        goal_readout_loss_weight: Weight of an auxiliary loss (0: off, as in the paper): a linear
            read-out predicts the (normalized) `observation.environment_state` of the data from
            each planned latent state. For MT10 (`skilldiffuser-convert mt10` records it) that is the
            task's goal, which the frames show only as a marker of a pixel or less; the loss asks
            the encoder to put it into the latents the planner plans over. Training only: the
            policy does not read the feature (unless `use_env_state`), so its envs need not
            observe it.
        goal_readout_latents: Which latents that read-out reads: "plan" (each planned latent state)
            or "episode_start" (only the latent of the episode's first frame, which needs
            `condition_on_episode_start`). In later frames the hand stands near MT10 reach's goal,
            so a read-out fitted on every frame can lean on the hand; the first frame shows the
            goal before the robot has moved.
        plan_quality_every / plan_quality_batch_size: Every this many training steps (0: never),
            sample plans for the first chunks of the batch and log the plan quality, the first
            action's plan quality and the skill-task mutual information (see `diagnostics`). Keep it
            a multiple of lerobot-train's `--log_freq`: its log prints 0 for these keys in the
            windows without a probe.
        cpu_threads: Torch's intra-op threads (`torch.set_num_threads`) in a process that makes the
            policy on the CPU (lerobot-train, lerobot-eval); None keeps torch's default, one per core.
            lerobot-train loads data in `num_workers` processes beside them, which torch's default
            oversubscribes on a small machine: on 2 cores a training step of `mt10_cpu.json` took
            0.67 s with torch's default and one worker, 0.39 s with one thread and two workers. A checkpoint
            keeps it: `--policy.cpu_threads=null` gives torch's default back, e.g. to lerobot-eval elsewhere.
        planner_lr / observation_encoder_lr / skill_predictor_lr / inverse_dynamics_lr: Learning
            rates of the four parameter groups (Adam). The planner's is the optimizer's own
            (`--optimizer.lr`); in the paper's code the encoder sat in the skill predictor's group.
    """

    # Inputs / output structure.
    n_obs_steps: int = 1
    horizon: int = 8
    replan_every: int = 7
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Language encoder (frozen).
    text_encoder_name: str = "distilbert-base-uncased"
    tokenizer_max_length: int = 32
    text_feature_cache_size: int = 1024

    # Image encoder.
    vision_backbone: str = LOREL_CONV_BACKBONE
    pretrained_backbone_weights: str | None = None
    image_size: int = 64
    image_encoder_channels: tuple[int, ...] = (32, 32, 64, 64, 128, 128, 256, 256)
    image_encoder_kernel_size: int = 4
    image_encoder_mlp_dims: tuple[int, ...] = (512, 512, 512, 512)
    image_encoder_keypoints: int | None = None
    image_encoder_init: str = "kaiming"
    image_random_shift: int = 0
    use_state: bool = False
    use_env_state: bool = False
    estimate_env_state: bool = False
    env_state_estimator_replay: int = 0
    env_state_estimator_memory: int = 4096
    env_state_estimator_every_frame: bool = False
    env_state_estimate_per_frame: bool = False
    env_state_offset_state_dims: list[int] | None = None
    env_state_estimator_lr: float | None = None

    # Skill predictor.
    hidden_dim: int = 128
    skill_predictor_layers: int = 1
    skill_predictor_heads: int = 4
    skill_predictor_mlp_dim: int = 512
    skill_predictor_dropout: float = 0.0

    # Skill codebook.
    num_skills: int = 20
    skill_code_dim: int = 16
    codebook_decay: float = 0.99
    codebook_kmeans_init: bool = True
    codebook_kmeans_iters: int = 10
    commitment_weight: float = 0.25
    codebook_dead_code_ratio: float = 0.1

    # Diffusion planner.
    unet_dim: int = 128
    unet_dim_mults: tuple[int, ...] = (1, 4, 8)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    condition_mlp_dim: int = 512
    condition_dropout: float = 0.25
    guidance_weight: float = 1.2
    condition_on_current_state: bool = True
    condition_on_episode_start: bool = False
    episode_start_lookback: int = 10_000

    # Noise scheduler.
    noise_scheduler_type: str = "DPMSolver"
    num_train_timesteps: int = 200
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int | None = 2
    timestep_spacing: str = "trailing"
    inference_precision: str = "auto"
    prediction_type: str = "sample"

    # EMA copy of the trained networks, which plans.
    planner_ema_decay: float = 0.995
    planner_ema_update_every: int = 10
    planner_ema_start_step: int = 2000

    # Inverse dynamics.
    inverse_dynamics_hidden_dims: tuple[int, ...] = (256, 256)
    inverse_dynamics_window: int = 2

    # Loss.
    diffusion_loss_weight: float = 0.005
    behavior_cloning_loss_weight: float = 0.0
    goal_readout_loss_weight: float = 0.0
    goal_readout_latents: str = "plan"

    # Plan quality logged during training (0: never), on this many chunks of the batch.
    plan_quality_every: int = 500
    plan_quality_batch_size: int = 16

    # Torch threads on the CPU (None: torch's default).
    cpu_threads: int | None = None

    # Training presets.
    skill_predictor_lr: float = 1e-6
    observation_encoder_lr: float = 1e-4
    planner_lr: float = 1e-3
    inverse_dynamics_lr: float = 1e-3
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 0.25
    scheduler_name: str = "constant_with_warmup"
    scheduler_warmup_steps: int = 5000

    def __post_init__(self):
        super().__post_init__()
        if self.cpu_threads is not None and self.cpu_threads < 1:
            raise ValueError(f"`cpu_threads` must be at least 1, or None for torch's default. Got {self.cpu_threads=}")
        if self.n_obs_steps < 1:
            raise ValueError(f"`n_obs_steps` must be at least 1. Got {self.n_obs_steps=}")
        if self.inverse_dynamics_window < 2:
            raise ValueError(
                "The inverse dynamics needs at least two latent states (a motion) per action. "
                f"Got {self.inverse_dynamics_window=}"
            )
        if self.horizon < 2:
            raise ValueError(f"`horizon` must be at least 2 (a plan needs a next state). Got {self.horizon=}")
        if not 1 <= self.replan_every <= self.horizon - 1:
            raise ValueError(
                "A plan of `horizon` latent states yields `horizon - 1` actions, so `replan_every` must be "
                f"in [1, horizon - 1]. Got {self.replan_every=} and {self.horizon=}"
            )
        if self.condition_on_episode_start and not self.condition_on_current_state:
            raise ValueError(
                "`condition_on_episode_start` adds the episode's first latent to the current-state condition: "
                "it needs `condition_on_current_state=true`."
            )
        if self.episode_start_lookback < 1:
            raise ValueError(f"`episode_start_lookback` must be at least 1. Got {self.episode_start_lookback=}")
        if not self.unet_dim_mults or min(self.unet_dim_mults) < 1:
            raise ValueError(f"`unet_dim_mults` must be one or more positive integers. Got {self.unet_dim_mults=}")
        downsampling_factor = 2 ** (len(self.unet_dim_mults) - 1)
        if self.horizon % downsampling_factor != 0:
            raise ValueError(
                "The U-Net halves the horizon at each level but the last, so `horizon` must be a multiple "
                f"of 2 ** (len(unet_dim_mults) - 1). Got {self.horizon=} and {self.unet_dim_mults=}"
            )
        if self.noise_scheduler_type not in NOISE_SCHEDULERS:
            raise ValueError(
                f"`noise_scheduler_type` must be one of {NOISE_SCHEDULERS}. Got {self.noise_scheduler_type=}"
            )
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"`timestep_spacing` must be one of {TIMESTEP_SPACINGS}. Got {self.timestep_spacing=}")
        if self.inference_precision not in INFERENCE_PRECISIONS:
            raise ValueError(
                f"`inference_precision` must be one of {INFERENCE_PRECISIONS}. Got {self.inference_precision=}"
            )
        if self.noise_scheduler_type in ("DPMSolver", "UniPC") and self.clip_sample and self.clip_sample_range != 1.0:
            raise ValueError(
                f"`noise_scheduler_type={self.noise_scheduler_type}` clips plans to [-1, 1] only: set "
                f"`clip_sample_range=1.0` or `clip_sample=false`. Got {self.clip_sample_range=}"
            )
        if self.vision_backbone != LOREL_CONV_BACKBONE and not self.vision_backbone.startswith("resnet"):
            raise ValueError(
                f"`vision_backbone` must be '{LOREL_CONV_BACKBONE}' or a torchvision ResNet. "
                f"Got {self.vision_backbone=}"
            )
        if self.pretrained_backbone_weights is not None and self.vision_backbone == LOREL_CONV_BACKBONE:
            raise ValueError(
                f"`pretrained_backbone_weights` needs a torchvision backbone, not '{LOREL_CONV_BACKBONE}'."
            )
        if self.image_encoder_init not in IMAGE_ENCODER_INITS:
            raise ValueError(
                f"`image_encoder_init` must be one of {IMAGE_ENCODER_INITS}. Got {self.image_encoder_init=}"
            )
        if self.text_feature_cache_size < 1:
            raise ValueError(f"`text_feature_cache_size` must be positive. Got {self.text_feature_cache_size=}")
        if not 0 <= self.image_random_shift < self.image_size // 2:
            raise ValueError(
                f"`image_random_shift` must be in [0, image_size // 2). Got {self.image_random_shift=} "
                f"and {self.image_size=}"
            )
        if self.image_encoder_keypoints is not None and self.image_encoder_keypoints < 1:
            raise ValueError(
                f"`image_encoder_keypoints` must be None or positive. Got {self.image_encoder_keypoints=}"
            )
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"`prediction_type` must be one of {PREDICTION_TYPES}. Got {self.prediction_type=}")
        if not 0.0 <= self.codebook_dead_code_ratio < 1.0:
            raise ValueError(f"`codebook_dead_code_ratio` must be in [0, 1). Got {self.codebook_dead_code_ratio=}")
        for name in ("behavior_cloning_loss_weight", "goal_readout_loss_weight"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"`{name}` must be at least 0. Got {name}={getattr(self, name)}")
        if self.goal_readout_latents not in GOAL_READOUT_LATENTS:
            raise ValueError(
                f"`goal_readout_latents` must be one of {GOAL_READOUT_LATENTS}. Got {self.goal_readout_latents=}"
            )
        if self.goal_readout_latents == "episode_start" and not self.condition_on_episode_start:
            raise ValueError(
                "`goal_readout_latents='episode_start'` reads the episode's first latent: "
                "it needs `condition_on_episode_start=true`."
            )
        if self.estimate_env_state and not (self.use_env_state and self.condition_on_episode_start):
            raise ValueError(
                "`estimate_env_state` estimates the embedded environment state from the episode's first frame: "
                "it needs `use_env_state=true` and `condition_on_episode_start=true`."
            )
        if self.env_state_estimator_replay < 0 or self.env_state_estimator_memory < 1:
            raise ValueError(
                "`env_state_estimator_replay` must be 0 or more and `env_state_estimator_memory` at least 1. "
                f"Got {self.env_state_estimator_replay=} and {self.env_state_estimator_memory=}"
            )
        for name in (
            "env_state_estimator_replay",
            "env_state_estimator_every_frame",
            "env_state_estimate_per_frame",
            "env_state_offset_state_dims",
            "env_state_estimator_lr",
        ):
            if getattr(self, name) and not self.estimate_env_state:
                raise ValueError(f"`{name}` configures the estimator: it needs `estimate_env_state=true`.")
        if self.env_state_estimator_lr is not None and self.env_state_estimator_lr <= 0:
            raise ValueError(f"`env_state_estimator_lr` must be positive. Got {self.env_state_estimator_lr=}")
        start_only_options = self.env_state_estimator_replay or self.env_state_estimator_every_frame
        if self.env_state_estimate_per_frame and start_only_options:
            raise ValueError(
                "`env_state_estimate_per_frame` trains the estimator on every frame of each sample: "
                "`env_state_estimator_replay` and `env_state_estimator_every_frame` add episode-start and current "
                "frames to a start-only estimator. Set them to 0 and false."
            )
        if self.env_state_offset_state_dims is not None and not (self.use_state and self.env_state_estimate_per_frame):
            raise ValueError(
                "`env_state_offset_state_dims` offsets each frame's estimate from that frame's robot state: it needs "
                "`use_state=true` and `env_state_estimate_per_frame=true`."
            )
        if not 0.0 <= self.condition_dropout < 1.0:
            raise ValueError(f"`condition_dropout` must be in [0, 1). Got {self.condition_dropout=}")
        if self.num_skills < 2:
            raise ValueError(f"`num_skills` must be at least 2. Got {self.num_skills=}")
        if self.hidden_dim % self.skill_predictor_heads != 0:
            raise ValueError(
                f"`hidden_dim` must be divisible by `skill_predictor_heads`. "
                f"Got {self.hidden_dim=} and {self.skill_predictor_heads=}"
            )
        if self.num_inference_steps is not None and not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"`num_inference_steps` must be in [1, num_train_timesteps]. Got {self.num_inference_steps=}"
            )

    @property
    def observation_keys(self) -> list[str]:
        """The observation features the policy reads: every camera, and the states `use_state`/`use_env_state`
        add (the environment state not with `estimate_env_state`: the policy estimates it)."""
        return (
            list(self.image_features)
            + ([OBS_STATE] if self.use_state else [])
            + ([OBS_ENV_STATE] if self.use_env_state and not self.estimate_env_state else [])
        )

    @property
    def drop_n_last_frames(self) -> int:
        # A training sample needs `horizon` frames from its first one on.
        return self.horizon - 1

    @property
    def episode_start_frames(self) -> int:
        """Frames before the history in a training sample: 1 (the episode's first) with `condition_on_episode_start`."""
        return int(self.condition_on_episode_start)

    @property
    def observation_delta_indices(self) -> list[int]:
        # The episode's first frame when asked for, then `n_obs_steps` frames of history ending at
        # the current one, then the rest of the plan.
        episode_start = [-self.episode_start_lookback] if self.condition_on_episode_start else []
        return episode_start + list(range(1 - self.n_obs_steps, self.horizon))

    @property
    def action_delta_indices(self) -> list[int]:
        # One action per pair of consecutive planned states.
        return list(range(self.horizon - 1))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        # `get_optim_params` gives each parameter group its own learning rate; this one is the default.
        return AdamConfig(
            lr=self.planner_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError(
                "SkillDiffuser plans from camera images but the inputs have no `observation.image*` feature. "
                f"Input features: {sorted(self.input_features)}"
            )
        if self.action_feature is None:
            raise ValueError(f"SkillDiffuser needs an `action` output feature. Got {sorted(self.output_features)}")
        if self.use_state and self.robot_state_feature is None:
            raise ValueError("`use_state=true` needs an `observation.state` input feature, and there is none.")
        if self.use_env_state and self.env_state_feature is None:
            raise ValueError(
                "`use_env_state=true` needs an `observation.environment_state` feature in the data (with "
                "`estimate_env_state`, as the estimator's target), and there is none (MT10: `skilldiffuser-convert "
                "mt10` records the goal unless `--goal_state=false`)."
            )
        if self.env_state_offset_state_dims is not None and self.env_state_feature is not None:
            env_dim, state_dim = self.env_state_feature.shape[0], self.robot_state_feature.shape[0]
            dims = self.env_state_offset_state_dims
            if len(dims) != env_dim or not all(0 <= dim < state_dim for dim in dims):
                raise ValueError(
                    f"`env_state_offset_state_dims` needs one robot-state index in [0, {state_dim}) per environment-"
                    f"state dimension ({env_dim}). Got {dims}"
                )
        if self.goal_readout_loss_weight > 0 and self.env_state_feature is None:
            raise ValueError(
                "`goal_readout_loss_weight` > 0 needs an `observation.environment_state` feature in the data, "
                "and there is none (MT10: `skilldiffuser-convert mt10` records the goal unless `--goal_state=false`)."
            )
        for key, feature in self.image_features.items():
            if len(feature.shape) != 3:
                raise ValueError(f"`{key}` must be a (channels, height, width) image. Got shape {feature.shape}")
