"""The policy through lerobot's own entry points: plugin discovery, lerobot-train, checkpoint reloads."""

import json
import os
import subprocess
import sys
import textwrap

import torch
from safetensors.torch import load_file

from tiny_setup import (
    ACTION_DIM,
    LEROBOT_TRAIN,
    lerobot_train_args,
    make_tiny_dataset,
    run_command,
    tiny_policy_cli_args,
)


def run_python(code: str) -> str:
    return run_command([sys.executable, "-c", textwrap.dedent(code)]).stdout


def test_plugin_is_discovered_by_lerobot_in_a_fresh_process():
    out = run_python(
        """
        from lerobot.utils.import_utils import register_third_party_plugins
        register_third_party_plugins()
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class
        assert "skilldiffuser" in PreTrainedConfig.get_known_choices()
        print(get_policy_class("skilldiffuser").__name__)
        """
    )
    assert out.strip().splitlines()[-1] == "SkillDiffuserPolicy"


def test_lerobot_train_writes_a_complete_checkpoint(trained):
    checkpoint = trained["checkpoint"]
    for name in (
        "config.json",
        "model.safetensors",
        "train_config.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    ):
        assert (checkpoint / name).is_file(), name
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "skilldiffuser"
    steps = [step["registry_name"] for step in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]]
    assert steps[0] == "skilldiffuser_instruction_check"


def test_checkpoint_reloads_in_a_fresh_process_and_acts(trained):
    out = run_python(
        f"""
        import torch
        from lerobot.utils.import_utils import register_third_party_plugins
        register_third_party_plugins()
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        path = {str(trained["checkpoint"])!r}
        config = PreTrainedConfig.from_pretrained(path)
        policy = get_policy_class(config.type).from_pretrained(path)
        preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=path)
        frame = LeRobotDataset("local/tiny", root={str(trained["dataset"])!r})[0]
        observation = {{k: v for k, v in frame.items() if k.startswith("observation.")}}
        observation["task"] = frame["task"]
        action = postprocessor(policy.select_action(preprocessor(observation)))
        print(tuple(action.shape), policy.current_skill.tolist())
        """
    )
    shape, skill = out.strip().splitlines()[-1].split(") ")
    assert shape + ")" == f"(1, {ACTION_DIM})"
    assert 0 <= json.loads(skill)[0] < 4


def test_fine_tuning_from_policy_path(trained):
    output_dir = trained["output_dir"].parent / "finetune"
    run_command(
        [
            LEROBOT_TRAIN,
            f"--policy.path={trained['checkpoint']}",
            "--policy.push_to_hub=false",
            *lerobot_train_args(trained["dataset"], output_dir, steps=1),
        ]
    )
    assert (output_dir / "checkpoints" / "000001" / "pretrained_model" / "model.safetensors").is_file()


def test_eval_time_overrides_reach_the_loaded_policy(trained):
    """`lerobot-eval --policy.path=DIR --policy.guidance_weight=1.8 ...` parses overrides like this."""
    from diffusers import DDIMScheduler
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy

    overrides = ["--guidance_weight=1.8", "--noise_scheduler_type=DDIM", "--num_inference_steps=5"]
    config = PreTrainedConfig.from_pretrained(trained["checkpoint"], cli_overrides=overrides)
    policy = SkillDiffuserPolicy.from_pretrained(trained["checkpoint"], config=config)
    assert policy.model.config.guidance_weight == 1.8
    assert isinstance(policy.model.sampler(), DDIMScheduler)
    assert policy.model.config.num_inference_steps == 5


def test_resume_continues_exactly(tmp_path, text_encoder):
    """2 steps then `--resume=true` to 4 gives the weights of 4 steps straight: model, codebook (its
    EMA buffers and k-means state), EMA planner and its step counter, optimizer and scheduler."""
    dataset = make_tiny_dataset(tmp_path / "dataset", episodes=2, frames=6)  # 2 x (6 - 3) samples
    common = [
        "--policy.type=skilldiffuser",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        *tiny_policy_cli_args(text_encoder),
        "--policy.planner_ema_decay=0.9",
        "--policy.planner_ema_start_step=1",
        "--policy.planner_ema_update_every=1",
        "--seed=0",
    ]

    def train(output_dir, steps: int) -> None:
        # The batch is the whole dataset: one batch per epoch.
        args = lerobot_train_args(dataset, output_dir, steps, batch_size=6, save_freq=2)
        run_command([LEROBOT_TRAIN, *common, *args])

    train(tmp_path / "straight", steps=4)
    train(tmp_path / "resumed", steps=2)
    config = tmp_path / "resumed" / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    run_command([LEROBOT_TRAIN, f"--config_path={config}", "--resume=true", "--steps=4"])

    def weights(run: str) -> dict:
        return load_file(tmp_path / run / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors")

    straight, resumed = weights("straight"), weights("resumed")
    assert straight.keys() == resumed.keys()
    assert any(key.startswith("model.codebook") for key in straight) and any("ema" in key for key in straight)
    differences = {key: (straight[key].float() - resumed[key].float()).abs().max().item() for key in straight}
    assert max(differences.values()) <= 1e-5, sorted(differences.items(), key=lambda item: -item[1])[:5]
    first = load_file(tmp_path / "resumed" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors")
    assert any(not torch.equal(first[key], resumed[key]) for key in first)  # the resumed run did train


def test_lerobot_train_on_a_dataset_without_a_camera_ends_with_our_error(tmp_path, text_encoder):
    dataset = make_tiny_dataset(tmp_path / "dataset", episodes=2, frames=6, with_camera=False)
    result = subprocess.run(
        [
            LEROBOT_TRAIN,
            "--policy.type=skilldiffuser",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            *tiny_policy_cli_args(text_encoder),
            *lerobot_train_args(dataset, tmp_path / "train", steps=1),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert result.returncode != 0
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("ValueError: SkillDiffuser plans from camera images")
    assert "observation.state" in last_line
