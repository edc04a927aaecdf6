"""`skilldiffuser-convert lorel-collect`: LOReL-format data from the rebuilt Sawyer env.

    skilldiffuser-convert lorel-collect --episodes=1000 --out=lorel_sim --workers=2
    skilldiffuser-convert lorel --hdf5=lorel_sim/data.hdf5 --labels=lorel_sim/labels.csv \
        --repo_id=me/lorel_sim --root=datasets/lorel_sim

As the original collection: each episode
is the collection reset, then 20 uniformly random actions in the action bounds (the rotation
a[3] too, as stored in the original, although the env ignores it); frames before each action
(render / 255, float32), actions and qpos are written to `data.hdf5` (`sim/ims`, `sim/actions`,
`sim/state`), and the templated label comparing qpos after the reset with qpos before the 20th
action to `labels.csv`. Unlike the original, an episode (its reset, actions and the order of its
label's words) is reproducible from `--seed` and its index, whatever the number of workers.
"""

import json
import logging
import multiprocessing
import shutil
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import h5py
import numpy as np
import pandas as pd
from tqdm import tqdm

from dataset_conversion.configs import LorelCollectConfig
from dataset_conversion.errors import ConversionInputError
from lerobot_skilldiffuser.envs.gl import default_to_headless_gl
from lerobot_skilldiffuser.envs.lorel.data_format import (
    ACTION_DIM,
    ACTIONS_KEY,
    EPISODE_COLUMN,
    EPISODE_LENGTH,
    HDF5_FILE,
    IMAGE_SIZE,
    IMAGES_KEY,
    LABEL_COLUMNS,
    LABELS_FILE,
    PIXEL_SCALE,
    RGB_CHANNELS,
    STATE_DIM,
    STATES_KEY,
)
from lerobot_skilldiffuser.envs.lorel.tasks import GOALS, MOVE_THRESHOLD, MUG_AXES, MUG_DIRECTIONS

logger = logging.getLogger(__name__)

STATS_FILE = "label_stats.json"
(LABEL_COLUMN,) = LABEL_COLUMNS["sawyer"]
NOTHING = "do nothing"
LABEL_STEP = EPISODE_LENGTH - 1  # the label compares state[0] with state[19], before the 20th action


@dataclass
class Episode:
    images: np.ndarray  # (T, 64, 64, 3) float32 in [0, 1]
    actions: np.ndarray  # (T, 5) float32
    states: np.ndarray  # (T, 15) float32
    label: str


def label_episode(start: np.ndarray, end: np.ndarray, rng: np.random.Generator) -> str:
    """The original templated label of the change from `start` to `end` qpos, as the original labels were made.

    Clauses in random order joined with "and", each word followed by a space; "do nothing"
    when no clause holds.
    """
    clauses = []
    for mug, axes in MUG_AXES.items():
        directions = [
            direction
            for direction, (axis, sign) in MUG_DIRECTIONS.items()
            if sign * (end[axes[axis]] - start[axes[axis]]) > MOVE_THRESHOLD
        ]
        if directions:
            directions = [directions[i] for i in rng.permutation(len(directions))]
            clauses.append(["move", mug, "mug", *" and ".join(directions).split()])
    for clause in ("close drawer", "open drawer", "turn faucet left", "turn faucet right"):
        if GOALS[clause].achieved(start, end):
            clauses.append(clause.split())
    if not clauses:
        return NOTHING
    words = []
    for position, index in enumerate(rng.permutation(len(clauses))):
        words += (["and"] if position else []) + clauses[index]
    return "".join(f"{word} " for word in words)


def label_clauses(label: str) -> list[str]:
    """The clauses of a label, one per mug direction: "move white mug down and left and open drawer "
    -> ["move white mug down", "move white mug left", "open drawer"]."""
    clauses, words = [], label.split()
    position = 0
    while position < len(words):
        if words[position] == "move":  # "move <mug> mug <dir> [and <dir>]*"
            prefix, end = " ".join(words[position : position + 3]), position + 3
            clauses.append(f"{prefix} {words[end]}")
            while end + 2 < len(words) and words[end + 1] == "and" and words[end + 2] in MUG_DIRECTIONS:
                end += 2
                clauses.append(f"{prefix} {words[end]}")
            end += 1
        else:  # "turn faucet <dir>", "<verb> drawer"
            end = position + (3 if words[position] == "turn" else 2)
            clauses.append(" ".join(words[position:end]))
        position = end + 1  # skip the joining "and"
    return clauses


def collect_episode(env, seed: int, episode: int) -> Episode:
    """Reset, then EPISODE_LENGTH uniformly random actions; all drawn from (seed, episode)."""
    sequence = np.random.SeedSequence([seed, episode])
    reset_seed, action_seed, label_seed = (int(s) for s in sequence.generate_state(3))
    env.action_space.seed(action_seed)
    obs, _ = env.reset(seed=reset_seed)
    images, actions, qpos = [], [], []
    for _ in range(EPISODE_LENGTH):
        action = env.action_space.sample()
        images.append(obs["pixels"].astype(np.float32) / np.float32(PIXEL_SCALE))
        qpos.append(env.data.qpos.copy())
        actions.append(action)
        obs, *_ = env.step(action)
    label = label_episode(qpos[0], qpos[LABEL_STEP], np.random.default_rng(label_seed))
    return Episode(np.stack(images), np.stack(actions).astype(np.float32), np.stack(qpos).astype(np.float32), label)


_worker_env = None


def _init_worker(fast_rendering: bool) -> None:
    default_to_headless_gl()
    from lerobot_skilldiffuser.envs.lorel.env import LorelEnv  # imports MuJoCo, after the GL default

    global _worker_env
    _worker_env = LorelEnv(fast_rendering=fast_rendering)


def _collect_in_worker(job: tuple[int, int]) -> Episode:
    return collect_episode(_worker_env, *job)


def collect_lorel(cfg: LorelCollectConfig) -> dict:
    """Write cfg.episodes episodes to cfg.out; return the label statistics (also in label_stats.json)."""
    if cfg.out.exists():
        if not cfg.overwrite:
            raise ConversionInputError(f"--out={cfg.out} exists; pass --overwrite to replace it")
        shutil.rmtree(cfg.out)
    cfg.out.mkdir(parents=True)
    jobs = [(cfg.seed, episode) for episode in range(cfg.episodes)]
    labels = []
    with h5py.File(cfg.out / HDF5_FILE, "w") as file:
        datasets = _create_datasets(file, cfg.episodes, cfg.compression)
        with _episodes(jobs, cfg) as results:
            for index, episode in enumerate(tqdm(results, total=cfg.episodes, unit="episode", desc="Collecting")):
                datasets[IMAGES_KEY][index] = episode.images
                datasets[ACTIONS_KEY][index] = episode.actions
                datasets[STATES_KEY][index] = episode.states
                labels.append(episode.label)
    pd.DataFrame({EPISODE_COLUMN: range(cfg.episodes), LABEL_COLUMN: labels}).to_csv(
        cfg.out / LABELS_FILE, index=False
    )
    stats = label_statistics(labels)
    (cfg.out / STATS_FILE).write_text(json.dumps(stats, indent=2) + "\n")
    logger.info("Wrote %d episodes to %s; %.1f%% labelled %r", cfg.episodes, cfg.out, stats["nothing_pct"], NOTHING)
    return stats


def label_statistics(labels: list[str]) -> dict:
    """Share of "do nothing" labels and how often each clause occurs, in % of episodes."""
    clauses = Counter(clause for label in labels for clause in set(label_clauses(label)) if label != NOTHING)
    count = len(labels)
    return {
        "episodes": count,
        "nothing_pct": 100 * labels.count(NOTHING) / count,
        "clause_pct": {clause: 100 * n / count for clause, n in clauses.most_common()},
        "clauses_per_label": Counter(len(label_clauses(label)) for label in labels if label != NOTHING),
    }


@contextmanager
def _episodes(jobs: list[tuple[int, int]], cfg: LorelCollectConfig) -> Iterator[Iterator[Episode]]:
    """The collected episodes in episode order, from a pool of worker processes or from this one."""
    if cfg.workers == 1:
        _init_worker(cfg.fast_rendering)
        try:
            yield map(_collect_in_worker, jobs)
        finally:
            _worker_env.close()
        return
    context = multiprocessing.get_context("spawn")  # each worker opens its own rendering context
    with context.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg.fast_rendering,)) as pool:
        yield pool.imap(_collect_in_worker, jobs)


def _create_datasets(file: h5py.File, episodes: int, compression: int) -> dict[str, h5py.Dataset]:

    shapes = {
        IMAGES_KEY: (IMAGE_SIZE, IMAGE_SIZE, RGB_CHANNELS),
        ACTIONS_KEY: (ACTION_DIM,),
        STATES_KEY: (STATE_DIM,),
    }
    options = {"compression": "gzip", "compression_opts": compression} if compression else {}
    return {
        key: file.create_dataset(
            key,
            shape=(episodes, EPISODE_LENGTH, *shape),
            dtype=np.float32,
            chunks=(1, EPISODE_LENGTH, *shape),  # one episode per chunk: the converter streams episodes
            **options,
        )
        for key, shape in shapes.items()
    }
