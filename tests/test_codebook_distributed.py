"""The skill codebook stays identical across ranks of a multi-process (DDP-style) run."""

import os

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from lerobot_skilldiffuser.skills import SkillCodebook
from tiny_setup import tiny_config

WORLD_SIZE = 2
STEPS = 3


def _train_codebook_on_rank(rank: int, port: int, results: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=WORLD_SIZE)
    try:
        # Built after the process group exists, as lerobot-train does under `accelerate launch`.
        codebook = SkillCodebook(tiny_config("unused-text-encoder")).train()
        torch.manual_seed(rank)  # every rank sees different data
        codebook(torch.randn(32, codebook.vq.dim) + 3.0 * rank)  # k-means initialisation
        initialised = codebook.codes.clone()
        for _ in range(STEPS):
            codebook(torch.randn(32, codebook.vq.dim) + 3.0 * rank)
        gathered = [torch.empty_like(codebook.codes) for _ in range(WORLD_SIZE)]
        dist.all_gather(gathered, codebook.codes.contiguous())
        results[rank] = {
            "codes": [g.clone() for g in gathered],
            "moved": not torch.allclose(codebook.codes, initialised),
        }
    finally:
        dist.destroy_process_group()


def test_codebook_is_identical_on_every_rank():
    port = 29500 + os.getpid() % 1000
    with mp.get_context("spawn").Manager() as manager:
        results = manager.dict()
        mp.spawn(_train_codebook_on_rank, args=(port, results), nprocs=WORLD_SIZE, join=True)
        results = dict(results)
    for rank in range(WORLD_SIZE):
        assert results[rank]["moved"]
        codes = results[rank]["codes"]
        for other in codes[1:]:
            assert torch.equal(codes[0], other)
