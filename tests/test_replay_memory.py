"""`ReplayMemory`: the ring buffer that replays episode-start frames to the environment-state estimator."""

import pytest
import torch

from lerobot_skilldiffuser.replay_memory import ReplayMemory


def rows(start: int, count: int) -> dict[str, torch.Tensor]:
    values = torch.arange(start, start + count, dtype=torch.float32)
    return {"frame": values.view(-1, 1, 1).expand(-1, 2, 2).clone(), "state": values.unsqueeze(1)}


def test_it_keeps_the_last_rows_and_samples_only_stored_ones():
    memory = ReplayMemory(capacity=5)
    memory.add(rows(0, 3))
    assert len(memory) == 3
    assert set(memory.sample(200)["state"].flatten().tolist()) == {0.0, 1.0, 2.0}
    memory.add(rows(3, 4))  # 7 rows into 5 slots: 0 and 1 are overwritten
    assert len(memory) == 5
    sample = memory.sample(500)
    assert set(sample["state"].flatten().tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}
    assert sample["frame"].shape == (500, 2, 2)
    torch.testing.assert_close(sample["frame"][:, 0, 0], sample["state"][:, 0])  # rows stay together
    memory.add(rows(10, 8))  # more rows than slots: the last five
    assert set(memory.sample(500)["state"].flatten().tolist()) == {13.0, 14.0, 15.0, 16.0, 17.0}


def test_it_stores_detached_copies():
    memory = ReplayMemory(capacity=4)
    added = {"state": torch.ones(2, 3, requires_grad=True)}
    memory.add(added)
    with torch.no_grad():
        added["state"].mul_(5)
    sample = memory.sample(10)["state"]
    assert not sample.requires_grad and torch.equal(sample, torch.ones(10, 3))


def test_bad_use_is_refused():
    with pytest.raises(ValueError, match="capacity of at least 1"):
        ReplayMemory(capacity=0)
    memory = ReplayMemory(capacity=4)
    with pytest.raises(ValueError, match="empty"):
        memory.sample(1)
    memory.add(rows(0, 2))
    with pytest.raises(ValueError, match="holds"):
        memory.add({"state": torch.zeros(2, 1)})
