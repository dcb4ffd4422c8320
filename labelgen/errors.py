"""The one exception for a user's mistake: its message is one line naming the file or flag,
what was found and what was expected. The CLI prints it and exits 2, without a traceback."""


class DataError(Exception):
    """Bad input data, path or flag value."""
