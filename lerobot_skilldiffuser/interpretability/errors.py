"""The one exception type the skills tool raises for bad input."""


class SkillsToolError(Exception):
    """A user error: a checkpoint or dataset that cannot be used, or an unusable option.

    The message is one line naming the option or input at fault; `skilldiffuser-skills` prints it
    without a traceback and exits with status 2.
    """
