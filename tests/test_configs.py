"""The training configs (the paper's two setups, the CPU benchmark's pair) load through lerobot's own
parser and train."""

import json
from pathlib import Path

import pytest

from tiny_setup import LEROBOT_TRAIN, make_tiny_dataset, run_command

CONFIGS = Path(__file__).parent.parent / "configs"


@pytest.fixture(scope="module")
def dataset_with_goal(tmp_path_factory):
    """Tiny data recording an environment state, as `skilldiffuser-convert mt10` records the goal by default."""
    return make_tiny_dataset(tmp_path_factory.mktemp("goal") / "dataset", env_state_dim=3)


@pytest.mark.parametrize("name", ["lorel_sawyer", "mt10", "mt10_cpu", "lorel_cpu"])
def test_skilldiffuser_config_trains_two_steps(name, dataset_with_goal, text_encoder, tmp_path):
    config_path = CONFIGS / f"{name}.json"
    paper = json.loads(config_path.read_text())
    output_dir = tmp_path / "train"
    run_command(
        [
            LEROBOT_TRAIN,
            f"--config_path={config_path}",
            "--dataset.repo_id=local/tiny",
            f"--dataset.root={dataset_with_goal}",
            f"--output_dir={output_dir}",
            "--steps=2",
            "--save_freq=2",
            "--batch_size=2",
            "--num_workers=0",
            "--wandb.enable=false",
            "--policy.device=cpu",
            # The paper's distilbert would need the Hub; the rest of the model is full size.
            f"--policy.text_encoder_name={text_encoder}",
        ]
    )
    saved = json.loads((output_dir / "checkpoints" / "000002" / "pretrained_model" / "train_config.json").read_text())
    for key, value in paper["policy"].items():
        if key != "text_encoder_name":
            assert saved["policy"][key] == value, key
    assert saved["batch_size"] == 2 and saved["steps"] == 2  # CLI overrides win over the file
    assert saved["scheduler"]["num_warmup_steps"] == paper["policy"]["scheduler_warmup_steps"]
    assert saved["scheduler"]["name"] == saved["policy"]["scheduler_name"]  # the config's schedule runs


def test_cpu_diffusion_baseline_config_trains_two_steps(trained, tmp_path):
    config_path = CONFIGS / "mt10_cpu_diffusion.json"
    baseline = json.loads(config_path.read_text())
    output_dir = tmp_path / "train"
    run_command(
        [
            LEROBOT_TRAIN,
            f"--config_path={config_path}",
            "--dataset.repo_id=local/tiny",
            f"--dataset.root={trained['dataset']}",
            f"--output_dir={output_dir}",
            "--steps=2",
            "--save_freq=2",
            "--batch_size=2",
            "--num_workers=0",
            "--policy.device=cpu",
        ]
    )
    saved = json.loads((output_dir / "checkpoints" / "000002" / "pretrained_model" / "train_config.json").read_text())
    assert saved["policy"]["type"] == "diffusion"
    for key, value in baseline["policy"].items():
        assert saved["policy"][key] == value, key
