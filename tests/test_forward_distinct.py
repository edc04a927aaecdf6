"""`forward_distinct`: one forward per distinct row, the full forward's outputs and gradients."""

import torch
from torch import nn

from lerobot_skilldiffuser.nn_utils import forward_distinct


class TwoCameraNet(nn.Module):
    """A conv net over two named inputs that records how many rows each forward gets."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)
        self.head = nn.Linear(4 * 4 * 4 + 2, 2)
        self.rows_seen: list[int] = []

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        self.rows_seen.append(len(inputs["image"]))
        features = torch.cat([self.conv(inputs["image"]).flatten(1), inputs["state"]], dim=1)
        return self.head(features)


def test_it_matches_the_full_forward_from_the_distinct_rows_only():
    torch.manual_seed(0)
    network = TwoCameraNet()
    images, states = torch.rand(3, 3, 6, 6), torch.rand(3, 2)
    # Rows 0 and 2 differ only in the state, so both are kept; row 1 comes three times (rows 1, 3, 4).
    inputs = {"image": images[[0, 2, 0, 2, 2]], "state": states[[0, 2, 1, 2, 2]]}
    target = torch.rand(5, 2)

    full = network(inputs)
    full_gradients = torch.autograd.grad(((full - target) ** 2).mean(), list(network.parameters()))
    distinct = forward_distinct(network, inputs)
    distinct_gradients = torch.autograd.grad(((distinct - target) ** 2).mean(), list(network.parameters()))

    assert network.rows_seen == [5, 3]
    torch.testing.assert_close(distinct, full)
    for ours, theirs in zip(distinct_gradients, full_gradients, strict=True):
        torch.testing.assert_close(ours, theirs)
