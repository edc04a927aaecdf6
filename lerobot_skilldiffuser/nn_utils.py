"""Small building blocks shared by the SkillDiffuser modules."""

from torch import nn


def make_mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers of widths dims[0] -> ... -> dims[-1], with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)
