"""Delta-timestamp queries that decode only the queried column: huggingface/lerobot#4314 for lerobot 0.6.1.

lerobot 0.6.1 answers a policy's delta-timestamp windows (`DatasetReader._query_hf_dataset`) one key at a time with
`hf_dataset[key][indices]`. lerobot always gives `hf_dataset` a custom transform (`hf_transform_to_torch`), and since
datasets 4.4 a custom transform makes that expression fetch and decode whole rows: on a dataset whose frames are stored
as images (what `skilldiffuser-convert` and `lorel-collect` write), the query for a 4-float column decodes every queried
row's image too (lerobot issues #2895 and #4392). A SkillDiffuser item (the episode's first frame and a plan of 8 frames
for the image, the state and the goal, 7 actions) decodes 35 images where it uses 10, and loading it costs more than
the training step that uses it on 2 CPU cores.

The fix merged upstream after 0.6.1 (huggingface/lerobot#4314) reads each key through a `select_columns([key])` view of
`hf_dataset`: a projection of its Arrow table that keeps the transform, which converts column by column, so the tensors
are the same. `install()` puts that query in place of lerobot's own; importing this package calls it, only on the
lerobot versions listed in `VERSIONS_WITHOUT_THE_FIX`. lerobot-train imports every installed plugin, so every policy
it trains in that process reads its data this way, lerobot's own included. Its DataLoader workers are started with
"spawn": they import only what the pickled dataset refers to, so `install()` also makes a pickled `DatasetReader`
carry a `ColumnViews`, whose unpickling imports this package in the worker, which installs the query there too.
`SKILLDIFFUSER_COLUMN_QUERIES=0` keeps lerobot's query.
"""

import os
from importlib.metadata import version

import torch
from lerobot.datasets.dataset_reader import DatasetReader

# The lerobot releases whose `DatasetReader._query_hf_dataset` decodes whole rows (pyproject.toml allows < 0.7).
VERSIONS_WITHOUT_THE_FIX = ("0.6.1",)
OPT_OUT_VARIABLE = "SKILLDIFFUSER_COLUMN_QUERIES"

LEROBOT_QUERY = DatasetReader._query_hf_dataset
VIEWS_ATTRIBUTE = "_column_views"


class ColumnViews:
    """A reader's one-column views of its `hf_dataset`, by key, rebuilt when `hf_dataset` is replaced. A pickled one
    holds no views (a worker builds its own); unpickling one imports this module, and with it `install()`."""

    def __init__(self):
        self.source = None
        self.by_key = {}

    def __reduce__(self):
        return ColumnViews, ()

    def view(self, hf_dataset, key: str):
        if self.source is not hf_dataset:
            self.source, self.by_key = hf_dataset, {}
        if key not in self.by_key:
            self.by_key[key] = hf_dataset.select_columns([key])
        return self.by_key[key]


def query_by_column(reader: DatasetReader, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    """`DatasetReader._query_hf_dataset`: each key's rows `query_indices[key]` (absolute frame indices), stacked, read
    through a one-column view of `reader.hf_dataset`. Video keys are left to lerobot's video decoding, as lerobot's
    query does."""
    views = reader.__dict__.get(VIEWS_ATTRIBUTE)
    if views is None:
        views = reader.__dict__[VIEWS_ATTRIBUTE] = ColumnViews()
    to_relative = reader._absolute_to_relative_idx
    result = {}
    for key, indices in query_indices.items():
        if key in reader._meta.video_keys:
            continue
        rows = indices if to_relative is None else [to_relative[index] for index in indices]
        result[key] = torch.stack(views.view(reader.hf_dataset, key)[rows][key])
    return result


def reader_state_with_views(reader: DatasetReader) -> dict:
    """`DatasetReader.__getstate__`: its attributes, as pickle takes them by default, and a `ColumnViews`."""
    return {**reader.__dict__, VIEWS_ATTRIBUTE: ColumnViews()}


def install() -> bool:
    """Answers lerobot's delta-timestamp queries with `query_by_column` where the installed lerobot lacks the fix and
    `SKILLDIFFUSER_COLUMN_QUERIES` is not "0"; says whether lerobot's query is replaced now."""
    if os.environ.get(OPT_OUT_VARIABLE, "1") == "0" or version("lerobot") not in VERSIONS_WITHOUT_THE_FIX:
        DatasetReader._query_hf_dataset = LEROBOT_QUERY
        if vars(DatasetReader).get("__getstate__") is reader_state_with_views:
            del DatasetReader.__getstate__
        return False
    DatasetReader._query_hf_dataset = query_by_column
    DatasetReader.__getstate__ = reader_state_with_views
    return True
