"""The one exception type that the CLI turns into a one-line message and exit status 2."""


class UserError(Exception):
    """Bad input from the user: a wrong flag, a missing file, an incompatible checkpoint.

    The message must name what is wrong and what was expected, in one line.
    """
