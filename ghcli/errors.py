"""The one exception type that the CLI turns into a one-line message and exit code 2."""


class GhcliError(Exception):
    """Bad input or an unusable configuration; the message names the problem."""
