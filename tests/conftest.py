"""Shared test setup: headless rendering, a tiny local text encoder, a tiny lerobot-train checkpoint."""

import os

import pytest
import torch

from lerobot_skilldiffuser.envs.gl import default_to_headless_gl

# Before any test module imports mujoco: headless rendering for every env, lerobot's own included.
default_to_headless_gl()
# One torch thread per process, the tests' subprocesses included: pytest runs one worker per core, and
# the tiny networks run many times slower on threads fighting for the cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

from tiny_setup import make_tiny_text_encoder, train_tiny_checkpoint  # noqa: E402


@pytest.fixture(scope="session")
def text_encoder(tmp_path_factory):
    return make_tiny_text_encoder(tmp_path_factory.mktemp("text_encoder"))


@pytest.fixture(scope="session")
def trained(tmp_path_factory, text_encoder):
    """{"dataset", "checkpoint", "output_dir"} of one real lerobot-train run on a tiny dataset."""
    return train_tiny_checkpoint(tmp_path_factory.mktemp("trained"), text_encoder)
