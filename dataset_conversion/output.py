"""Where a converted dataset goes: the checks on --root, the conversion report, the Hub.

How a dataset is written beside --root and moved there once complete: `dataset_conversion.parts`.
"""

import json
import logging
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_conversion.errors import ConversionInputError

logger = logging.getLogger(__name__)

DATASET_MARKER = Path("meta") / "info.json"
REPORT_FILE = "conversion_report.json"
# Keys of a conversion report that `skilldiffuser-convert aggregate` reuses for the merged dataset's card.
CARD_DESCRIPTION = "card_description"
HUB_TAGS = "hub_tags"
# LeRobotDataset needs a decoding backend even when it only writes or uploads. Naming PyAV skips
# lerobot's torchcodec probe, which prints a long traceback where system FFmpeg is missing.
WRITE_ONLY_VIDEO_BACKEND = "pyav"


def check_output_root(root: Path, overwrite: bool) -> None:
    """Refuse an existing `root`, unless `overwrite` is set and `root` is a LeRobot dataset."""
    if not root.exists():
        return
    if not overwrite:
        raise ConversionInputError(f"--root {root} already exists; pass --overwrite to replace it")
    if not root.is_dir() or not (root / DATASET_MARKER).is_file():
        raise ConversionInputError(
            f"--root {root} exists and is not a LeRobot dataset (no {DATASET_MARKER});"
            " refusing to replace it, even with --overwrite"
        )


def write_report(dataset_root: Path, report: dict) -> None:
    """Save where the data came from and what was filtered, next to the dataset's meta/ folder."""
    with open(dataset_root / REPORT_FILE, "w") as file:
        json.dump(report, file, indent=2, default=str)


def push_dataset(repo_id: str, root: Path, description: str, tags: list[str], license: str, private: bool) -> None:
    """Upload the finished dataset at `root`, with `description` in its dataset card."""
    dataset = LeRobotDataset(repo_id, root=root, video_backend=WRITE_ONLY_VIDEO_BACKEND)
    dataset.push_to_hub(tags=tags, license=license, private=private, dataset_description=description)
    logger.info("Pushed %s to https://huggingface.co/datasets/%s", root, repo_id)
