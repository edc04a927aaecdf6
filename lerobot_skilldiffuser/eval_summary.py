"""Per-task success tables and bar charts from lerobot-eval's `eval_info.json`.

    skilldiffuser-eval-summary --eval_info=outputs/eval/eval_info.json [--output_dir=DIR] [--title=TEXT]

Writes `success_table.md` and `success_chart.png` next to `eval_info.json` (or into
`--output_dir`) and prints the table. Each lerobot task (`task_group`, `task_id`) is one row;
groups with several tasks get an average row, and the last row is the overall average.
"""

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

TABLE_NAME = "success_table.md"
CHART_NAME = "success_chart.png"


@dataclass
class SuccessRow:
    task: str
    pc_success: float
    n_episodes: int
    aggregate: bool = False  # a mean over several tasks


def load_success_rows(eval_info_path: Path) -> list[SuccessRow]:
    """One row per evaluated task, then per task group (when it has several tasks), then overall."""
    info = json.loads(Path(eval_info_path).read_text())
    for key in ("per_task", "per_group", "overall"):
        if key not in info:
            raise ValueError(f"{eval_info_path}: no `{key}` key; is it lerobot-eval's eval_info.json?")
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


def bar_chart(rows: list[SuccessRow], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height_per_row_in = 0.35
    fig, ax = plt.subplots(figsize=(8, 1.5 + height_per_row_in * len(rows)))
    colors = ["C1" if row.aggregate else "C0" for row in rows]
    bars = ax.barh([row.task for row in rows], [row.pc_success for row in rows], color=colors)
    ax.bar_label(bars, fmt="%.1f")
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("success (%)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--eval_info", type=Path, required=True, help="lerobot-eval's eval_info.json")
    parser.add_argument("--output_dir", type=Path, default=None, help="default: the folder of eval_info.json")
    parser.add_argument("--title", default="SkillDiffuser success per task")
    args = parser.parse_args(argv)
    if not args.eval_info.is_file():
        sys.exit(f"skilldiffuser-eval-summary: {args.eval_info} does not exist")
    try:
        rows = load_success_rows(args.eval_info)
    except (ValueError, KeyError, json.JSONDecodeError) as error:
        sys.exit(f"skilldiffuser-eval-summary: {args.eval_info}: not a lerobot-eval eval_info.json ({error})")
    output_dir = args.output_dir or args.eval_info.parent
    output_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    (output_dir / TABLE_NAME).write_text(table)
    bar_chart(rows, output_dir / CHART_NAME, args.title)
    print(table, end="")
    print(f"wrote {output_dir / TABLE_NAME} and {output_dir / CHART_NAME}")


if __name__ == "__main__":
    main()
