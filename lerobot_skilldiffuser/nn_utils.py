"""Small building blocks shared by the SkillDiffuser modules."""

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn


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


def forward_distinct(network: nn.Module, inputs: dict[str, Tensor]) -> Tensor:
    """`network(inputs)` (N, ...) for inputs of N rows (N, ...) per key, run once per distinct row.

    Rows equal in every key get the same output, gathered from one forward; its backward sums their
    gradients, so loss and gradients are those of the full forward. For deterministic networks only
    (no dropout, no per-row random augmentation).
    """
    keys = list(inputs)
    rows = len(inputs[keys[0]])
    flat = torch.cat([inputs[key].reshape(rows, -1) for key in keys], dim=1)  # (N, sum of widths)
    distinct, inverse = torch.unique(flat, dim=0, return_inverse=True)  # (U, sum of widths), (N,)
    widths = [inputs[key][0].numel() for key in keys]
    columns = torch.split(distinct, widths, dim=1)
    distinct_inputs = {key: part.reshape(-1, *inputs[key].shape[1:]) for key, part in zip(keys, columns, strict=True)}
    return network(distinct_inputs)[inverse]
