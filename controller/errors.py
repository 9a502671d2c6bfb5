"""Errors the command line turns into one line on stderr and exit code 2 (no traceback)."""


class UsageError(Exception):
    """A user error: printed as one line, exit code 2, no traceback."""


class DesignFileError(ValueError):
    """A design file that cannot be used: names the file and what is wrong."""
