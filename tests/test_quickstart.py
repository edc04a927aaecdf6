"""End to end through the real console scripts: collect MT10 demos, lerobot-train, lerobot-eval, summary;
then lerobot-eval of the same checkpoint by repo id from an offline Hub cache."""

import json
import subprocess
import sys
from pathlib import Path

from tiny_setup import REPO_ID, populate_hub_cache, run_command

QUICKSTART = str(Path(sys.executable).parent / "skilldiffuser-quickstart")
LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")
TASK = "reach-v3"
POLICY_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "mt10_cpu.json"


def test_quickstart_collects_trains_evaluates_and_reports(tmp_path, text_encoder):
    out = tmp_path / "quickstart"
    result = run_command(
        [
            QUICKSTART,
            f"--output_dir={out}",
            f"--tasks={TASK}",
            "--episodes_per_task=2",
            f"--policy_config={POLICY_CONFIG}",
            "--episode_steps=100",
            "--workers=1",
            "--train_steps=2",
            "--batch_size=4",
            "--eval_episodes=1",
            f"--text_encoder={text_encoder}",
        ],
        timeout=900,
    )
    for stage in ("collect", "train", "evaluate", "report"):
        assert f"[{stage}] done" in result.stdout
    assert (out / "dataset" / "meta" / "info.json").is_file()
    checkpoint = out / "train" / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file()

    info = json.loads((out / "eval" / "eval_info.json").read_text())
    assert [(t["task_group"], t["task_id"]) for t in info["per_task"]] == [(TASK, 0)]
    successes = info["per_task"][0]["metrics"]["successes"]
    assert len(successes) == 1 and successes[0] in (True, False)
    assert info["overall"]["n_episodes"] == 1
    assert info["overall"]["pc_success"] == 100.0 * successes[0]
    assert list(info["per_group"]) == [TASK]
    videos = info["overall"]["video_paths"]
    assert videos and Path(videos[0]).is_file()

    table = (out / "eval" / "success_table.md").read_text()
    assert table.startswith("| task | success (%) | episodes |")
    assert f"| {TASK}/0 | {100.0 * successes[0]:.1f} | 1 |" in table
    assert (out / "eval" / "success_chart.png").read_bytes()[:4] == b"\x89PNG"
    assert f"checkpoint:  {checkpoint}" in result.stdout

    # The same checkpoint "from the Hub": lerobot-eval by repo id, offline, from a populated cache.
    populate_hub_cache(tmp_path / "hf", REPO_ID, checkpoint)
    eval_dir = tmp_path / "eval_by_repo_id"
    run_command(
        [
            LEROBOT_EVAL, f"--policy.path={REPO_ID}", "--policy.num_inference_steps=2",
            "--policy.noise_scheduler_type=DDIM", "--env.type=mt10", f"--env.task={TASK}",
            "--env.image_size=32", "--env.episode_length=10", "--eval.n_episodes=1", "--eval.batch_size=1",
            f"--output_dir={eval_dir}", "--policy.device=cpu",
        ],
        env={"HF_HOME": str(tmp_path / "hf")},
    )
    assert json.loads((eval_dir / "eval_info.json").read_text())["overall"]["n_episodes"] == 1


def test_quickstart_without_its_training_config_is_a_clear_error(tmp_path):
    completed = subprocess.run(
        [QUICKSTART, f"--output_dir={tmp_path / 'qs'}", f"--policy_config={tmp_path / 'missing.json'}"],
        capture_output=True,
        text=True,
    )
    assert completed.returncode != 0
    assert "no training config at" in completed.stderr and "Traceback" not in completed.stderr
    assert not (tmp_path / "qs").exists()


def test_quickstart_refuses_to_overwrite_without_the_flag(tmp_path):
    existing = tmp_path / "quickstart"
    (existing / "keep").mkdir(parents=True)
    completed = subprocess.run([QUICKSTART, f"--output_dir={existing}"], capture_output=True, text=True)
    assert completed.returncode != 0
    assert "pass --overwrite=true" in completed.stderr and "Traceback" not in completed.stderr
    assert (existing / "keep").is_dir()
