"""User-facing errors: the CLI prints these as one clear line (no traceback) and exits 2."""


class GrboError(Exception):
    """An error caused by the user's input (file, field, value), with a message that names it."""


class DataError(GrboError):
    """Bad input data: the message names the file, record index and byte offset where known."""


class ConfigError(GrboError):
    """A bad config key or value, or a checkpoint / vocabulary mismatch."""
