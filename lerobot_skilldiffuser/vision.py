"""Observation encoders: camera frames (and optionally the robot state) to state embeddings."""

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision
from einops import rearrange
from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from .configuration_skilldiffuser import LOREL_CONV_BACKBONE, SkillDiffuserConfig
from .nn_utils import make_mlp


def feature_readout(config: SkillDiffuserConfig, feature_shape: tuple[int, int, int]) -> tuple[nn.Module, int]:
    """The module from a (N, C, h, w) feature map to flat features, and their width.

    Flattening (the paper) keeps where things are only through the MLP's weights; spatial-softmax
    keypoints (lerobot's `SpatialSoftmax`) read out each channel's (x, y) centre of mass directly.
    """
    channels, height, width = feature_shape
    if config.image_encoder_keypoints is None:
        return nn.Flatten(1), channels * height * width
    if height * width < 2:
        raise ValueError(
            f"`image_encoder_keypoints` needs a feature map of more than one cell; `{config.vision_backbone}` "
            f"at `image_size={config.image_size}` ends in {height}x{width}. Use larger images."
        )
    keypoints = SpatialSoftmax(feature_shape, num_kp=config.image_encoder_keypoints)
    return nn.Sequential(keypoints, nn.Flatten(1)), 2 * config.image_encoder_keypoints


class LorelConvEncoder(nn.Module):
    """The paper's LOReL image encoder: strided 4x4 convs, then a ReLU MLP, trained from scratch."""

    def __init__(self, config: SkillDiffuserConfig, in_channels: int):
        super().__init__()
        kernel, padding = config.image_encoder_kernel_size, (config.image_encoder_kernel_size - 1) // 2
        layers: list[nn.Module] = []
        size = config.image_size
        for i, out_channels in enumerate(config.image_encoder_channels):
            # Strides alternate 2, 1; padding (k - 1) // 2 gives the paper's 1024 features at 64x64.
            stride = 2 if i % 2 == 0 else 1
            layers += [nn.Conv2d(in_channels, out_channels, kernel, stride, padding), nn.ReLU()]
            in_channels = out_channels
            size = (size + 2 * padding - kernel) // stride + 1
            if size < 1:
                raise ValueError(
                    f"`image_size={config.image_size}` is too small for {len(config.image_encoder_channels)} conv "
                    f"layers: layer {i + 1} has no output pixel left. Use larger images or fewer "
                    "`image_encoder_channels`."
                )
        self.convs = nn.Sequential(*layers)
        self.readout, flat_dim = feature_readout(config, (in_channels, size, size))
        self.mlp = make_mlp([flat_dim, *config.image_encoder_mlp_dims, config.hidden_dim])
        if config.image_encoder_init == "kaiming":
            for layer in self.modules():
                if isinstance(layer, nn.Conv2d | nn.Linear):
                    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                    nn.init.zeros_(layer.bias)

    def forward(self, images: Tensor) -> Tensor:
        """(N, C, S, S) in [0, 1] -> (N, hidden_dim)."""
        # Channels-last frames take oneDNN's faster kernels for these small convs: forward and backward of
        # 480 frames at 32 px, one CPU thread, 0.15 -> 0.12 s. Only the memory layout changes: the values
        # are the same up to float rounding.
        features = self.convs(images.contiguous(memory_format=torch.channels_last))
        return self.mlp(self.readout(features))


class ResNetEncoder(nn.Module):
    """A torchvision ResNet trunk, pooled or keypoint read-out, then linear; ImageNet-normalised when pretrained."""

    def __init__(self, config: SkillDiffuserConfig, in_channels: int):
        super().__init__()
        weights = (
            torchvision.models.get_weight(config.pretrained_backbone_weights)
            if config.pretrained_backbone_weights
            else None
        )
        backbone = getattr(torchvision.models, config.vision_backbone)(weights=weights)
        if in_channels != backbone.conv1.in_channels:
            raise ValueError(f"`{config.vision_backbone}` takes RGB images, got {in_channels} channels.")
        if config.image_encoder_keypoints is None:
            flat_dim = backbone.fc.in_features
            backbone.fc = nn.Identity()
            self.backbone = backbone
        else:
            # Drop the global pooling and the classifier: keypoints need the feature map.
            trunk = nn.Sequential(*list(backbone.children())[:-2])
            trunk.eval()  # a shape-only dry run: batch norm must not record it
            with torch.no_grad():
                feature_shape = trunk(torch.zeros(1, in_channels, config.image_size, config.image_size)).shape[1:]
            trunk.train()
            pooling, flat_dim = feature_readout(config, tuple(feature_shape))
            self.backbone = nn.Sequential(trunk, pooling)
        self.readout = nn.Linear(flat_dim, config.hidden_dim)
        preset = weights.transforms() if weights is not None else None
        mean = torch.tensor(preset.mean if preset else [0.0] * in_channels).view(1, -1, 1, 1)
        std = torch.tensor(preset.std if preset else [1.0] * in_channels).view(1, -1, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        """(N, C, S, S) in [0, 1] -> (N, hidden_dim)."""
        return self.readout(self.backbone((images - self.mean) / self.std))


class ObservationEncoder(nn.Module):
    """Sum of one image encoder per camera (and linear state embeddings with `use_state`, `use_env_state`,
    unless `images_only`).

    Frames of any size are resized to `image_size` first, so the 480x480 frames of lerobot's
    Meta-World env and the 64x64 LOReL frames go through the same network.
    """

    def __init__(self, config: SkillDiffuserConfig, images_only: bool = False):
        super().__init__()
        self.config = config
        encoder_cls = LorelConvEncoder if config.vision_backbone == LOREL_CONV_BACKBONE else ResNetEncoder
        self.image_keys = list(config.image_features)
        # ModuleDict keys cannot contain dots.
        self.image_encoders = nn.ModuleDict(
            {
                _module_key(key): encoder_cls(config, in_channels=feature.shape[0])
                for key, feature in config.image_features.items()
            }
        )
        self.state_embedding = (
            nn.Linear(config.robot_state_feature.shape[0], config.hidden_dim)
            if config.use_state and not images_only
            else None
        )
        self.env_state_embedding = (
            nn.Linear(config.env_state_feature.shape[0], config.hidden_dim)
            if config.use_env_state and not images_only
            else None
        )

    def _shift_per_sample(self, images: Tensor, batch_size: int) -> Tensor:
        """Frames ((B T), C, S, S) shifted by one random offset per sample, the same at every time step.

        By hand rather than torchvision's RandomCrop, which draws one crop per call: a call per
        sample took 100 ms for a batch of 32 (8 frames each, 32 px), this indexing 6 ms.
        """
        shift, size = self.config.image_random_shift, images.shape[-1]
        stacks = rearrange(images, "(b t) c h w -> b (t c) h w", b=batch_size)
        padded = F.pad(stacks, (shift, shift, shift, shift), mode="replicate")  # (B, T C, S + 2s, S + 2s)
        offsets = torch.randint(0, 2 * shift + 1, (batch_size, 2), device=images.device)  # (B, 2): row, column
        steps = torch.arange(size, device=images.device)
        rows, columns = offsets[:, :1] + steps, offsets[:, 1:] + steps  # (B, S) each
        samples = torch.arange(batch_size, device=images.device)[:, None, None]
        shifted = padded[samples, :, rows[:, :, None], columns[:, None, :]]  # (B, S, S, T C)
        return rearrange(shifted, "b h w (t c) -> (b t) c h w", c=images.shape[1])

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """Frames (B, T, C, H, W) per camera (and states (B, T, D)) -> embeddings (B, T, hidden_dim)."""
        size = self.config.image_size
        embedding = None
        for key in self.image_keys:
            batch_size = batch[key].shape[0]
            images = rearrange(batch[key], "b t c h w -> (b t) c h w")
            if images.shape[-2:] != (size, size):
                images = F.interpolate(images, size=(size, size), mode="bilinear", antialias=True)
            if self.training and self.config.image_random_shift > 0:
                images = self._shift_per_sample(images, batch_size)
            features = self.image_encoders[_module_key(key)](images)  # (B*T, hidden)
            features = rearrange(features, "(b t) d -> b t d", b=batch_size)
            embedding = features if embedding is None else embedding + features
        if self.state_embedding is not None:
            embedding = embedding + self.state_embedding(batch[OBS_STATE])
        if self.env_state_embedding is not None:
            embedding = embedding + self.env_state_embedding(batch[OBS_ENV_STATE])
        return embedding


def _module_key(feature_key: str) -> str:
    return feature_key.replace(".", "_")


class EnvStateEstimator(nn.Module):
    """The environment state estimated from one frame per camera (`estimate_env_state`): image encoders
    of its own, as the policy's, and a linear head."""

    def __init__(self, config: SkillDiffuserConfig):
        super().__init__()
        self.images = ObservationEncoder(config, images_only=True)
        self.head = nn.Linear(config.hidden_dim, config.env_state_feature.shape[0])

    def forward(self, frames: dict[str, Tensor]) -> Tensor:
        """Frames (B, C, H, W) per camera -> estimated environment state (B, env_dim), normalized as the data's."""
        embedding = self.images({key: value.unsqueeze(1) for key, value in frames.items()})[:, 0]  # (B, hidden)
        return self.head(embedding)
