"""Load failures told apart: not found, not allowed, offline or unreachable, a broken local file."""

import json
import os
import subprocess
import sys

import httpx
import pytest
from huggingface_hub.errors import (
    GatedRepoError,
    HfHubHTTPError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
)
from safetensors import SafetensorError

from lerobot_skilldiffuser.load_errors import (
    BROKEN_FILE,
    NOT_ALLOWED,
    NOT_FOUND,
    ONE_LINE_MAX_CHARS,
    UNREACHABLE,
    describe_load_failure,
    load_failure,
    one_line,
)


def _hub_response(status: int) -> httpx.Response:
    return httpx.Response(status, request=httpx.Request("GET", "https://huggingface.co/api/models/someone/x"))


def _wrapped(cause: BaseException) -> OSError:
    """`cause` under an OSError, the way transformers and lerobot re-raise Hub errors."""
    try:
        try:
            raise cause
        except BaseException as err:
            raise OSError("someone/x is not a local folder and is not a valid model identifier") from err
    except OSError as wrapper:
        return wrapper


@pytest.mark.parametrize(
    ("cause", "kind"),
    [
        (RepositoryNotFoundError("404", response=_hub_response(404)), NOT_FOUND),
        (GatedRepoError("gated", response=_hub_response(403)), NOT_ALLOWED),
        (HfHubHTTPError("forbidden", response=_hub_response(403)), NOT_ALLOWED),
        (HfHubHTTPError("unauthorized", response=_hub_response(401)), NOT_ALLOWED),
        (LocalEntryNotFoundError("outgoing traffic has been disabled"), UNREACHABLE),
        (httpx.ConnectError("name resolution failed"), UNREACHABLE),
        (SafetensorError("Error while deserializing header"), BROKEN_FILE),
        (json.JSONDecodeError("Expecting value", "{", 0), BROKEN_FILE),
        (HfHubHTTPError("server error", response=_hub_response(500)), None),
        (PermissionError("read-only"), None),
    ],
)
def test_the_cause_under_the_oserror_names_the_failure(cause, kind):
    assert load_failure(_wrapped(cause)) == kind
    assert load_failure(cause) == kind


def test_descriptions_are_one_line():
    assert describe_load_failure(_wrapped(httpx.ConnectError("down"))) == UNREACHABLE
    unknown = OSError("first line\nsecond line " + "x" * 1000)
    assert "\n" not in describe_load_failure(unknown) and describe_load_failure(unknown).startswith("first line")
    assert len(one_line(unknown)) == ONE_LINE_MAX_CHARS


def test_an_uncached_text_encoder_offline_is_one_line_that_names_the_fix(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "empty_cache")}
    code = (
        "from lerobot_skilldiffuser.text_encoder import FrozenTextEncoder\n"
        "try:\n"
        "    FrozenTextEncoder('distilbert-base-uncased', max_length=8, cache_size=4)\n"
        "except OSError as err:\n"
        "    print(err)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    (line,) = result.stdout.strip().splitlines()
    assert line.startswith("Cannot load the text encoder 'distilbert-base-uncased': " + UNREACHABLE)
    assert "hf download distilbert-base-uncased" in line
    assert "--policy.text_encoder_name=sentence-transformers/all-MiniLM-L6-v2" in line
