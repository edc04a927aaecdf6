"""The private lerobot and metaworld internals this project builds on, pinned (lerobot < 0.7, in
pyproject.toml) and checked here, so that an upgrade that moves one fails here and not in a run."""

import inspect

from lerobot.datasets import aggregate, compute_stats, io_utils
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.envs import configs as env_configs
from lerobot.envs.metaworld import MetaworldEnv
from lerobot.policies import pretrained

from lerobot_skilldiffuser import column_queries
from lerobot_skilldiffuser.envs.mt10_env import MT10Env


def _parameters(function) -> list[str]:
    return list(inspect.signature(function).parameters)


def test_the_model_card_context_builder_takes_what_hub_py_passes():
    # hub.py: _build_card_context(cfg, dataset_meta, input_features, output_features)
    assert _parameters(pretrained._build_card_context)[:4] == ["cfg", "dataset_meta", "input_features", "output_features"]


def test_the_vector_env_chooser_takes_what_the_env_configs_pass():
    # envs/mt10.py and envs/lorel/config.py: _make_vec_env_cls(use_async_envs, n_envs)
    assert _parameters(env_configs._make_vec_env_cls) == ["use_async", "n_envs"]


def test_metaworld_env_builds_its_env_through_the_hook_mt10_env_overrides():
    # MT10Env overrides `_ensure_env` to build the metaworld env with our renderer; lerobot's
    # MetaworldEnv must still create its env there, lazily, before reset, step and render.
    assert "_ensure_env" in vars(MT10Env)
    for method in (MetaworldEnv.reset, MetaworldEnv.step, MetaworldEnv.render):
        assert "self._ensure_env()" in inspect.getsource(method)


def test_lerobots_aggregation_embeds_images_through_the_function_the_merge_swaps():
    # parts.batched_image_embedding replaces io_utils.embed_images: aggregate.py writes image data
    # files with io_utils.to_parquet_with_hf_images, which looks `embed_images` up when it runs.
    assert aggregate.to_parquet_with_hf_images is io_utils.to_parquet_with_hf_images
    assert "embed_images(ds)" in inspect.getsource(io_utils.to_parquet_with_hf_images)


def test_the_running_statistics_keep_the_state_pixel_stats_fills():
    # episode_writer.PixelStats sets these attributes of lerobot's RunningQuantileStats in place of
    # its `update`, and leaves the statistics to its `get_statistics`.
    source = inspect.getsource(compute_stats.RunningQuantileStats)
    for name in ("_count", "_mean", "_mean_of_squares", "_min", "_max", "_histograms", "_bin_edges"):
        assert f"self.{name} = " in source, name
    assert "_num_quantile_bins" in source


def test_the_dataset_reader_queries_deltas_through_the_method_column_queries_replaces():
    # column_queries.query_by_column stands in for DatasetReader._query_hf_dataset, which get_item calls with
    # absolute frame indices, and reads the attributes lerobot's own query reads.
    assert "self._query_hf_dataset(query_indices)" in inspect.getsource(DatasetReader.get_item)
    lerobot_query = inspect.getsource(column_queries.LEROBOT_QUERY)
    for name in ("self._absolute_to_relative_idx", "self._meta.video_keys", "self.hf_dataset"):
        assert name in lerobot_query, name
    # install() gives DatasetReader a __getstate__: lerobot's pickles by default, with none of its own.
    assert DatasetReader.__bases__ == (object,)
    assert "__getstate__" not in inspect.getsource(DatasetReader)
