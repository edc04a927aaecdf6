"""The one exception type a converter raises for bad input."""


class ConversionInputError(Exception):
    """A user error: a missing file, a malformed source dataset or an unusable option.

    The message is one line that names the file, key or episode at fault and what was expected;
    `skilldiffuser-convert` prints it without a traceback and exits with status 2.
    """
