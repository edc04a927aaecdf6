"""What went wrong when a model, dataset or text encoder did not load: read from the exception chain.

transformers, huggingface_hub and lerobot raise an OSError for every failure; the cause underneath
tells apart a repo that does not exist, one the user may not read, a Hub that cannot be reached
(or HF_HUB_OFFLINE=1 without a cached copy), and a local file that is broken.
"""

import json

import httpx
from huggingface_hub.errors import (
    GatedRepoError,
    HfHubHTTPError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from safetensors import SafetensorError

HTTP_NOT_ALLOWED = (401, 403)
NOT_FOUND = (
    "not found: no such local path, and no such repo or revision on the Hub "
    "(a private repo answers this way without a token: log in with `hf auth login`)"
)
NOT_ALLOWED = "not allowed: the repo is gated or private; accept its terms on the Hub and log in with `hf auth login`"
UNREACHABLE = "not in the local Hugging Face cache, and the Hub cannot be reached (HF_HUB_OFFLINE=1, or no network)"
BROKEN_FILE = "a broken local file"
# How torch's `load_state_dict` says that weights do not fit the model built from config.json.
STATE_DICT_MISMATCH_SIGNS = ("size mismatch", "Missing key", "Unexpected key")
ONE_LINE_MAX_CHARS = 300  # torch lists every mismatched tensor; the first ones say enough


def _chain(err: BaseException):
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        yield err
        err = err.__cause__ or err.__context__


def load_failure(err: BaseException) -> str | None:
    """One of NOT_FOUND, NOT_ALLOWED, UNREACHABLE, BROKEN_FILE, or None when the chain does not say."""
    for cause in _chain(err):
        if isinstance(cause, GatedRepoError):  # a subclass of RepositoryNotFoundError
            return NOT_ALLOWED
        if isinstance(cause, RepositoryNotFoundError | RevisionNotFoundError):
            return NOT_FOUND
        if isinstance(cause, HfHubHTTPError) and getattr(cause.response, "status_code", None) in HTTP_NOT_ALLOWED:
            return NOT_ALLOWED
        if isinstance(cause, LocalEntryNotFoundError | httpx.TransportError | ConnectionError | TimeoutError):
            return UNREACHABLE
        if isinstance(cause, SafetensorError | json.JSONDecodeError | UnicodeDecodeError | EOFError):
            return BROKEN_FILE
    return None


def one_line(err: BaseException) -> str:
    """The message of `err` on one line, shortened to ONE_LINE_MAX_CHARS."""
    message = " ".join(str(err).split())
    return message if len(message) <= ONE_LINE_MAX_CHARS else message[: ONE_LINE_MAX_CHARS - 3] + "..."


def describe_load_failure(err: BaseException) -> str:
    """One line: the kind of failure when the chain tells it, else the original message."""
    return load_failure(err) or one_line(err)
