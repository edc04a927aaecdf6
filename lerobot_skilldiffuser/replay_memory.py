"""A fixed-size memory of training samples, replayed to a network that sees too few of them a step."""

import torch
from torch import Tensor


class ReplayMemory:
    """A ring buffer of named tensors: `add` stores rows over the oldest once full, `sample` draws rows
    uniformly with replacement. Not a module: it holds no parameters and is not saved with a checkpoint.

    Written here because lerobot's replay buffer (`lerobot.rl.buffer`) stores RL transitions (state,
    action, reward, done), not named tensors of any shape.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"A replay memory needs a capacity of at least 1. Got {capacity=}")
        self.capacity = capacity
        self.storage: dict[str, Tensor] = {}  # per name (capacity, ...), allocated on the first `add`
        self.size = 0
        self.next_slot = 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: dict[str, Tensor]) -> None:
        """Store each tensor's rows (N, ...), detached; the same names and N every time."""
        first = next(iter(rows.values()))
        if not self.storage:
            self.storage = {name: value.new_empty((self.capacity, *value.shape[1:])) for name, value in rows.items()}
        if rows.keys() != self.storage.keys():
            raise ValueError(f"The memory holds {sorted(self.storage)}; got {sorted(rows)}")
        count = min(len(first), self.capacity)  # more rows than slots: the last ones
        slots = (self.next_slot + torch.arange(count, device=first.device)) % self.capacity
        for name, value in rows.items():
            self.storage[name][slots] = value[-count:].detach()
        self.next_slot = (self.next_slot + count) % self.capacity
        self.size = min(self.size + count, self.capacity)

    def sample(self, count: int) -> dict[str, Tensor]:
        """`count` rows (count, ...) per name, drawn uniformly with replacement from those stored."""
        if self.size == 0:
            raise ValueError("The replay memory is empty: `add` rows before sampling.")
        first = next(iter(self.storage.values()))
        rows = torch.randint(0, self.size, (count,), device=first.device)
        return {name: value[rows] for name, value in self.storage.items()}
