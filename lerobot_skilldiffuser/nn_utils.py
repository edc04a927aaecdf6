"""Small building blocks shared by the SkillDiffuser modules."""

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn


def make_mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers of widths dims[0] -> ... -> dims[-1], with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


@contextmanager
def evaluation_mode(module: nn.Module) -> Iterator[nn.Module]:
    """Run `module` in eval mode (no dropout, codebook read-only), then restore its mode."""
    was_training = module.training
    module.eval()
    try:
        yield module
    finally:
        module.train(was_training)
