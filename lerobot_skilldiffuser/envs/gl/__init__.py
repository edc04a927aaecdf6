"""MUJOCO_GL, the one rule: the user's value wins; unset, our envs render with EGL, which needs no display.

mujoco picks its OpenGL backend from MUJOCO_GL when it is first imported (gymnasium's renderer, which
metaworld uses, when it renders the first frame). So `default_to_headless_gl` runs where an env is
made, before the module that imports mujoco: in the env factories and the collectors, never when
a module of this package is imported. A package of its own, importing nothing of ours, so that
`envs.mt10_rendering` and `envs.lorel` share it without an import cycle (`tests/test_layers.py`).
"""

import os

HEADLESS_GL_BACKEND = "egl"


def default_to_headless_gl() -> None:
    """Set MUJOCO_GL to EGL unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", HEADLESS_GL_BACKEND)
