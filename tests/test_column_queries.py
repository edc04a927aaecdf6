"""lerobot 0.6.1's delta-timestamp query replaced by one that decodes only the queried column (column_queries.py)."""

import os
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_skilldiffuser import column_queries
from tiny_setup import IMAGE_KEY, load_benchmark, make_tiny_dataset

FPS = 10  # make_tiny_dataset's
FRAMES = 10
# Windows reaching past both ends of an episode, so that some items are padded.
OBSERVATION_OFFSETS = (-3, 0, 1, 4)
ACTION_OFFSETS = tuple(range(6))


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("columns") / "data", frames=FRAMES, env_state_dim=3)


def open_dataset(root, episodes=None) -> LeRobotDataset:
    delta = {key: [i / FPS for i in OBSERVATION_OFFSETS] for key in (IMAGE_KEY, "observation.state", OBS_ENV_STATE)}
    delta["action"] = [i / FPS for i in ACTION_OFFSETS]
    return LeRobotDataset("local/tiny", root=root, episodes=episodes, delta_timestamps=delta)


def read_all(dataset, query, monkeypatch) -> list[dict]:
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", query)
    return [dataset[index] for index in range(len(dataset))]


def test_importing_the_package_installs_it_on_the_lerobot_without_the_fix():
    assert version("lerobot") in column_queries.VERSIONS_WITHOUT_THE_FIX
    assert DatasetReader._query_hf_dataset is column_queries.query_by_column
    assert DatasetReader.__getstate__ is column_queries.reader_state_with_views


@pytest.mark.parametrize("episodes", [None, [1, 3]], ids=["all episodes", "a subset"])
def test_items_are_the_same_as_with_lerobots_query(dataset_root, episodes, monkeypatch):
    # A subset of episodes makes lerobot map absolute frame indices to rows of the filtered dataset.
    dataset = open_dataset(dataset_root, episodes)
    expected = read_all(dataset, column_queries.LEROBOT_QUERY, monkeypatch)
    got = read_all(dataset, column_queries.query_by_column, monkeypatch)
    assert len(got) == (FRAMES * (4 if episodes is None else len(episodes)))
    assert (dataset._ensure_reader()._absolute_to_relative_idx is None) == (episodes is None)
    assert any(item[f"{IMAGE_KEY}_is_pad"].any() for item in got)
    assert any(item["action_is_pad"].any() for item in got)
    for one, other in zip(expected, got, strict=True):
        assert one.keys() == other.keys()
        for key, value in one.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, other[key]), key
            else:
                assert value == other[key], key
    assert got[0][IMAGE_KEY].shape[0] == len(OBSERVATION_OFFSETS)
    assert got[0]["action"].shape[0] == len(ACTION_OFFSETS)


def test_each_key_is_read_through_a_one_column_view_rebuilt_with_the_dataset(dataset_root, monkeypatch):
    dataset = open_dataset(dataset_root)
    read_all(dataset, column_queries.query_by_column, monkeypatch)
    reader = dataset._ensure_reader()
    views = reader._column_views
    assert views.source is reader.hf_dataset
    assert {key: view.column_names for key, view in views.by_key.items()} == {
        key: [key] for key in (IMAGE_KEY, "observation.state", OBS_ENV_STATE, "action")
    }
    reader.hf_dataset = reader.hf_dataset.select(range(len(reader.hf_dataset)))
    dataset[5]
    assert views.source is reader.hf_dataset
    assert column_queries.reader_state_with_views(reader)[column_queries.VIEWS_ATTRIBUTE].by_key == {}


# lerobot-train's DataLoader, its workers started with "spawn" (each worker imports what the pickled dataset refers
# to, and the main module, which here imports this package only under its main guard, as lerobot-train's console script
# imports no plugin at the top); each worker prints the query it has.
SPAWNED_LOADER = """
import sys

import torch


def report(worker_id):
    from lerobot.datasets.dataset_reader import DatasetReader

    print("worker", "lerobot_skilldiffuser" in sys.modules, DatasetReader._query_hf_dataset.__module__, flush=True)


if __name__ == "__main__":
    import lerobot_skilldiffuser  # noqa: F401
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/tiny", root=sys.argv[1], delta_timestamps={"action": [0.0, 0.1]})
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=4, num_workers=1, multiprocessing_context="spawn", worker_init_fn=report
    )
    print("batch", tuple(next(iter(loader))["action"].shape), flush=True)
"""


@pytest.mark.parametrize(
    ("opt_out", "query_module"),
    [("1", "lerobot_skilldiffuser.column_queries"), ("0", "lerobot.datasets.dataset_reader")],
)
def test_lerobot_trains_spawned_dataloader_workers_install_it_too(dataset_root, tmp_path, opt_out, query_module):
    script = tmp_path / "spawned_loader.py"
    script.write_text(SPAWNED_LOADER)
    env = {**os.environ, column_queries.OPT_OUT_VARIABLE: opt_out}
    done = subprocess.run(
        [sys.executable, str(script), str(dataset_root)], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [line.split() for line in done.stdout.splitlines() if line.startswith(("worker", "batch"))]
    # The worker imports the package (from the pickled reader) only when the query is installed.
    assert lines[0] == ["worker", str(opt_out == "1"), query_module]
    assert lines[1] == ["batch", "(4,", "2,", "3)"]


def test_the_variable_keeps_lerobots_query(monkeypatch):
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._query_hf_dataset)
    monkeypatch.setattr(DatasetReader, "__getstate__", DatasetReader.__getstate__, raising=False)
    monkeypatch.setenv(column_queries.OPT_OUT_VARIABLE, "0")
    assert column_queries.install() is False
    assert DatasetReader._query_hf_dataset is column_queries.LEROBOT_QUERY
    assert "__getstate__" not in vars(DatasetReader)
    monkeypatch.delenv(column_queries.OPT_OUT_VARIABLE)
    assert column_queries.install() is True
    assert DatasetReader._query_hf_dataset is column_queries.query_by_column
    assert DatasetReader.__getstate__ is column_queries.reader_state_with_views


def test_the_benchmark_reads_the_same_items_both_ways_for_each_config(dataset_root, capsys):
    bench = load_benchmark("bench_data_loading")
    configs = [Path("configs/mt10_cpu.json"), Path("configs/mt10_cpu_diffusion.json")]
    cfg = bench.DataLoadingBenchConfig(root=dataset_root, repo_id="local/tiny", configs=configs, items=8, warmup=2)
    bench.main(cfg)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| configs/")]
    assert [row.split(" | ")[0].removeprefix("| ") for row in rows] == [str(config) for config in configs]
    assert all(float(row.split(" | ")[-1].removesuffix("x |")) > 0 for row in rows)
    assert DatasetReader._query_hf_dataset is column_queries.query_by_column
