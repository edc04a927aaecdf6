"""The frame of an env's last observation, given again while the scene has not moved.

lerobot-eval calls `env.render()` after every step of the episodes it writes as videos (the first 10
of each task), and the observation of that step has drawn the same frame already: the same camera at
the same size. On a CPU renderer (Mesa) drawing a frame costs as much as the rest of a step, so the
second drawing makes those steps twice as slow. Neither gymnasium nor lerobot keeps the frame, hence
this cache. A package of its own, importing nothing of ours, so that `envs.mt10_env` and `envs.lorel`
share it without an import cycle (`tests/test_layers.py`), as `envs.gl`.
"""

from collections.abc import Callable

import mujoco
import numpy as np


def _scene_state(data: mujoco.MjData) -> np.ndarray:
    """What a frame shows, flattened: time, joint positions, mocap poses and site positions.

    Meta-World moves its goal markers by writing `site_xpos` and the hands by their mocap bodies;
    anything else that moves goes through the physics, which advances `time`.
    """
    return np.concatenate(
        ([data.time], data.qpos, data.mocap_pos.ravel(), data.mocap_quat.ravel(), data.site_xpos.ravel())
    )


class FrameCache:
    """The last frame drawn and the scene state it shows."""

    def __init__(self):
        self._state: np.ndarray | None = None
        self._frame: np.ndarray | None = None

    def store(self, data: mujoco.MjData, frame: np.ndarray) -> None:
        self._state = _scene_state(data)
        self._frame = frame.copy()

    def frame_or_draw(self, data: mujoco.MjData, draw: Callable[[], np.ndarray]) -> np.ndarray:
        """A copy of the stored frame (H, W, 3) if `data` is still in the state it shows, else `draw()`'s,
        stored."""
        if self._frame is not None and np.array_equal(self._state, _scene_state(data)):
            return self._frame.copy()
        frame = draw()
        self.store(data, frame)
        return frame
