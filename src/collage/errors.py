"""The one exception type for mistakes a user can make (paths, formats, config values).

The CLI turns a `UserError` into one line on stderr and exit code 2, a `ResumableError`
into one line and exit code 1; anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """A problem with the user's input, reported as one clear line."""


class ResumableError(Exception):
    """Work stopped by its surroundings, not by its input (a Ray cluster lost mid-run):
    one line and exit code 1; finished work is kept and the same command resumes."""
