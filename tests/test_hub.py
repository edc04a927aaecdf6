"""Hub round trips without a network: a push with only the upload calls intercepted, and loading
by repo id from a Hugging Face cache with HF_HUB_OFFLINE=1."""

import json
import re
import sys
import textwrap
from pathlib import Path

import pytest

from tiny_setup import (
    ACTION_DIM,
    LEROBOT_TRAIN,
    REPO_ID,
    lerobot_train_args,
    populate_hub_cache,
    run_command,
    tiny_policy_cli_args,
)

# Runs lerobot-train in-process with HfApi's two network calls replaced by recorders that copy
# each uploaded folder to UPLOADS/<n>/.
PUSH_RECORDER = """
import json, shutil, sys
from pathlib import Path
from types import SimpleNamespace
from huggingface_hub import HfApi

uploads = Path(sys.argv[1])
sys.argv = ["lerobot-train", *sys.argv[2:]]

def create_repo(self, repo_id, **kwargs):
    return SimpleNamespace(repo_id=repo_id)

def upload_folder(self, repo_id, folder_path, **kwargs):
    target = uploads / str(len(list(uploads.iterdir())))
    shutil.copytree(folder_path, target)
    (target / ".upload.json").write_text(json.dumps({"repo_id": repo_id, **{k: v for k, v in kwargs.items() if isinstance(v, (str, list))}}))
    return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"), oid="0" * 40)

HfApi.create_repo = create_repo
HfApi.upload_folder = upload_folder
from lerobot.scripts.lerobot_train import main
main()
"""


def uploaded_files(folder: Path, allow_patterns: list[str] | None) -> set[str]:
    files = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != ".upload.json"}
    if allow_patterns is None:
        return files
    return {f for f in files if any(Path(f).match(pattern) for pattern in allow_patterns)}


@pytest.fixture(scope="module")
def pushed(tmp_path_factory, text_encoder, trained):
    root = tmp_path_factory.mktemp("push")
    uploads = root / "uploads"
    uploads.mkdir()
    output_dir = root / "train"
    command = [
        "--policy.type=skilldiffuser",
        "--policy.push_to_hub=true",
        f"--policy.repo_id={REPO_ID}",
        "--policy.tags=[tiny]",
        "--policy.device=cpu",
        *lerobot_train_args(trained["dataset"], output_dir),
        *tiny_policy_cli_args(text_encoder),
    ]
    run_command([sys.executable, "-c", PUSH_RECORDER, str(uploads), *command])
    pushes = []
    for folder in sorted(uploads.iterdir(), key=lambda p: int(p.name)):
        meta = json.loads((folder / ".upload.json").read_text())
        pushes.append({"repo_id": meta["repo_id"], "files": uploaded_files(folder, meta.get("allow_patterns")), "dir": folder})
    return pushes


def test_training_push_uploads_weights_config_card_and_both_processors(pushed):
    assert [push["repo_id"] for push in pushed] == [REPO_ID] * 3
    model, preprocessor, postprocessor = (push["files"] for push in pushed)
    assert model == {"config.json", "model.safetensors", "train_config.json", "README.md"}
    assert "policy_preprocessor.json" in preprocessor
    assert {f for f in preprocessor if f.endswith(".safetensors")} == {
        "policy_preprocessor_step_4_normalizer_processor.safetensors"
    }
    assert "policy_postprocessor.json" in postprocessor
    assert {f for f in postprocessor if f.endswith(".safetensors")} == {
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
    }


def test_model_card_names_paper_dataset_command_codebook_and_tags(pushed):
    card = (pushed[0]["dir"] / "README.md").read_text()
    assert "SkillDiffuser: Interpretable Hierarchical Planning via Skill Abstractions" in card
    assert "liang2024skilldiffuser" in card
    assert "`local/tiny` (4 episodes, 40 frames at 10 fps)" in card
    assert "lerobot-train --policy.type=skilldiffuser --policy.push_to_hub=true" in card
    assert f"--policy.repo_id={REPO_ID}" in card
    codes_used = re.search(r"(\d+) of 4 skills hold at least 1\.0% of the", card)
    assert codes_used is not None
    shares = [(int(skill), float(share)) for skill, share in re.findall(r"^\| (\d+) \| ([\d.]+)% \|$", card, re.M)]
    assert [skill for skill, _ in shares] == [0, 1, 2, 3]
    assert sum(share for _, share in shares) == pytest.approx(100.0, abs=0.3)  # rounded to 0.1% each
    assert int(codes_used.group(1)) == sum(share >= 1.0 for _, share in shares)
    assert "Not evaluated yet" in card
    header = card.split("---")[1]
    for tag in ("robotics", "lerobot", "skilldiffuser", "tiny"):
        assert f"- {tag}" in header
    assert "library_name: lerobot" in header and "datasets: local/tiny" in header


def test_load_by_repo_id_from_the_hub_cache_offline(trained, tmp_path):
    populate_hub_cache(tmp_path / "hf", REPO_ID, trained["checkpoint"])
    code = f"""
        import torch
        from lerobot.utils.import_utils import register_third_party_plugins
        register_third_party_plugins()
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy

        policy = SkillDiffuserPolicy.from_pretrained({REPO_ID!r})
        config = PreTrainedConfig.from_pretrained({REPO_ID!r})
        preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path={REPO_ID!r})
        observation = {{"observation.image": torch.rand(3, 24, 24), "task": "open drawer"}}
        print(tuple(postprocessor(policy.select_action(preprocessor(observation))).shape))
        """
    result = run_command([sys.executable, "-c", textwrap.dedent(code)], env={"HF_HOME": str(tmp_path / "hf")})
    assert result.stdout.strip().splitlines()[-1] == f"(1, {ACTION_DIM})"


def test_fine_tune_from_repo_id_offline(trained, tmp_path):
    populate_hub_cache(tmp_path / "hf", REPO_ID, trained["checkpoint"])
    output_dir = tmp_path / "finetune"
    run_command(
        [
            LEROBOT_TRAIN,
            f"--policy.path={REPO_ID}",
            "--policy.push_to_hub=false",
            *lerobot_train_args(trained["dataset"], output_dir, steps=1),
        ],
        env={"HF_HOME": str(tmp_path / "hf")},
    )
    config = json.loads((output_dir / "checkpoints" / "000001" / "pretrained_model" / "config.json").read_text())
    assert config["type"] == "skilldiffuser"
