"""`skilldiffuser-convert aggregate`: merge datasets converted as shards into one LeRobotDataset v3.

Each shard is the output of `skilldiffuser-convert lorel|mt10 --num_shards=K --shard_index=i`,
typically run on its own machine; lerobot's `aggregate_datasets` merges them in the order given,
which for shards 0..K-1 equals a single run's episode order. The merged `conversion_report.json`
keeps every shard's report.
"""

import json
import logging
import time
from pathlib import Path

from dataset_conversion.configs import AggregateConfig
from dataset_conversion.errors import ConversionInputError
from dataset_conversion.output import (
    CARD_DESCRIPTION,
    DATASET_MARKER,
    HUB_TAGS,
    REPORT_FILE,
    check_output_root,
    push_dataset,
    write_report,
)
from dataset_conversion.parts import episode_lengths, merge_datasets, parted_output, publish, source_identity

logger = logging.getLogger(__name__)


def aggregate_shards(cfg: AggregateConfig) -> None:
    check_output_root(cfg.root, cfg.overwrite)
    shards = cfg.shard_roots()
    for shard in shards:
        if not (shard / DATASET_MARKER).is_file():
            raise ConversionInputError(f"--shards: {shard} is not a LeRobot dataset (no {DATASET_MARKER})")
    if cfg.root.absolute() in {shard.absolute() for shard in shards}:
        raise ConversionInputError(f"--root {cfg.root} is one of the --shards")
    reports = [_read_report(shard) for shard in shards]
    lengths = [length for shard in shards for length in episode_lengths(shard)]

    begin = time.perf_counter()
    run = {"converter": "aggregate", "shards": source_identity(*(shard / DATASET_MARKER for shard in shards))}
    with parted_output(cfg.root, run) as work_dir:
        merged = merge_datasets(work_dir, shards, cfg.repo_id, cfg.root.name, lengths)
        report = {"converter": "skilldiffuser-convert aggregate", "shards": [str(shard) for shard in shards]}
        write_report(merged, {**report, "shard_reports": reports})
        publish(merged, cfg.root, cfg.overwrite, work_dir)
    logger.info(
        "Merged %d shards, %d episodes, %d frames, into %s in %.1f s",
        len(shards),
        len(lengths),
        sum(lengths),
        cfg.root,
        time.perf_counter() - begin,
    )
    if cfg.push_to_hub:
        tags = reports[0].get(HUB_TAGS, [])
        push_dataset(cfg.repo_id, cfg.root, card_description(shards, reports), tags, cfg.license, cfg.private)


def card_description(shards: list[Path], reports: list[dict]) -> str:
    """The first shard's card text, said to be the first shard's, and where the others are."""
    merged = (
        f"Merged from {len(shards)} shards with `skilldiffuser-convert aggregate` from the SkillDiffuser "
        f"LeRobot plugin; every shard's conversion report is in `{REPORT_FILE}`."
    )
    first = reports[0].get(CARD_DESCRIPTION)
    return merged if first is None else f"{merged}\n\nShard 0 of {len(shards)}:\n\n{first}"


def _read_report(shard: Path) -> dict:
    path = shard / REPORT_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConversionInputError(f"{path}: not a readable conversion report ({err})") from None
