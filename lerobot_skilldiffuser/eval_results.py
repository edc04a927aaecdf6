"""lerobot-eval's `eval_info.json` as success rows, for the model card and `skilldiffuser-eval-summary`."""

import json
import math
from dataclasses import dataclass
from pathlib import Path


@dataclass
class SuccessRow:
    task: str
    pc_success: float
    n_episodes: int
    aggregate: bool = False  # a mean over several tasks


def load_success_rows(eval_info_path: Path) -> list[SuccessRow]:
    """One row per evaluated task, then per task group (when it has several tasks), then overall.

    Raises ValueError, in one line, for a file that is not lerobot-eval's `eval_info.json`.
    """
    try:
        info = json.loads(Path(eval_info_path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{eval_info_path} is not valid JSON ({err})") from err
    if not isinstance(info, dict):
        raise ValueError(f"{eval_info_path}: not a JSON object; is it lerobot-eval's eval_info.json?")
    for key in ("per_task", "per_group", "overall"):
        if key not in info:
            raise ValueError(f"{eval_info_path}: no `{key}` key; is it lerobot-eval's eval_info.json?")
    try:
        return _success_rows(info)
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{eval_info_path}: unexpected layout ({type(err).__name__}: {err})") from err


def _success_rows(info: dict) -> list[SuccessRow]:
    rows = []
    tasks_per_group: dict[str, int] = {}
    for entry in info["per_task"]:
        successes = entry["metrics"]["successes"]
        group = entry["task_group"]
        tasks_per_group[group] = tasks_per_group.get(group, 0) + 1
        pc_success = 100.0 * sum(successes) / len(successes) if successes else math.nan
        rows.append(SuccessRow(f"{group}/{entry['task_id']}", pc_success, len(successes)))
    for group, aggregate in info["per_group"].items():
        if tasks_per_group.get(group, 0) > 1:
            rows.append(SuccessRow(f"{group} (mean)", aggregate["pc_success"], aggregate["n_episodes"], True))
    overall = info["overall"]
    rows.append(SuccessRow("overall", overall["pc_success"], overall["n_episodes"], True))
    return rows


def markdown_table(rows: list[SuccessRow]) -> str:
    lines = ["| task | success (%) | episodes |", "|---|---|---|"]
    lines += [f"| {row.task} | {row.pc_success:.1f} | {row.n_episodes} |" for row in rows]
    return "\n".join(lines) + "\n"
