"""LOReL's labels.csv: read and check it, and the label filter the papers used."""

from pathlib import Path

import pandas as pd

from dataset_conversion.configs import Robot
from dataset_conversion.errors import ConversionInputError
from lerobot_skilldiffuser.envs.lorel.data_format import EPISODE_COLUMN, LABEL_COLUMNS

# LOReL, LISA and SkillDiffuser train without the episodes whose label contains these words
# ("do nothing" from the simulator's labeller, "wave" from the real-robot crowd), or is NaN.
DROPPED_WORDS = ("nothing", "wave")
MISSING_LABEL = "NaN/empty label"
CSV_HEADER_LINES = 1


def drop_reason(label: str) -> str | None:
    """Why the default filter drops this (already stripped) label, or None to keep it."""
    if not label:
        return MISSING_LABEL
    lowered = label.lower()
    for word in DROPPED_WORDS:
        if word in lowered:
            return f"contains {word!r}"
    return None


def read_labels(path: Path, robot: Robot, num_episodes: int) -> list[tuple[str, ...]]:
    """The stripped labels of every episode, indexed by `Episode Number`; "" where a label is NaN.

    `Episode Number` must be the 0-based index of the episode along the first axis of the HDF5
    arrays, each number exactly once.
    """
    if not path.is_file():
        raise ConversionInputError(f"{path}: no such file (--labels)")
    try:
        # Every column as text: pandas' default NA spellings ("", "nan", "NaN", ...) become NaN.
        table = pd.read_csv(path, dtype=str)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise ConversionInputError(f"{path}: not a readable CSV file ({err})") from err

    columns = (EPISODE_COLUMN, *LABEL_COLUMNS[robot])
    missing = [column for column in columns if column not in table.columns]
    if missing:
        raise ConversionInputError(
            f"{path}: missing column(s) {missing}; expected {list(columns)} for --robot={robot}"
            f" (found {list(table.columns)})"
        )
    if len(table) != num_episodes:
        raise ConversionInputError(
            f"{path}: {len(table)} label rows for {num_episodes} episodes in the HDF5 file;"
            " expected one row per episode"
        )

    labels_of_episode: dict[int, tuple[str, ...]] = {}
    line_of_episode: dict[int, int] = {}
    for row, (number_text, *row_labels) in enumerate(table[list(columns)].itertuples(index=False)):
        line = row + CSV_HEADER_LINES + 1
        episode = _parse_episode_number(path, line, number_text)
        if episode in line_of_episode:
            raise ConversionInputError(
                f"{path}: {EPISODE_COLUMN} {episode} appears on lines {line_of_episode[episode]} and {line};"
                " expected each episode once"
            )
        if not 0 <= episode < num_episodes:
            raise ConversionInputError(
                f"{path} line {line}: {EPISODE_COLUMN} {episode} is out of range;"
                f" expected 0-based episode indices 0..{num_episodes - 1}"
            )
        line_of_episode[episode] = line
        labels_of_episode[episode] = tuple("" if pd.isna(label) else label.strip() for label in row_labels)
    # As many unique, in-range numbers as episodes: every episode has its row.
    return [labels_of_episode[episode] for episode in range(num_episodes)]


def _parse_episode_number(path: Path, line: int, text: str | float) -> int:
    if isinstance(text, str) and text.strip().isdigit():
        return int(text)
    raise ConversionInputError(
        f"{path} line {line}: {EPISODE_COLUMN} is {text!r}; expected a non-negative integer"
    )
