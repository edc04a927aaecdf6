"""Per-task success tables and bar charts from lerobot-eval's `eval_info.json`.

    skilldiffuser-eval-summary --eval_info=outputs/eval/eval_info.json [--output_dir=DIR] [--title=TEXT]

Writes `success_table.md` and `success_chart.png` next to `eval_info.json` (or into
`--output_dir`) and prints the table. Each lerobot task (`task_group`, `task_id`) is one row;
groups with several tasks get an average row, and the last row is the overall average.
"""

import sys
from dataclasses import dataclass
from pathlib import Path

import draccus
from matplotlib.figure import Figure

from ..eval_results import SuccessRow, load_success_rows, markdown_table

TABLE_NAME = "success_table.md"
CHART_NAME = "success_chart.png"
CHART_WIDTH_IN, CHART_MARGIN_IN, CHART_ROW_HEIGHT_IN = 8.0, 1.5, 0.35


@dataclass
class EvalSummaryConfig:
    # lerobot-eval's eval_info.json.
    eval_info: Path | None = None
    # Where the table and chart go (default: the folder of eval_info.json).
    output_dir: Path | None = None
    title: str = "SkillDiffuser success per task"


def bar_chart(rows: list[SuccessRow], path: Path, title: str) -> None:
    fig = Figure(figsize=(CHART_WIDTH_IN, CHART_MARGIN_IN + CHART_ROW_HEIGHT_IN * len(rows)), layout="tight")
    ax = fig.subplots()
    colors = ["C1" if row.aggregate else "C0" for row in rows]
    bars = ax.barh([row.task for row in rows], [row.pc_success for row in rows], color=colors)
    ax.bar_label(bars, fmt="%.1f")
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("success (%)")
    ax.set_title(title)
    fig.savefig(path)


def summarize(cfg: EvalSummaryConfig) -> None:
    if cfg.eval_info is None:
        sys.exit("skilldiffuser-eval-summary: pass --eval_info=PATH/TO/eval_info.json")
    if not cfg.eval_info.is_file():
        sys.exit(f"skilldiffuser-eval-summary: {cfg.eval_info} does not exist")
    try:
        rows = load_success_rows(cfg.eval_info)
    except ValueError as error:  # the message names the file
        sys.exit(f"skilldiffuser-eval-summary: {error}")
    output_dir = cfg.output_dir or cfg.eval_info.parent
    output_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows)
    (output_dir / TABLE_NAME).write_text(table)
    bar_chart(rows, output_dir / CHART_NAME, cfg.title)
    print(table, end="")
    print(f"wrote {output_dir / TABLE_NAME} and {output_dir / CHART_NAME}")


def main(argv: list[str] | None = None) -> None:
    summarize(draccus.parse(EvalSummaryConfig, args=argv))


if __name__ == "__main__":
    main()
