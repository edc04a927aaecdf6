"""Console logging for this project's command-line tools, scoped to one call of their `main()`."""

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def console_logging(level: int = logging.INFO) -> Iterator[None]:
    """Logs `level` and above to stderr as bare messages while the block runs, then puts the root logger back.

    Importing lerobot already gives the root logger a WARNING handler (a module-level `logging.debug`), so the root's
    handlers are replaced, not added to (`logging.basicConfig` would do nothing). Putting them back afterwards keeps a
    `main()` callable in-process (tests, notebooks) without leaving behind a handler on a stream that may be closed by
    the next log call.
    """
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root.handlers[:] = [handler]
    root.setLevel(level)
    try:
        yield
    finally:
        root.handlers[:] = saved_handlers
        root.setLevel(saved_level)
        handler.close()
