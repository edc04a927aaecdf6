"""A LeRobotDataset's files read back into plain values, so that two datasets compare with ==."""

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import PIL.Image
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.io_utils import load_episodes, load_info, load_tasks


def dataset_contents(root: Path) -> dict:
    """Episodes (length, tasks) and every frame's values; images as their decoded pixels' bytes."""
    info = load_info(root)
    episodes = load_episodes(root)
    tasks = load_tasks(root)
    table = pa.concat_tables(pq.read_table(path) for path in sorted((root / "data").glob("*/*.parquet")))
    columns = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        if info.features[name]["dtype"] == "image":
            values = [np.asarray(PIL.Image.open(io.BytesIO(value["bytes"]))).tobytes() for value in values]
        columns[name] = values
    task_of_index = {index: task for task, index in zip(tasks.index, tasks["task_index"], strict=True)}
    columns["task"] = [task_of_index[index] for index in columns.pop("task_index")]
    return {
        "fps": info.fps,
        "features": info.features,
        "lengths": list(episodes["length"]),
        "episode_tasks": list(episodes["tasks"]),
        "frames": columns,
    }


RRD_MAGIC = b"RRF2"


def saved_rerun_recording(repo_id: str, root: Path, episode: int, output_dir: Path) -> dict[str, list[str]]:
    """Run `lerobot-dataset-viz --save=1` on a local dataset, headless; the .rrd's entities and timelines."""
    import warnings

    import rerun as rr

    viz = Path(sys.executable).parent / "lerobot-dataset-viz"
    args = [f"--repo-id={repo_id}", f"--root={root}", f"--episode-index={episode}", "--save=1"]
    subprocess.run([str(viz), *args, f"--output-dir={output_dir}"], check=True, capture_output=True, timeout=300)
    (rrd,) = output_dir.glob("*.rrd")
    assert rrd.read_bytes()[: len(RRD_MAGIC)] == RRD_MAGIC
    with warnings.catch_warnings():  # Recording is deprecated from rerun 0.32 on; lerobot pins rerun < 0.34
        warnings.simplefilter("ignore", DeprecationWarning)
        schema = rr.recording.load_recording(rrd).schema()
    return {
        "entities": sorted({column.entity_path for column in schema.component_columns()}),
        "timelines": sorted(str(index) for index in schema.index_columns()),
    }
