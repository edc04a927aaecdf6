"""Evaluation environments registered with lerobot (`--env.type=...`) by the plugin import."""

from .lorel.config import LorelEnvConfig
from .mt10 import MT10EnvConfig

__all__ = ["LorelEnvConfig", "MT10EnvConfig"]
