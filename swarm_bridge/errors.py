"""Errors a user can fix: the CLI prints them as one line and exits 2, without a traceback."""


class UserError(Exception):
    """Bad input from the user (a file, a flag, a port in use). str(err) is the one-line message."""
