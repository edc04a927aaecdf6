"""Benchmark lerobot-train's data loading: ms per item with lerobot 0.6.1's delta-timestamp query and with this
package's (`lerobot_skilldiffuser.column_queries`), on the same dataset items, in one process.

Each config is parsed as `lerobot-train --config_path=CONFIG --dataset.repo_id=... --dataset.root=...` parses it,
and its training set built by lerobot's `make_train_eval_datasets`, as lerobot-train builds it: the policy's
delta-timestamp windows and the dataset's image transforms. Both queries read the same `--items` random items (after
`--warmup` unmeasured ones); the benchmark fails unless every tensor they return is equal. One torch thread
(`OMP_NUM_THREADS=1`), as the CPU configs train.

Example (the data `bench_learning.py` collects; SkillDiffuser's data keep the goal, lerobot diffusion's do not):

```shell
python benchmarks/bench_data_loading.py --root=outputs/bench_learning/data/train
python benchmarks/bench_data_loading.py --root=outputs/bench_learning/data/train_frames_only \
    --repo_id=bench/train_frames_only --configs='[configs/mt10_cpu_diffusion.json]'
```
"""

import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from lerobot import policies  # noqa: F401  (registers lerobot's own policy types, as lerobot-train's imports do)
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import make_train_eval_datasets

from lerobot_skilldiffuser import column_queries

QUERIES = {"lerobot 0.6.1": column_queries.LEROBOT_QUERY, "column views": column_queries.query_by_column}


@dataclass
class DataLoadingBenchConfig:
    # A LeRobotDataset v3 on disk.
    root: Path = Path("outputs/bench_learning/data/train")
    repo_id: str = "bench/train"
    # lerobot-train configs whose policy's delta-timestamp windows are read.
    configs: list[Path] = field(default_factory=lambda: [Path("configs/mt10_cpu.json")])
    items: int = 256
    warmup: int = 16
    seed: int = 0


def train_config(config: Path, repo_id: str, root: Path) -> TrainPipelineConfig:
    return draccus.parse(
        TrainPipelineConfig, config_path=config, args=[f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    )


def read(dataset, indices: list[int]) -> tuple[float, list[dict]]:
    """Milliseconds per item of `dataset[i]` over `indices`, and the items."""
    start = time.perf_counter()
    items = [dataset[index] for index in indices]
    return 1000 * (time.perf_counter() - start) / len(indices), items


def check_equal(expected: list[dict], got: list[dict]) -> None:
    for one, other in zip(expected, got, strict=True):
        if one.keys() != other.keys():
            raise SystemExit(f"bench_data_loading: the two queries give different keys {sorted(set(one) ^ set(other))}")
        for key, value in one.items():
            same = torch.equal(value, other[key]) if isinstance(value, torch.Tensor) else value == other[key]
            if not same:
                raise SystemExit(f"bench_data_loading: the two queries differ on {key}")


def main(cfg: DataLoadingBenchConfig) -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(cfg.seed)
    print("| config | lerobot 0.6.1 ms/item | column views ms/item | speed-up |\n|---|---|---|---|")
    for config in cfg.configs:
        dataset, _ = make_train_eval_datasets(train_config(config, cfg.repo_id, cfg.root))
        indices = rng.integers(0, len(dataset), cfg.warmup + cfg.items).tolist()
        times, items = {}, {}
        for name, query in QUERIES.items():
            DatasetReader._query_hf_dataset = query
            read(dataset, indices[: cfg.warmup])
            times[name], items[name] = read(dataset, indices[cfg.warmup :])
        check_equal(*items.values())
        before, after = times.values()
        print(f"| {config} | {before:.2f} | {after:.2f} | {before / after:.1f}x |")
    column_queries.install()  # what importing the package left in place


if __name__ == "__main__":
    main(draccus.parse(DataLoadingBenchConfig))
