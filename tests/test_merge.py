"""The merge of parts: lerobot's aggregate_datasets, with its image embedding run in batches."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets import io_utils
from lerobot.datasets.aggregate import aggregate_datasets

from dataset_contents import dataset_contents
from dataset_conversion.episode_writer import EpisodeWriter
from dataset_conversion.parts import EMBED_BATCH_ROWS, batched_image_embedding, datasets_cache_in

FEATURES = {
    "observation.image": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
}
# Episodes of the two parts: more frames than one embedding batch, and a batch split inside an episode.
PART_LENGTHS = ((EMBED_BATCH_ROWS + 7, 3), (5, EMBED_BATCH_ROWS))


def _write_parts(root) -> list:
    rng = np.random.default_rng(0)
    roots = []
    for index, lengths in enumerate(PART_LENGTHS):
        writer = EpisodeWriter("test/part", root / f"part{index}", 10, FEATURES, None)
        for length in lengths:
            frames = {
                "observation.image": rng.integers(0, 256, (length, 8, 8, 3), dtype=np.uint8),
                "action": rng.normal(size=(length, 2)).astype(np.float32),
            }
            writer.add_episode(frames, f"task {length % 2}")
        writer.finalize()
        roots.append(root / f"part{index}")
    return roots


def _merge(roots, merged, batched: bool) -> None:
    with datasets_cache_in(merged.parent / f"{merged.name}_cache"):
        if batched:
            with batched_image_embedding():
                aggregate_datasets(["test/part"] * 2, "test/merged", roots=roots, aggr_root=merged)
        else:
            aggregate_datasets(["test/part"] * 2, "test/merged", roots=roots, aggr_root=merged)


def _tables(root) -> pa.Table:
    return pa.concat_tables(pq.read_table(path) for path in sorted((root / "data").glob("*/*.parquet")))


def test_batched_embedding_writes_the_table_lerobot_writes(tmp_path):
    roots = _write_parts(tmp_path)
    _merge(roots, tmp_path / "lerobot", batched=False)
    _merge(roots, tmp_path / "batched", batched=True)
    assert _tables(tmp_path / "batched").equals(_tables(tmp_path / "lerobot"))
    assert dataset_contents(tmp_path / "batched") == dataset_contents(tmp_path / "lerobot")
    assert len(dataset_contents(tmp_path / "batched")["lengths"]) == 4


def test_batched_embedding_is_swapped_in_for_the_block_only():
    original = io_utils.embed_images
    with batched_image_embedding():
        assert io_utils.embed_images is not original
    assert io_utils.embed_images is original

