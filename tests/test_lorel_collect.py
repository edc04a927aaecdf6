"""LOReL-format data from the rebuilt env: labelling rules, files, and the `skilldiffuser-convert lorel` round trip."""

import h5py
import numpy as np
import pandas as pd
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_conversion.cli import main as convert_main
from dataset_conversion.configs import LorelCollectConfig
from dataset_conversion.errors import ConversionInputError
from dataset_conversion.lorel import SAWYER_STATE_NAMES
from dataset_conversion.lorel_collect import (
    NOTHING,
    collect_lorel,
    label_clauses,
    label_episode,
    label_statistics,
)
from lerobot_skilldiffuser.envs.lorel.tasks import GOALS

EPISODES = 3


def moved(**changes: float) -> tuple[np.ndarray, np.ndarray]:
    start = np.zeros(15)
    end = start.copy()
    for index, change in changes.items():
        end[int(index[1:])] = change
    return start, end


def test_label_follows_the_original_rules_with_a_trailing_space():
    rng = np.random.default_rng(0)
    assert label_episode(*moved(), rng) == NOTHING
    assert label_episode(*moved(q14=0.019, q13=0.3), rng) == NOTHING  # below the thresholds
    assert label_episode(*moved(q14=-0.03), rng) == "open drawer "
    assert label_episode(*moved(q13=-0.4), rng) == "turn faucet right "
    assert label_episode(*moved(q11=-0.03), rng) == "move black mug right "
    assert label_episode(*moved(q10=0.03), rng) == "move white mug down "
    two = {label_episode(*moved(q9=0.03, q10=-0.03, q14=0.03), np.random.default_rng(seed)) for seed in range(20)}
    assert "move white mug left and up and close drawer " in two
    assert len(two) == 4  # both clause orders, both direction orders
    for label in two:
        assert sorted(label_clauses(label)) == ["close drawer", "move white mug left", "move white mug up"]


@pytest.mark.parametrize("name", ["close drawer", "turn faucet left", "move black mug right", "move white mug down"])
def test_label_agrees_with_the_success_test(name):
    goal = GOALS[name]
    start, end = moved()
    end[goal.index] = goal.sign * goal.threshold * 1.5
    assert label_clauses(label_episode(start, end, np.random.default_rng(0))) == [name]


def test_label_statistics_count_nothing_and_each_clause():
    stats = label_statistics([NOTHING, "open drawer ", "move black mug down and left and open drawer ", NOTHING])
    assert stats["nothing_pct"] == 50.0
    assert stats["clause_pct"] == {"open drawer": 50.0, "move black mug down": 25.0, "move black mug left": 25.0}


def test_config_rejects_bad_values(tmp_path):
    with pytest.raises(ValueError, match="episodes"):
        LorelCollectConfig(episodes=0, out=tmp_path)
    with pytest.raises(ValueError, match="workers"):
        LorelCollectConfig(episodes=1, out=tmp_path, workers=0)
    with pytest.raises(ConversionInputError, match="--overwrite"):
        collect_lorel(LorelCollectConfig(episodes=1, out=tmp_path))  # tmp_path exists


def test_collected_files_convert_to_a_lerobot_dataset_with_lorel_labels(tmp_path):
    out = tmp_path / "sim"
    stats = collect_lorel(LorelCollectConfig(episodes=EPISODES, out=out, fast_rendering=True, seed=3))
    with h5py.File(out / "data.hdf5") as file:
        images, actions, states = file["sim/ims"][:], file["sim/actions"][:], file["sim/state"][:]
    assert images.shape == (EPISODES, 20, 64, 64, 3) and images.dtype == np.float32
    assert 0 <= images.min() and images.max() <= 1 and images.std() > 0.05
    assert actions.shape == (EPISODES, 20, 5) and np.abs(actions[..., 3]).max() > 1  # rotation stored random
    assert states.shape == (EPISODES, 20, 15)
    labels = pd.read_csv(out / "labels.csv")
    assert list(labels.columns) == ["Episode Number", "Text Description"]
    for episode, label in enumerate(labels["Text Description"]):
        expected = label_episode(states[episode, 0], states[episode, 19], np.random.default_rng(0))
        assert sorted(label_clauses(label)) == sorted(label_clauses(expected))  # float32 states may round
        assert label == NOTHING or label.endswith(" ")
    assert stats["episodes"] == EPISODES

    again = collect_lorel(LorelCollectConfig(episodes=EPISODES, out=out, fast_rendering=True, seed=3, overwrite=True))
    assert again == stats  # reproducible from the seed
    with h5py.File(out / "data.hdf5") as file:
        np.testing.assert_array_equal(file["sim/state"][:], states)

    root = tmp_path / "dataset"
    args = [f"--hdf5={out / 'data.hdf5'}", f"--labels={out / 'labels.csv'}", "--repo_id=test/lorel_sim"]
    assert convert_main(["lorel", *args, f"--root={root}", "--keep_all_labels=true"]) == 0
    dataset = LeRobotDataset("test/lorel_sim", root=root)
    assert dataset.num_episodes == EPISODES and dataset.num_frames == EPISODES * 20
    assert dataset.features["observation.state"]["names"] == SAWYER_STATE_NAMES
    assert tuple(dataset.features["observation.image"]["shape"]) == (64, 64, 3)
    item = dataset[20]  # the first frame of episode 1
    np.testing.assert_allclose(item["observation.state"].numpy(), states[1, 0])
    np.testing.assert_allclose(item["action"].numpy(), actions[1, 0])
    assert item["task"] == labels["Text Description"][1].strip()


def test_lorel_collect_subcommand_writes_lorel_files_and_refuses_an_existing_out(tmp_path, capsys):
    out = tmp_path / "generated"
    assert convert_main(["lorel-collect", "--episodes=2", f"--out={out}", "--fast_rendering=true"]) == 0
    with h5py.File(out / "data.hdf5") as file:
        assert file["sim/ims"].shape == (2, 20, 64, 64, 3) and file["sim/ims"].dtype == np.float32
    assert len(pd.read_csv(out / "labels.csv")) == 2
    capsys.readouterr()
    assert convert_main(["lorel-collect", "--episodes=2", f"--out={out}"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and str(out) in error
