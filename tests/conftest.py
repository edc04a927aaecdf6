"""Shared test setup: headless rendering, a tiny local text encoder, a tiny lerobot-train checkpoint."""

import pytest

from lerobot_skilldiffuser.envs.gl import default_to_headless_gl

# Before any test module imports mujoco: headless rendering for every env, lerobot's own included.
default_to_headless_gl()

from tiny_setup import make_tiny_text_encoder, train_tiny_checkpoint  # noqa: E402


@pytest.fixture(scope="session")
def text_encoder(tmp_path_factory):
    return make_tiny_text_encoder(tmp_path_factory.mktemp("text_encoder"))


@pytest.fixture(scope="session")
def trained(tmp_path_factory, text_encoder):
    """{"dataset", "checkpoint", "output_dir"} of one real lerobot-train run on a tiny dataset."""
    return train_tiny_checkpoint(tmp_path_factory.mktemp("trained"), text_encoder)
