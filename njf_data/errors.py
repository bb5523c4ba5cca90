"""Errors that reach the user.

An :class:`NjfError` carries a one-line message that says what is wrong and what to do.
The CLI prints that line and exits with code 1; any other exception is a bug in njf and
is reported as an internal error.
"""


class NjfError(Exception):
    """A problem with the user's input or data, explained in one line."""


class DatasetError(NjfError):
    """The dataset directory or its manifest is missing, malformed or incompatible."""


class FormatVersionError(DatasetError):
    """The dataset was written in a format version this njf cannot read."""


class SchemaError(NjfError):
    """A JSON file of the format does not match its schema."""


class CaptureFileError(NjfError):
    """A capture MCAP file is unreadable, truncated, corrupt or inconsistent."""


class StageError(NjfError):
    """A pipeline stage cannot run (missing or stale inputs, bad parameters)."""
