"""Where a converted dataset goes: staged next to --root, moved into place once complete, pushed.

A conversion writes into `.<name>.incomplete-XXXXXXXX/<name>` beside `--root` and renames it to
`--root` only after `finalize()` has succeeded, so an interrupted run (Ctrl-C, kill -9, a crash)
never leaves a dataset at `--root` that looks complete. A rerun starts clean: it deletes the
staging directories that interrupted runs into the same `--root` left behind. Two conversions
into the same `--root` must therefore not run at the same time.
"""

import glob
import json
import logging
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_conversion.errors import ConversionInputError

logger = logging.getLogger(__name__)

STAGING_INFIX = ".incomplete-"
REPLACED_DIR = "replaced"
DATASET_MARKER = Path("meta") / "info.json"
REPORT_FILE = "conversion_report.json"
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


@contextmanager
def staged_output(root: Path, overwrite: bool) -> Iterator[Path]:
    """Yield a fresh path to create the dataset at; on a clean exit, move it to `root`.

    With `overwrite`, a dataset already at `root` is replaced then. Whatever exception leaves the
    block (KeyboardInterrupt included), the staging directory is deleted and `root` is left as it
    was.
    """
    root = root.absolute()
    root.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{root.name}{STAGING_INFIX}"
    for stale in root.parent.glob(f"{glob.escape(prefix)}*"):
        logger.info("Removing %s, left behind by an interrupted conversion", stale)
        shutil.rmtree(stale)
    staging = Path(tempfile.mkdtemp(prefix=prefix, dir=root.parent))
    try:
        dataset_root = staging / root.name
        yield dataset_root
        if overwrite and root.exists():  # the old dataset goes only now that the new one is complete
            root.rename(staging / REPLACED_DIR)
        dataset_root.rename(root)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def write_report(dataset_root: Path, report: dict) -> None:
    """Save where the data came from and what was filtered, next to the dataset's meta/ folder."""
    with open(dataset_root / REPORT_FILE, "w") as file:
        json.dump(report, file, indent=2, default=str)


def push_dataset(
    repo_id: str, root: Path, description: str, tags: list[str], license: str, private: bool
) -> None:
    """Upload the finished dataset at `root`, with `description` in its dataset card."""
    dataset = LeRobotDataset(repo_id, root=root, video_backend=WRITE_ONLY_VIDEO_BACKEND)
    dataset.push_to_hub(tags=tags, license=license, private=private, dataset_description=description)
    logger.info("Pushed %s to https://huggingface.co/datasets/%s", root, repo_id)
