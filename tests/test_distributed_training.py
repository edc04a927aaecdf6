"""Two-process CPU training through the real lerobot-train (torchrun): the skill codebook and the
weights end identical on both ranks."""

import sys
from pathlib import Path

import torch

from tiny_setup import lerobot_train_args, run_command, tiny_policy_cli_args

TORCHRUN = str(Path(sys.executable).parent / "torchrun")
STEPS = 4

# lerobot-train (its `main`, as the console script runs it), with the policy's `update()` (called after every optimizer step) also saving
# this rank's codebook and planner weights to DUMP_DIR/rank<k>.pt.
RANK_DUMPER = """
import os, sys, torch
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy

dump_dir = os.environ["DUMP_DIR"]
original_update = SkillDiffuserPolicy.update

def update_and_dump(self):
    original_update(self)
    state = {"codes": self.model.codebook.codes.detach().clone(),
             "planner": {k: v.detach().clone() for k, v in self.model.planner.state_dict().items()},
             "step": int(self.model.planner_ema_step)}
    torch.save(state, os.path.join(dump_dir, f"rank{os.environ['RANK']}.pt"))

SkillDiffuserPolicy.update = update_and_dump
from lerobot.scripts.lerobot_train import main
main()
"""


def test_two_process_training_keeps_ranks_identical(trained, text_encoder, tmp_path):
    script = tmp_path / "train_and_dump.py"
    script.write_text(RANK_DUMPER)
    dumps = tmp_path / "dumps"
    dumps.mkdir()
    result = run_command(
        [
            TORCHRUN,
            "--standalone",
            "--nproc_per_node=2",
            str(script),
            "--policy.type=skilldiffuser",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            *lerobot_train_args(trained["dataset"], tmp_path / "train", steps=STEPS),
            *tiny_policy_cli_args(text_encoder),
        ],
        env={"DUMP_DIR": str(dumps), "OMP_NUM_THREADS": "1"},
    )
    assert "Effective batch size: 4 x 2 = 8" in result.stdout + result.stderr
    rank0, rank1 = (torch.load(dumps / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert rank0["step"] == rank1["step"] == STEPS
    assert torch.equal(rank0["codes"], rank1["codes"])
    assert rank0["codes"].abs().sum() > 0  # initialised by k-means, not the zero init
    for key, value in rank0["planner"].items():
        assert torch.equal(value, rank1["planner"][key]), key
