"""Evaluation environments registered with lerobot (`--env.type=...`) by the plugin import."""

from .mt10 import MT10EnvConfig

__all__ = ["MT10EnvConfig"]
