"""LOReL's data.hdf5: check its layout and values, and stream it in chunks of episodes.

Layout of the LOReL release, N episodes of T steps:
    sim/ims      (N, T, H, W, 3 * views) float32 in [0, 1], the frame before action t (render / 255)
    sim/actions  (N, T, 5) float
    sim/state    (N, T, 15) float, MuJoCo qpos (Franka: (N, T, D), layout undocumented)
The Sawyer file has one 64x64 view; the Franka file has 4 views stacked along the channels.
"""

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from dataset_conversion.configs import Robot
from dataset_conversion.errors import ConversionInputError
from lerobot_skilldiffuser.envs.lorel.data_format import (
    ACTION_DIM,
    ACTIONS_KEY,
    CAMERA_VIEWS,
    IMAGES_KEY,
    PIXEL_SCALE,
    RGB_CHANNELS,
    STATE_DIM,
    STATES_KEY,
)

IMAGE_DTYPE = np.dtype(np.float32)


@dataclass(frozen=True)
class LorelLayout:
    num_episodes: int  # N, episodes in the file
    episode_length: int  # T
    image_shape: tuple[int, int, int]  # (H, W, 3 * views)
    num_views: int
    state_dim: int


@dataclass
class EpisodeChunk:
    first_episode: int  # index of images[0] in the file
    images: np.ndarray  # (n, T, H, W, 3 * views) float32
    actions: np.ndarray  # (n, T, 5)
    states: np.ndarray  # (n, T, state_dim)


def to_uint8_image(images: np.ndarray) -> np.ndarray:
    """float32 frames in [0, 1] to uint8: x * 255 in float32, rounded half to even (np.rint).

    For a frame stored as render / 255 this gives back the rendered uint8 frame exactly.
    """
    return np.rint(images * np.float32(PIXEL_SCALE)).astype(np.uint8)


def inspect_layout(path: Path, robot: Robot) -> LorelLayout:
    """Check that the file has the three keys with matching ranks, shapes and dtypes."""
    if not path.is_file():
        raise ConversionInputError(f"{path}: no such file (--hdf5)")
    try:
        file = h5py.File(path, "r")
    except OSError as err:
        raise ConversionInputError(f"{path}: not a readable HDF5 file ({err})") from err
    with file:
        datasets = _datasets(path, file)
        images, actions, states = datasets[IMAGES_KEY], datasets[ACTIONS_KEY], datasets[STATES_KEY]
        num_views = CAMERA_VIEWS[robot]
        state_dim = STATE_DIM if robot == "sawyer" else "D"
        _check_shape(path, IMAGES_KEY, images, ("N", "T", "H", "W", RGB_CHANNELS * num_views))
        _check_shape(path, ACTIONS_KEY, actions, ("N", "T", ACTION_DIM))
        _check_shape(path, STATES_KEY, states, ("N", "T", state_dim))
        for key, dataset in ((ACTIONS_KEY, actions), (STATES_KEY, states)):
            if dataset.shape[:2] != images.shape[:2]:
                raise ConversionInputError(
                    f"{path}: key '{key}' has (episodes, steps) = {dataset.shape[:2]};"
                    f" expected {images.shape[:2]} as in '{IMAGES_KEY}'"
                )
            if dataset.dtype.kind != "f":
                raise ConversionInputError(f"{path}: key '{key}' has dtype {dataset.dtype}; expected float32")
        if images.dtype != IMAGE_DTYPE:
            raise ConversionInputError(
                f"{path}: key '{IMAGES_KEY}' has dtype {images.dtype}; expected float32 in [0, 1]"
            )
        num_episodes, episode_length, height, width, channels = images.shape
        if num_episodes == 0 or episode_length == 0:
            raise ConversionInputError(
                f"{path}: key '{IMAGES_KEY}' has shape {images.shape}; expected at least one episode of one step"
            )
        return LorelLayout(
            num_episodes=num_episodes,
            episode_length=episode_length,
            image_shape=(height, width, channels),
            num_views=num_views,
            state_dim=states.shape[-1],
        )


def iter_chunks(path: Path, start: int, stop: int, chunk_episodes: int) -> Iterator[EpisodeChunk]:
    """Episodes [start, stop), `chunk_episodes` at a time: only one chunk is in memory."""
    with h5py.File(path, "r") as file:
        for first in range(start, stop, chunk_episodes):
            last = min(first + chunk_episodes, stop)
            yield EpisodeChunk(
                first_episode=first,
                images=file[IMAGES_KEY][first:last],
                actions=file[ACTIONS_KEY][first:last],
                states=file[STATES_KEY][first:last],
            )


def check_chunk_values(path: Path, chunk: EpisodeChunk) -> None:
    """Finite actions and states, images in [0, 1]."""
    for key, values in ((ACTIONS_KEY, chunk.actions), (STATES_KEY, chunk.states)):
        _check_finite(path, key, values, chunk.first_episode)
    _check_image_range(path, chunk.images, chunk.first_episode)


def _datasets(path: Path, file: h5py.File) -> dict[str, h5py.Dataset]:
    found: list[str] = []
    file.visititems(lambda name, node: found.append(name) if isinstance(node, h5py.Dataset) else None)
    missing = [key for key in (IMAGES_KEY, ACTIONS_KEY, STATES_KEY) if key not in found]
    if missing:
        raise ConversionInputError(
            f"{path}: missing key '{missing[0]}'; expected datasets {IMAGES_KEY}, {ACTIONS_KEY}, {STATES_KEY}"
            f" (found: {', '.join(found) or 'none'})"
        )
    return {key: file[key] for key in (IMAGES_KEY, ACTIONS_KEY, STATES_KEY)}


def _check_shape(path: Path, key: str, dataset: h5py.Dataset, expected: tuple[int | str, ...]) -> None:
    fixed_dims_match = all(
        isinstance(want, str) or have == want for have, want in zip(dataset.shape, expected, strict=False)
    )
    if dataset.ndim != len(expected) or not fixed_dims_match:
        pretty = ", ".join(str(dim) for dim in expected)
        raise ConversionInputError(f"{path}: key '{key}' has shape {dataset.shape}; expected ({pretty})")


def _check_finite(path: Path, key: str, values: np.ndarray, first_episode: int) -> None:
    finite = np.isfinite(values)  # (n, T, D)
    if finite.all():
        return
    episode, step, dim = np.argwhere(~finite)[0]
    raise ConversionInputError(
        f"{path}: key '{key}', episode {first_episode + episode}, step {step}, dimension {dim}:"
        f" {values[episode, step, dim]}; expected finite values"
    )


def _check_image_range(path: Path, images: np.ndarray, first_episode: int) -> None:
    # NaN fails both comparisons, so this also catches NaN frames.
    if images.min() >= 0 and images.max() <= 1:
        return
    in_range = ((images >= 0) & (images <= 1)).reshape(len(images), -1).all(axis=1)  # (n,)
    episode = int(np.flatnonzero(~in_range)[0])
    frames = images[episode]
    found = "NaN" if np.isnan(frames).any() else f"values in [{frames.min():g}, {frames.max():g}]"
    raise ConversionInputError(
        f"{path}: key '{IMAGES_KEY}', episode {first_episode + episode}: {found}; expected float32 in [0, 1]"
    )
