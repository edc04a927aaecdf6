"""Shared test setup: headless rendering, a tiny local text encoder, a tiny lerobot-train checkpoint."""

import os

import pytest

# Headless rendering for every MuJoCo env in the tests, lerobot's own included (read at the first frame).
os.environ.setdefault("MUJOCO_GL", "egl")

from tiny_setup import make_tiny_text_encoder, train_tiny_checkpoint


@pytest.fixture(scope="session")
def text_encoder(tmp_path_factory):
    return make_tiny_text_encoder(tmp_path_factory.mktemp("text_encoder"))


@pytest.fixture(scope="session")
def trained(tmp_path_factory, text_encoder):
    """{"dataset", "checkpoint", "output_dir"} of one real lerobot-train run on a tiny dataset."""
    return train_tiny_checkpoint(tmp_path_factory.mktemp("trained"), text_encoder)
