"""eval_info.json -> success table, bar chart, and the model card's evaluation section."""

import json
import logging
import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch

from lerobot_skilldiffuser.eval_results import load_success_rows, markdown_table
from lerobot_skilldiffuser.hub import build_model_card
from lerobot_skilldiffuser.modeling_skilldiffuser import SkillDiffuserPolicy
from lerobot_skilldiffuser.tools.eval_summary import main
from tiny_setup import tiny_config

SUMMARY = [sys.executable, "-m", "lerobot_skilldiffuser.tools.eval_summary"]


def eval_info(successes: dict[tuple[str, int], list[bool]]) -> dict:
    """A minimal eval_info.json in lerobot-eval's layout."""
    per_task, groups = [], {}
    for (group, task_id), results in successes.items():
        per_task.append({"task_group": group, "task_id": task_id, "metrics": {"successes": results}})
        groups.setdefault(group, []).extend(results)
    every = [s for results in successes.values() for s in results]
    per_group = {g: {"pc_success": 100 * sum(r) / len(r), "n_episodes": len(r)} for g, r in groups.items()}
    return {"per_task": per_task, "per_group": per_group, "overall": {"pc_success": 100 * sum(every) / len(every), "n_episodes": len(every)}}


@pytest.fixture
def eval_info_path(tmp_path):
    path = tmp_path / "eval" / "eval_info.json"
    path.parent.mkdir()
    info = eval_info({("drawer-open-v3", 0): [True, False], ("reach-v3", 0): [True, True], ("reach-v3", 1): [False, False]})
    path.write_text(json.dumps(info))
    return path


def test_rows_are_tasks_then_group_means_then_overall(eval_info_path):
    rows = load_success_rows(eval_info_path)
    assert [(r.task, r.pc_success, r.n_episodes, r.aggregate) for r in rows] == [
        ("drawer-open-v3/0", 50.0, 2, False),
        ("reach-v3/0", 100.0, 2, False),
        ("reach-v3/1", 0.0, 2, False),
        ("reach-v3 (mean)", 50.0, 4, True),
        ("overall", 50.0, 6, True),
    ]
    assert "| reach-v3/0 | 100.0 | 2 |" in markdown_table(rows)


def test_cli_writes_table_and_chart(eval_info_path, tmp_path):
    out = tmp_path / "summary"
    result = subprocess.run([*SUMMARY, f"--eval_info={eval_info_path}", f"--output_dir={out}"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (out / "success_table.md").read_text().splitlines()[-1] == "| overall | 50.0 | 6 |"
    assert (out / "success_chart.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| overall | 50.0 | 6 |" in result.stdout


MALFORMED_EVAL_INFO = [
    "not json",
    "[]",
    '{"per_task": []}',
    '{"per_task": [{"task_group": "reach-v3"}], "per_group": {}, "overall": {}}',
    '{"per_task": [], "per_group": {}, "overall": {"n_episodes": 0}}',
]


@pytest.mark.parametrize("content", [None, *MALFORMED_EVAL_INFO])
def test_bad_input_is_a_one_line_error(tmp_path, content):
    path = tmp_path / "eval_info.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit) as exit_info:
        main([f"--eval_info={path}"])
    message = str(exit_info.value.code)  # sys.exit(message) prints it to stderr and exits with 1
    assert len(message.splitlines()) == 1 and str(path) in message
    assert not (tmp_path / "success_table.md").exists()


def test_model_card_reports_eval_results_when_known(eval_info_path, text_encoder):
    torch.manual_seed(0)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, repo_id="someone/tiny"))
    cfg = SimpleNamespace(
        dataset=SimpleNamespace(repo_id="local/tiny"), output_dir=eval_info_path.parent.parent,
        steps=3, batch_size=4, seed=0, optimizer=None,
    )
    card = str(build_model_card(policy, cfg=cfg))
    assert "From `eval/eval_info.json`" in card
    assert "| drawer-open-v3/0 | 50.0 | 2 |" in card and "| overall | 50.0 | 6 |" in card
    assert "Not evaluated yet" not in card


@pytest.mark.parametrize("content", MALFORMED_EVAL_INFO)
def test_a_malformed_eval_info_gives_a_card_without_results_and_a_warning(tmp_path, text_encoder, content, caplog):
    path = tmp_path / "eval" / "eval_info.json"
    path.parent.mkdir()
    path.write_text(content)
    policy = SkillDiffuserPolicy(tiny_config(text_encoder, repo_id="someone/tiny"))
    cfg = SimpleNamespace(
        dataset=SimpleNamespace(repo_id="local/tiny"),
        output_dir=tmp_path,
        steps=3,
        batch_size=4,
        seed=0,
        optimizer=None,
    )
    with caplog.at_level(logging.WARNING, logger="lerobot_skilldiffuser.hub"):
        card = str(build_model_card(policy, cfg=cfg))
    assert "Not evaluated yet" in card and "From `eval/eval_info.json`" not in card
    assert any("no results" in record.getMessage() and str(path) in record.getMessage() for record in caplog.records)
